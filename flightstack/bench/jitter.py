"""How punctually this machine wakes a fixed-rate loop at all: the scheduler floor, `JITTER_DRONES` empty
50 Hz loops on one asyncio event loop, waiting for their deadlines as `DroneLoop` does.

No loop can wake more punctually than an empty one on the same machine, so the floor tells the jitter the
design adds (the swarm rows' DroneLoops) from what the machine gives. `next_tick` is the deadline wait of
every bench loop that is not a DroneLoop (the floor's and the link ticks'), with DroneLoop's rules:
absolute deadlines, a precise wait, and a wake-up a whole period late skipping to the newest due deadline.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from ..vehicle import sleep_until_monotonic
from .common import RATE_HZ, WARMUP_S, Pauses, Timelines, outside_pauses, percentiles_ms, read_pauses

JITTER_DRONES = 6


async def next_tick(base_s: float, k: int, period_s: float) -> tuple[int, float, float, int]:
    """Sleep until tick k's deadline base_s + k period_s; (tick, its deadline, wake-up time, ticks skipped).
    A wake-up a whole period or more late skips to the newest due deadline, as `DroneLoop` does, so one
    stall makes one late tick (its lateness below a period) and a count of skipped ones, not a burst."""
    deadline = base_s + k * period_s
    await sleep_until_monotonic(deadline, precise=True)  # as DroneLoop waits for its deadlines
    woke = time.monotonic()
    skipped = int((woke - deadline) // period_s)
    if skipped:
        k += skipped
        deadline = base_s + k * period_s
    return k, deadline, woke, skipped


def run_floor(loops: int, seconds: float, pauses: Pauses | None = None, timelines: Timelines | None = None) -> dict:
    """`loops` empty loops with phases spread over the period for `seconds` after a warm-up: their wake-up
    lateness and missed deadlines; with `pauses`, also over the wake-ups no host pause overlapped."""
    period = 1.0 / RATE_HZ
    lateness: list[float] = []
    deadlines: list[float] = []
    missed = 0

    async def idle(phase_s: float, start_s: float, record_from_s: float, stop_s: float) -> None:
        nonlocal missed
        k = 0
        while True:
            k, deadline, woke, skipped = await next_tick(start_s + phase_s, k, period)
            if deadline > stop_s:
                return
            if deadline >= record_from_s:
                lateness.append(woke - deadline)
                deadlines.append(deadline)
                missed += skipped
            k += 1

    async def run_all() -> None:
        start = time.monotonic() + 0.05
        await asyncio.gather(
            *(idle(period * i / loops, start, start + WARMUP_S, start + WARMUP_S + seconds) for i in range(loops))
        )

    asyncio.run(run_all())
    empty = f"no deadline of the {seconds:g} s window was waited for ({missed} missed)"
    row = {
        "loops": loops,
        "rate_hz": RATE_HZ,
        "seconds": seconds,
        "missed_deadlines": missed,
        "lateness": percentiles_ms(lateness, empty),
    }
    ends = np.add(deadlines, lateness)
    if pauses is not None:
        row["outside_host_pauses"] = {"lateness": outside_pauses(lateness, deadlines, ends, read_pauses(pauses), empty)}
    if timelines is not None:
        timelines["floor lateness"] = np.stack([ends, np.asarray(lateness)], axis=-1).reshape(-1, 2)
    return row
