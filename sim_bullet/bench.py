"""`sim-bullet bench`: simulator throughput in drone decisions per second, one configuration per process.

Configuration (issue 2): physics 240 Hz, policy 48 Hz, ground effect, drag and downwash on, every sensor
on (12 horizontal rays, the down ray, IMU, pose, UWB), random obstacles, random velocity setpoints that
change every second and pull gently towards the area centre so the drones stay among the obstacles.
Crashed drones stop costing anything, so only decisions of live drones are counted, and an area is reset
once half its drones crashed, as training does. Each configuration runs in its own process so that its
peak RSS is its own.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

SIZES = ((8, 1), (8, 8), (8, 32))  # (drones per area, areas): 8, 64 and 256 drones


@dataclass
class BenchResult:
    drones_per_area: int
    areas: int
    drones: int
    physics_rate_hz: float
    policy_rate_hz: float
    rays_per_drone: int
    policy_steps: int
    wall_s: float
    agent_steps_per_s: float
    physics_drone_steps_per_s: float
    area_resets: int
    crashes: int
    peak_rss_mb: float


def run_config(drones_per_area: int, areas: int, seconds: float, seed: int = 0) -> BenchResult:
    from .sim import SwarmSim  # imported here so each worker process pays its own start-up

    overrides = {
        "swarm.drones": drones_per_area,
        "areas": areas,
        "swarm.spawn.size_m": [2.0, 4.0],
        "swarm.spawn.min_separation_m": 0.3,
        "sensors.uwb": True,
        "sensors.ray_count": 12,
    }
    sim = SwarmSim("obstacles", seed=seed, **overrides)
    rng = np.random.default_rng(seed)
    count = sim.count
    centres = np.repeat(sim.world.origins, drones_per_area, axis=0)
    setpoint = np.zeros((count, 3))
    sim.step(setpoint)  # compile and warm up outside the timed loop
    steps = live_decisions = resets = crashes = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        if steps % round(sim.scenario.physics.policy_rate_hz) == 0:
            setpoint[:, :2] = rng.uniform(-1.0, 1.0, (count, 2))
        pull = 0.3 * (centres - sim.state.pos[:, :2])
        result = sim.step(np.concatenate([setpoint[:, :2] + pull, setpoint[:, 2:]], axis=1))
        live_decisions += int(result.active.sum())
        crashes += int(result.crashed.sum())
        steps += 1
        down = np.bincount(sim.area_of_drone[~sim.active], minlength=areas) * 2 >= drones_per_area
        if down.any():
            sim.reset_areas(np.flatnonzero(down))
            resets += int(down.sum())
    wall = time.perf_counter() - start
    rays = sim.sensors.ray_count
    sim.close()
    return BenchResult(
        drones_per_area=drones_per_area,
        areas=areas,
        drones=count,
        physics_rate_hz=sim.scenario.physics.rate_hz,
        policy_rate_hz=sim.scenario.physics.policy_rate_hz,
        rays_per_drone=rays,
        policy_steps=steps,
        wall_s=round(wall, 3),
        agent_steps_per_s=round(live_decisions / wall, 1),
        physics_drone_steps_per_s=round(live_decisions * sim.substeps / wall, 1),
        area_resets=resets,
        crashes=crashes,
        peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    )


def _worker(args: tuple[int, int, float], queue) -> None:
    queue.put(asdict(run_config(*args)))


def run_bench(quick: bool = False, sizes=SIZES, progress=sys.stderr) -> dict:
    seconds = 4.0 if quick else 20.0
    ctx = mp.get_context("spawn")
    results = []
    for i, (n, k) in enumerate(sizes, 1):
        print(f"[bench {i}/{len(sizes)}] {n} drones x {k} areas for {seconds:.0f} s ...", file=progress, flush=True)
        queue = ctx.Queue()
        proc = ctx.Process(target=_worker, args=((n, k, seconds), queue))
        proc.start()
        row = queue.get(timeout=seconds + 300)
        proc.join()
        results.append(row)
        print(f"[bench {i}/{len(sizes)}] {row['agent_steps_per_s']:,.0f} agent steps/s, "
              f"peak RSS {row['peak_rss_mb']:.0f} MB", file=progress, flush=True)  # fmt: skip
    per_drone_cost = [1.0 / r["agent_steps_per_s"] for r in results]
    return {
        "benchmark": "sim_bullet.step",
        "quick": quick,
        "seconds_per_config": seconds,
        "configs": results,
        # Cost per decision relative to the smallest swarm: <= 1 means cost grows at most linearly.
        "cost_per_decision_vs_smallest": [round(c / per_drone_cost[0], 3) for c in per_drone_cost],
    }


def main_json(quick: bool) -> str:
    return json.dumps(run_bench(quick=quick), indent=2)
