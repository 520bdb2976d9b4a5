"""`sim-bullet eval`: a policy flown through the swarm environment for N episodes, metrics with 95 % intervals.

Episodes run side by side as training areas of one world (each area one episode, its own seed stream), so
N episodes cost about N / areas episode lengths. A policy is any callable from observations (M, size) to
actions (M, dims); `baseline` is the classical flocking controller of `flightstack/baseline.py`.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from flightstack.baseline import FlockingBaseline, FlockingGains
from flightstack.policy_runtime import load_policy, resolve_policy
from flightstack.scenario import Scenario, load_scenario

from .env import LEADER, SwarmEnvCore
from .render import render_gif, render_trajectories_png
from .sim import FlightRecorder

Policy = Callable[[np.ndarray], np.ndarray]
EVAL_SEED = 1_000_003  # far from the small seeds training uses
BOOTSTRAP_RESAMPLES = 2000


def baseline_policy(core: SwarmEnvCore, gains: FlockingGains | None = None) -> Policy:
    """The flocking baseline (default gains) for `core`'s specs and zones."""
    return FlockingBaseline.from_zones(
        core.obs_spec, core.action_spec, core.scenario.swarm.zones, gains or FlockingGains()
    )


def policy_factory(policy: str, argument: str = "--policy") -> Callable[[SwarmEnvCore], Policy]:
    """What `run_episodes` takes for a policy argument (`flightstack.policy_runtime.load_policy`: a flocking
    variant such as 'baseline' or the imitation teacher 'chain', or an exported ONNX file, refused unless
    its specs match the scenario's). An unknown name or a missing file is refused here, before any world is
    built."""
    source = resolve_policy(policy, argument)
    return lambda core: load_policy(source, core.obs_spec, core.action_spec, core.radii, argument=argument)


def run_episodes(
    scenario: Scenario,
    policy_factory: Callable[[SwarmEnvCore], Policy],
    episodes: int,
    *,
    seed: int = EVAL_SEED,
    batch: int = 16,
    progress=None,
    records: list | None = None,
) -> list[dict]:
    """Metrics of `episodes` episodes, run `batch` at a time as parallel areas.

    records: if given, the FlightRecord of the first batch (area g is episode g) is appended to it."""
    progress = progress or sys.stderr
    results: list[dict] = []
    started = time.perf_counter()
    batch_seed = seed
    while len(results) < episodes:
        areas = min(batch, episodes - len(results))
        core = SwarmEnvCore(scenario, seed=batch_seed, auto_reset=False, areas=areas)
        policy = policy_factory(core)
        recorder = None
        if records is not None and not results:
            recorder = FlightRecorder(core.sim, leader=core.role.reshape(-1) == LEADER)
        found: dict[int, dict] = {}
        obs = core.observe()
        if recorder is not None:
            recorder.sample()
        while len(found) < areas:
            obs, _, _, _, info = core.step(policy(obs))
            if recorder is not None:
                recorder.sample(core.last_result)
            for g, metrics in info.episode_metrics.items():
                found.setdefault(g, metrics)
        core.close()
        if recorder is not None:
            records.append(recorder.record())
        results += [found[g] for g in range(areas)]
        batch_seed += 1
        rate = len(results) / (time.perf_counter() - started)
        print(
            f"[eval {scenario.name}] {len(results)}/{episodes} episodes, {rate:.2f} episodes/s, "
            f"ETA {(episodes - len(results)) / rate:.0f} s",
            file=progress,
            flush=True,
        )
    return results


def flatten(metrics: dict, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a metrics dict as floats (booleans as 0/1), nested keys joined with dots."""
    out: dict[str, float] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, bool | int | float | np.integer | np.floating) and value is not None:
            out[name] = float(value)
    return out


def summarise(per_episode: list[dict], seed: int = 0) -> dict[str, dict]:
    """Mean and percentile-bootstrap 95 % interval of each metric over episodes (None values skipped)."""
    rng = np.random.default_rng(seed)
    flat = [flatten(m) for m in per_episode]
    names = sorted({name for row in flat for name in row})
    summary = {}
    for name in names:
        values = np.array([row[name] for row in flat if name in row and math.isfinite(row[name])])
        if values.size == 0:
            continue
        if values.size > 1:
            means = rng.choice(values, (BOOTSTRAP_RESAMPLES, values.size)).mean(axis=1)
            low, high = np.percentile(means, [2.5, 97.5])
        else:
            low = high = values[0]
        summary[name] = {"mean": float(values.mean()), "ci95": [float(low), float(high)], "n": int(values.size)}
    return summary


def markdown_table(summary: dict[str, dict], names: list[str] | None = None) -> str:
    rows = ["| metric | mean | 95 % interval | episodes |", "|---|---|---|---|"]
    for name in names or list(summary):
        if name in summary:
            s = summary[name]
            rows.append(f"| {name} | {s['mean']:.3f} | [{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}] | {s['n']} |")
    return "\n".join(rows)


HEADLINE = [
    "formation_success",
    "time_to_formation_s",
    "intra_swarm_collisions",
    "collisions.obstacle",
    "collisions.boundary",
    "drones_lost_fraction",
    "alley_passage_fraction",
    "followers_in_good_region_fraction",
    "waypoints_reached",
    "mission_completed",
    "leader_takeover_s",
    "min_inter_drone_m",
    "mean_inter_drone_m",
    "reward.total",
]


def evaluate(
    policy: str,
    scenario_name: str | Path,
    episodes: int,
    *,
    seed: int = EVAL_SEED,
    overrides: dict | None = None,
    out_dir: Path | None = None,
) -> dict:
    scenario = load_scenario(scenario_name, **(overrides or {}))
    records: list = []
    per_episode = run_episodes(
        scenario, policy_factory(policy), episodes, seed=seed, records=records if out_dir is not None else None
    )
    report = {
        "scenario": scenario.name,
        "policy": policy,
        "episodes": episodes,
        "seed": seed,
        "metrics": summarise(per_episode, seed),
        "per_episode": per_episode,
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "eval.json").write_text(json.dumps(report, indent=2))
        (out_dir / "eval.md").write_text(markdown_table(report["metrics"], HEADLINE) + "\n")
        # the first episode (area 0 of the first batch), as people would rather look at it
        render_trajectories_png(records[0], out_dir / "episode0_trajectories.png", area=0)
        render_gif(records[0], out_dir / "episode0.gif", area=0)
    return report
