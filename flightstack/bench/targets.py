"""The bench's targets and the rows that judge the measured numbers against them.

A target is judged on all samples (`met`), the figure that matters in flight; where the host pause probe
ran, also on the samples no host pause overlapped (`met_outside_host_pauses`), to tell the design's misses
from the machine's. A figure that could not be measured is not met, and its row carries the reason.
"""

from __future__ import annotations

from .jitter import JITTER_DRONES

TARGETS_MS = {
    "compute_p99_15_neighbours": 1.0,
    "age_p99_16_drones": 10.0,
    "jitter_p99_6_loops": 2.0,
}


def target_row(name: str, what: str, measured: dict, outside: dict | None, **extra) -> dict:
    """One target row: `measured` the percentiles of all samples, `outside` those of the samples no host
    pause overlapped (None without the probe); `met` is judged on all samples."""
    target = TARGETS_MS[name]
    p99 = measured["p99_ms"]
    row = {
        "target": name,
        "what": what,
        "target_ms": target,
        "measured_ms": p99,
        "met": p99 is not None and p99 <= target,
    }
    if p99 is None:
        row["reason"] = measured.get("reason", "no samples")
    if outside is not None:
        p99_outside = outside["p99_ms"]
        row["measured_outside_host_pauses_ms"] = p99_outside
        row["met_outside_host_pauses"] = p99_outside is not None and p99_outside <= target
        row["excluded_share"] = outside["excluded_share"]
    return row | extra


def target_rows(compute: list[dict], swarm: list[dict], floor: dict) -> list[dict]:
    """One row per target and configuration it names, each comparing the measured p99 with it."""
    rows = []
    for c in compute:
        if c["neighbours"] == 15:
            slots = c["policy_neighbour_slots"]
            extra: dict = {"policy_neighbour_slots": slots}
            if slots is not None and slots < 15:
                extra["note"] = (
                    f"the policy has {slots} neighbour slots: 15 neighbours are tracked and "
                    "the nearest fill the slots; pass --policy with a 15-slot export for the full case"
                )
            outside = c.get("outside_host_pauses", {}).get("tick")
            rows.append(
                target_row(
                    "compute_p99_15_neighbours", "per-tick compute p99, 15 neighbours", c["tick"], outside, **extra
                )
            )
    for s in swarm:
        if s["drones"] == 16:
            rows.append(
                target_row(
                    "age_p99_16_drones",
                    f"neighbour-state age p99, 16 drones, {s['schedule']} {s['tick']} ticks, {placement(s)}",
                    s["age"],
                    s.get("outside_host_pauses", {}).get("age"),
                    schedule=s["schedule"],
                    tick=s["tick"],
                    processes=s["processes"],
                )
            )
    for s in swarm:
        if s["drones"] == JITTER_DRONES and s["tick"] == "full":
            rows.append(
                target_row(
                    "jitter_p99_6_loops",
                    f"loop wake-up lateness p99, {JITTER_DRONES} DroneLoops, {s['schedule']} ticks, {placement(s)}",
                    s["jitter"],
                    s.get("outside_host_pauses", {}).get("jitter"),
                    schedule=s["schedule"],
                    processes=s["processes"],
                    scheduler_floor_p99_ms=floor["lateness"]["p99_ms"],
                )
            )
    return rows


def placement(row: dict) -> str:
    if row["processes"] == 1:
        return "one process"
    if row["processes"] == row["drones"]:
        return "one process per drone"
    return f"{row['processes']} processes"
