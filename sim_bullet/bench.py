"""`sim-bullet bench`: simulator throughput in drone decisions per second, one configuration per process.

Configuration (the one docs/benchmarks.md reports): physics 240 Hz, policy 48 Hz, ground effect, drag and
downwash on, every sensor on (12 horizontal rays, the down ray, IMU, pose, UWB), random obstacles, random
velocity setpoints (towards a random point of the area, redrawn every second). The setpoints steer away from
what the rays see and from the other drones, as any policy would, so crashes are rare but real: a crashed
drone stops costing anything, only live drones' decisions are counted, and an area is reset when half its
drones crashed or every `EPISODE_S` seconds (staggered across areas), as training episodes end. Only the time
inside the simulator (stepping and resets) is counted; producing setpoints is the policy's. Each configuration
runs in its own process so that its peak RSS is its own.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import sys
import time
from dataclasses import asdict, dataclass
from queue import Empty

import numpy as np

from flightstack.guidance import GuidanceConfig, WaypointGuidance

SIZES = ((8, 1), (8, 8), (8, 32))  # (drones per area, areas): 8, 64 and 256 drones
EPISODE_S = 10.0


@dataclass
class BenchResult:
    drones_per_area: int
    areas: int
    drones: int
    physics_rate_hz: float
    policy_rate_hz: float
    rays_per_drone: int
    policy_steps: int
    sim_s: float  # time spent inside the simulator (step and resets), the denominator of the rates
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
    half = np.array(sim.scenario.arena.size_m) / 2 - 0.5
    origins = np.repeat(sim.world.origins, drones_per_area, axis=0)
    altitude = np.full(count, sim.scenario.swarm.spawn.altitude_m)
    setpoint = np.zeros((count, 3))
    cautious = GuidanceConfig(speed_m_s=0.5, wall_margin_m=0.45, wall_gain=1.5, separation_m=0.5)
    guidance = WaypointGuidance(np.zeros((count, 1, 3)), cautious)
    sim.step(setpoint, altitude_sp=altitude)  # compile and warm up outside the timed loop
    episode_steps = round(EPISODE_S * sim.scenario.physics.policy_rate_hz)
    reset_step = (np.arange(areas) * episode_steps) // areas  # staggered: one area ends at a time
    steps = live_decisions = resets = crashes = 0
    in_sim = 0.0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        # Random setpoints: towards a random point of the area redrawn every second, kept apart from the
        # other drones and from what the rays see, as any sane policy is. Not timed: it is the policy.
        if steps % round(sim.scenario.physics.policy_rate_hz) == 0:
            guidance.waypoints_m[:, 0, :2] = origins + rng.uniform(-half, half, (count, 2))
            guidance.index[:] = 0
        frame = sim.sensors_frame
        setpoint, _ = guidance.command(
            frame.pose.pos_m, sim.area_neighbours(frame.pose.pos_m), frame.rays_m, frame.ray_dirs_world
        )
        tick = time.perf_counter()
        result = sim.step(setpoint, altitude_sp=altitude)
        steps += 1
        ending = np.flatnonzero(reset_step == steps % episode_steps)
        down = np.bincount(sim.area_of_drone[~sim.active], minlength=areas) * 2 >= drones_per_area
        ending = np.union1d(ending, np.flatnonzero(down))
        if ending.size:
            sim.reset_areas(ending)
            resets += int(ending.size)
        in_sim += time.perf_counter() - tick
        live_decisions += int(result.active.sum())
        crashes += int(result.crashed.sum())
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
        sim_s=round(in_sim, 3),
        agent_steps_per_s=round(live_decisions / in_sim, 1),
        physics_drone_steps_per_s=round(live_decisions * sim.substeps / in_sim, 1),
        area_resets=resets,
        crashes=crashes,
        peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    )


def _worker(args: tuple[int, int, float], queue) -> None:
    queue.put(asdict(run_config(*args)))


def _result_of(proc, queue) -> dict:
    """Wait for a worker's row; a worker that dies without one is an error, never a hang."""
    while True:
        try:
            row = queue.get(timeout=1.0)
        except Empty:
            if not proc.is_alive():
                raise RuntimeError(f"benchmark worker exited with code {proc.exitcode} and no result") from None
            continue
        proc.join()
        return row


def run_bench(quick: bool = False, sizes=SIZES, progress=None, seconds: float | None = None) -> dict:
    """Each of `sizes` (drones per area, areas) in its own process for `seconds` (default 4 s with quick,
    else 20 s)."""
    seconds = seconds if seconds is not None else (4.0 if quick else 20.0)
    progress = progress or sys.stderr
    ctx = mp.get_context("spawn")
    results = []
    for i, (n, k) in enumerate(sizes, 1):
        print(
            f"[bench {i}/{len(sizes)}] {n} drones x {k} areas for {seconds:.0f} s ...",
            file=progress,
            flush=True,
        )
        queue = ctx.Queue()
        proc = ctx.Process(target=_worker, args=((n, k, seconds), queue))
        proc.start()
        row = _result_of(proc, queue)
        results.append(row)
        print(
            f"[bench {i}/{len(sizes)}] {row['agent_steps_per_s']:,.0f} agent steps/s, "
            f"peak RSS {row['peak_rss_mb']:.0f} MB",
            file=progress,
            flush=True,
        )
    per_drone_cost = [1.0 / r["agent_steps_per_s"] for r in results]
    # Cost per decision relative to the smallest swarm: <= 1 means cost grows at most linearly.
    relative_cost = [round(c / per_drone_cost[0], 3) for c in per_drone_cost]
    return {
        "benchmark": "sim_bullet.step",
        "quick": quick,
        "seconds_per_config": seconds,
        "configs": results,
        "cost_per_decision_vs_smallest": relative_cost,
        "targets": _targets(results, relative_cost),
        "reference": {"gym_pybullet_drones_8_drones_agent_steps_per_s": GYM_PYBULLET_DRONES_8},
    }


# A reference point, not a target: gym-pybullet-drones 2.1 (240 Hz physics, DSLPID at 48 Hz, 8 drones, no obstacles,
# no sensors) ran 390 env steps/s, i.e. about 3,100 drone decisions/s, on a 2-core machine.
GYM_PYBULLET_DRONES_8 = 3100
TARGETS = {(8, 8): 30_000.0, (8, 1): 10_000.0}  # agent steps/s, set for a 2-core machine (docs/benchmarks.md)


def _targets(results: list[dict], relative_cost: list[float]) -> list[dict]:
    rows = []
    for r in results:
        target = TARGETS.get((r["drones_per_area"], r["areas"]))
        if target is not None:
            rows.append(
                {
                    "config": f"{r['drones_per_area']}x{r['areas']}",
                    "agent_steps_per_s_target": target,
                    "measured": r["agent_steps_per_s"],
                    "met": r["agent_steps_per_s"] >= target,
                }
            )
    rows.append(
        {
            "config": "linear scaling",
            "cost_per_decision_target": "<= 1.0 of the smallest",
            "measured": max(relative_cost),
            "met": max(relative_cost) <= 1.0,
        }
    )
    return rows


def main_json(quick: bool) -> str:
    return json.dumps(run_bench(quick=quick), indent=2)
