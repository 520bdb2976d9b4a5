"""`sim-bullet fly`: fly a scenario with scripted waypoint guidance and the built-in low-level controller.

The guidance sees what a drone would: its noisy pose fix, its range rays and the other drones' pose fixes
(as the peer link will deliver them). Writes, into the run directory: the resolved scenario, the
recorded flight (`flight.npz`), `summary.json`, `trajectories.png` and `flight.gif`.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from flightstack.config import ConfigError
from flightstack.guidance import GuidanceConfig, WaypointGuidance
from flightstack.scenario import Scenario, scenario_to_dict

from .geometry import FlightRecord
from .render import render_gif, render_trajectories_png
from .sim import FlightRecorder, SwarmSim
from .world import KIND_NAMES


def flight_metrics(record: FlightRecord, scenario: Scenario, finished: np.ndarray) -> dict:
    """Collisions by type, alley passage, waypoints completed and inter-drone spacing."""
    n = scenario.swarm.drones
    counts = {kind: 0 for kind in KIND_NAMES[1:]}
    for _, _, kind in record.collisions:
        counts[kind] += 1
    pos = record.pos_m
    alive = record.alive
    grouped = pos.reshape(len(pos), -1, n, 3)
    gaps = np.linalg.norm(grouped[:, :, :, None] - grouped[:, :, None, :], axis=-1)
    both = alive.reshape(len(pos), -1, n)
    both = both[:, :, :, None] & both[:, :, None, :]
    eye = np.eye(n, dtype=bool)
    valid = both & ~eye
    spacing = gaps[valid]
    metrics = {
        "drones": int(pos.shape[1]),
        "duration_s": float(record.t_s[-1]),
        "drones_lost": int((~alive[-1]).sum()),
        "collisions": counts,
        "waypoints_finished_fraction": float(finished.mean()),
        "min_inter_drone_m": float(spacing.min()) if spacing.size else None,
        "mean_inter_drone_m": float(spacing.mean()) if spacing.size else None,
    }
    if scenario.arena.alleys:
        origins = np.array([layout.origin_m for layout in record.areas])[record.area_of_drone]
        exit_x = origins[:, 0] + max(a.center_m[0] + a.length_m / 2 for a in scenario.arena.alleys)
        through = np.any((pos[:, :, 0] > exit_x) & alive, axis=0)
        metrics["alley_passage_fraction"] = float(through.mean())
    return metrics


def goal_slots(count: int, spacing_m: float) -> np.ndarray:
    """(count, 2) offsets on concentric rings, neighbours `spacing_m` apart, so arrivals do not pile up."""
    slots = [np.zeros(2)]
    ring = 1
    while len(slots) < count:
        radius = ring * spacing_m
        around = max(1, int(2 * np.pi * radius / spacing_m))
        angles = np.linspace(0.0, 2 * np.pi, around, endpoint=False) + ring * 0.5
        slots += [radius * np.array([np.cos(a), np.sin(a)]) for a in angles]
        ring += 1
    return np.array(slots[:count])


def departure_times(pos: np.ndarray, waypoints: np.ndarray, group: int, config: GuidanceConfig) -> np.ndarray:
    """Within each area, drones leave in order of their distance to the first waypoint, one every
    1.5 separation distances of flight, so that they reach the first gate one at a time."""
    distance = np.linalg.norm(waypoints[:, 0, :2] - pos[:, :2], axis=1).reshape(-1, group)
    rank = np.argsort(np.argsort(distance, axis=1), axis=1).reshape(-1)
    return rank * 1.5 * config.separation_m / config.speed_m_s


def fly(
    scenario: Scenario,
    out_dir: Path,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    gif: bool = True,
    progress=None,
) -> dict:
    """Fly one episode; returns the summary that is also written to summary.json."""
    if not scenario.mission.waypoints_m:
        raise ConfigError(scenario.source, "mission.waypoints_m", "scripted guidance needs at least one waypoint")
    progress = progress or sys.stderr
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with SwarmSim(scenario, seed=seed) as sim:
        n = sim.drones_per_area
        origins = np.repeat(sim.world.origins, n, axis=0)
        local = np.array(scenario.mission.waypoints_m)
        waypoints = local[None, :, :] + np.concatenate([origins, np.zeros((sim.count, 1))], axis=1)[:, None, :]
        config = GuidanceConfig(speed_m_s=scenario.mission.speed_m_s)
        departures = departure_times(sim.state.pos, waypoints, n, config)
        # Final slots around the last waypoint: the first to leave takes the farthest slot, so nobody has
        # to cross a slot that is already taken.
        slots = goal_slots(n, spacing_m=config.separation_m + 0.1)
        approach = local[-1, :2] - local[-2, :2] if len(local) > 1 else np.zeros(2)
        far_first = np.argsort(-(slots @ approach))
        order = np.argsort(np.argsort(departures.reshape(-1, n), axis=1), axis=1).reshape(-1)
        waypoints[:, -1, :2] += slots[far_first[order]]
        guidance = WaypointGuidance(waypoints, config, departures)
        recorder = FlightRecorder(sim)
        recorder.sample()
        frame = sim.sensors_frame
        steps = round((duration_s or scenario.episode_s) / sim.tick_s)
        report_every = max(1, steps // 10)
        for step in range(steps):
            pose = frame.pose.pos_m
            neighbours = sim.area_neighbours(pose)
            velocity, altitude = guidance.command(
                pose, neighbours, frame.rays_m, frame.ray_dirs_world, time_s=step * sim.tick_s
            )
            result = sim.step(velocity, altitude_sp=altitude)
            frame = result.sensors
            recorder.sample(result)
            if (step + 1) % report_every == 0 or step + 1 == steps:
                elapsed = time.perf_counter() - started
                rate = (step + 1) / elapsed
                print(
                    f"[fly {scenario.name}] {step + 1}/{steps} ticks, {rate:.0f} ticks/s, "
                    f"ETA {(steps - step - 1) / rate:.1f} s, alive {int(sim.active.sum())}/{sim.count}",
                    file=progress,
                    flush=True,
                )
            if not sim.active.any() or (guidance.finished | ~sim.active).all():
                break
        record = recorder.record()
        finished = guidance.finished & sim.active
    wall = time.perf_counter() - started
    metrics = flight_metrics(record, scenario, finished)
    summary = {
        "scenario": scenario.name,
        "seed": scenario.seed if seed is None else seed,
        "wall_s": round(wall, 2),
        "real_time_factor": round(float(record.t_s[-1]) / wall, 1),
        "metrics": metrics,
        "success": bool(metrics["drones_lost"] == 0 and metrics["waypoints_finished_fraction"] == 1.0),
        "files": {
            "record": "flight.npz",
            "trajectories": "trajectories.png",
            "animation": "flight.gif" if gif else None,
        },
    }
    record.save_npz(out_dir / "flight.npz")
    resolved = scenario_to_dict(scenario)
    resolved["seed"] = summary["seed"]
    if duration_s is not None:
        resolved["episode_s"] = duration_s
    (out_dir / "scenario.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))
    render_trajectories_png(record, out_dir / "trajectories.png")
    if gif:
        render_gif(record, out_dir / "flight.gif")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
