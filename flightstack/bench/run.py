"""`run_bench`: every row of the bench in order, with the host pause probe alongside and the progress
lines as each row ends; the result is one JSON-ready dict (the `flightstack bench --json` output)."""

from __future__ import annotations

import gc
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from ..loop import check_realtime_priority, realtime
from ..policy_runtime import SHIPPED_POLICY, OnnxPolicy
from ..profile import DEFAULT_PROFILE, VehicleProfile, load_profile
from .common import RATE_HZ, Pauses, Timelines
from .compute import NEIGHBOUR_COUNTS, run_compute
from .host import cpu_pressure, machine, start_probe, stop_probe
from .jitter import JITTER_DRONES, run_floor
from .report import compute_line, floor_line, host_pauses_line, plot_timelines, swarm_line
from .swarm import SWARM_PLAN, run_swarm
from .targets import target_rows

DEFAULT_POLICY = SHIPPED_POLICY
QUICK_SECONDS = 1.0
FULL_SECONDS = 10.0


def run_bench(
    policy: str | Path | None = None,
    quick: bool = False,
    duration_s: float | None = None,
    profile: str | Path = DEFAULT_PROFILE,
    progress: TextIO | None = None,
    host_probe: bool = True,
    plot: str | Path | None = None,
    realtime_priority: int | None = None,
) -> dict:
    """Every measurement of the package docstring (`flightstack.bench`), `duration_s` each (QUICK_SECONDS
    with quick, else FULL_SECONDS); progress lines go to `progress` (stderr). host_probe: run a `PauseProbe`
    throughout, and give every timing also over the samples no host pause overlapped. plot: write
    `plot_timelines` there. realtime_priority: the scheduler floor's and the swarms' loops run at that
    SCHED_FIFO priority, as a drone's loop does with `OnboardConfig.realtime_priority` (the compute rows
    measure ticks back to back and stay at normal priority)."""
    check_realtime_priority(realtime_priority)
    progress = progress or sys.stderr
    seconds = duration_s if duration_s is not None else (QUICK_SECONDS if quick else FULL_SECONDS)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"duration must be > 0 s, got {seconds}")
    policy_path = Path(policy) if policy is not None else DEFAULT_POLICY
    OnnxPolicy(policy_path)  # refuse a foreign or unreadable policy before anything runs
    vehicle = load_profile(profile)
    info = machine()
    steps = len(NEIGHBOUR_COUNTS) + 1 + len(SWARM_PLAN)

    def say(step: int, text: str) -> None:
        print(f"[bench {step}/{steps}] {text}", file=progress, flush=True)

    probe, probe_error = start_probe() if host_probe else (None, "")
    if probe_error:
        say(0, f"measuring without the host pause probe: {probe_error}")
    timelines: Timelines | None = {} if plot is not None else None
    try:
        compute, floor, swarm = _measure_all(
            policy_path, seconds, vehicle, say, probe.pauses if probe else None, timelines, realtime_priority
        )
    finally:
        host, probed = stop_probe(probe) if probe is not None else (None, None)
    if probe_error:
        host = {"error": probe_error}
    if plot is not None and timelines is not None:
        plot_timelines(timelines, probed.pauses_s if probed is not None else None, plot)
        say(steps, f"timelines plotted to {plot}")
    if host is not None:
        say(steps, host_pauses_line(host))
    info["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    info["cpu_pressure_end"] = cpu_pressure()
    return {
        "benchmark": "flightstack.tick",
        "quick": quick,
        "seconds_per_config": seconds,
        "rate_hz": RATE_HZ,
        "policy": str(policy_path),
        "profile": vehicle.name,
        "scheduler": "absolute-deadline asyncio loops: flightstack.loop.DroneLoop (compute rows and full ticks), "
        "flightstack.bench.swarm.link_drone (link ticks), flightstack.bench.jitter (scheduler floor)",
        "realtime_priority": realtime_priority,
        "machine": info,
        "host_pauses": host,
        "compute": compute,
        "scheduler_floor": floor,
        "swarm": swarm,
        "targets": target_rows(compute, swarm, floor),
    }


def _measure_all(
    policy_path: Path,
    seconds: float,
    vehicle: VehicleProfile,
    say: Callable[[int, str], None],
    pauses: Pauses | None,
    timelines: Timelines | None,
    realtime_priority: int | None = None,
) -> tuple[list[dict], dict, list[dict]]:
    """The compute rows, the scheduler floor and the swarm rows of `run_bench`; say(step, text) reports."""
    step = 0
    compute = []
    for n in NEIGHBOUR_COUNTS:
        step += 1
        say(step, f"compute, {n} neighbours, {seconds:g} s ...")
        row = run_compute(policy_path, n, seconds, vehicle, seed=step, pauses=pauses)
        compute.append(row)
        say(step, compute_line(row))
    step += 1
    say(step, f"scheduler floor, {JITTER_DRONES} empty loops, {seconds:g} s ...")
    with realtime(realtime_priority) as scheduling:
        floor = run_floor(JITTER_DRONES, seconds, pauses=pauses, timelines=timelines)
    floor["scheduling"] = scheduling
    say(step, floor_line(floor))
    swarm = []
    for drones, schedule, tick, processes in SWARM_PLAN:
        step += 1
        placement = f"{schedule} {tick} ticks, {processes} processes"
        say(step, f"swarm, {drones} drones over Zenoh, {placement}, {seconds:g} s ...")
        gc.collect()
        row = run_swarm(
            policy_path,
            drones,
            seconds,
            schedule,
            tick,
            vehicle,
            processes,
            pauses=pauses,
            timelines=timelines,
            realtime_priority=realtime_priority,
        )
        swarm.append(row)
        say(step, swarm_line(row))
    return compute, floor, swarm
