"""The bench's results for people: the progress lines while it runs, the table at the end, the hostcheck's
lines and the timeline plot.

Every figure is written through `ms`, so a figure without samples reads "n/a" and its reason follows on
the line (or the line below it): a row that could not measure is shown as such, never breaks the report.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import Timelines
from .hostprobe import overlapping
from .jitter import JITTER_DRONES
from .targets import TARGETS_MS


def ms(stats: dict | None, key: str, digits: int = 2, width: int = 0) -> str:
    """stats[key] in ms with `digits` decimals, right-aligned to `width`; "n/a" where there is none."""
    value = None if stats is None else stats.get(key)
    text = "n/a" if value is None else f"{value:.{digits}f}"
    return f"{text:>{width}}"


def unmeasured(row: dict, names: tuple[str, ...]) -> list[str]:
    """Each of the row's figures `names` that has no samples, as "name: reason"."""
    notes = []
    for name in names:
        stats = row.get(name)
        if isinstance(stats, dict) and stats.get("p99_ms") is None:
            notes.append(f"{name}: {stats.get('reason', 'no samples')}")
    return notes


def _with_reasons(text: str, row: dict, names: tuple[str, ...]) -> str:
    if "error" in row:
        return f"{text} (failed: {row['error']})"
    notes = unmeasured(row, names)
    return text + (f" (no samples: {'; '.join(notes)})" if notes else "")


def compute_line(row: dict) -> str:
    """The progress line of a compute row."""
    tick = row["tick"]
    text = f"tick p50 {ms(tick, 'p50_ms', 3)} ms, p99 {ms(tick, 'p99_ms', 3)} ms ({row['ticks']} ticks)"
    return _with_reasons(text, row, ("tick",))


def floor_line(floor: dict) -> str:
    """The progress line of the scheduler floor."""
    lateness = floor["lateness"]
    text = f"lateness p50 {ms(lateness, 'p50_ms')} ms, p99 {ms(lateness, 'p99_ms')} ms"
    return _with_reasons(text, floor, ("lateness",))


def swarm_line(row: dict) -> str:
    """The progress line of a swarm row."""
    age, jitter = row["age"], row["jitter"]
    text = (
        f"age p50 {ms(age, 'p50_ms')} ms, p99 {ms(age, 'p99_ms')} ms; jitter p99 {ms(jitter, 'p99_ms')} ms, "
        f"{row['missed_deadlines']} deadlines missed"
    )
    return _with_reasons(text, row, ("age", "jitter"))


def host_pauses_line(host: dict) -> str:
    """A `ProbeResult.summary` as one line; a probe that failed, with why."""
    if "error" in host:
        return f"host pauses: not measured ({host['error']})"
    return (
        f"host pauses (every CPU stopped; {host['priority']} probes on CPUs {host['cpus']}): {host['pauses']} "
        f"pauses, {100 * host['paused_share']:.1f} % of {host['window_s']:.0f} s, median "
        f"{host['pause_median_ms'] or 0:.1f} ms, longest {host['pause_max_ms'] or 0:.1f} ms; each CPU stopped "
        + ", ".join(f"{100 * share:.1f} %" for share in host["cpu_stopped_share"])
    )


def memory_monitor_line(monitor: dict) -> str:
    """One of `host.memory_monitor`'s monitors as one line."""
    sample = "?" if monitor["sample_ms"] is None else f"{monitor['sample_ms']:g}"
    actions = ", ".join(monitor["actions"]) or "none"
    return f"kernel memory monitor: DAMON {monitor['operations']}, sampling every {sample} ms, actions {actions}"


def hostcheck_text(result: dict) -> str:
    """`run_hostcheck`'s result as a few lines."""
    host, floor = result["host_pauses"], result["scheduler_floor"]
    outside = floor.get("outside_host_pauses", {}).get("lateness")
    lines = [
        f"{floor['loops']} empty {floor['rate_hz']:g} Hz loops for {result['seconds']:g} s: "
        + floor_line(floor)
        + (f" ({ms(outside, 'p99_ms')} ms outside host pauses)" if outside is not None else ""),
        host_pauses_line(host),
        *(memory_monitor_line(monitor) for monitor in result["machine"].get("memory_monitor") or []),
        result["verdict"],
    ]
    return "\n".join(lines)


def table(result: dict) -> str:
    """The result as a short human-readable table."""
    lines = [
        f"flightstack bench at {result['rate_hz']:g} Hz, {result['seconds_per_config']:g} s per config, "
        f"policy {Path(result['policy']).name}, load average {result['machine']['load_average_start']}, "
        f"CPU pressure {result['machine']['cpu_pressure_start']} %",
        "compute per tick (ms)          p50      p99      max  cpu p50  cpu p99    ticks  slots",
    ]
    for c in result["compute"]:
        t, cpu = c["tick"], c["tick_cpu"]
        lines.append(
            f"  {c['neighbours']:>2} neighbours           {ms(t, 'p50_ms', 3, 8)} {ms(t, 'p99_ms', 3, 8)} "
            f"{ms(t, 'max_ms', 3, 8)} {ms(cpu, 'p50_ms', 3, 8)} {ms(cpu, 'p99_ms', 3, 8)} {c['ticks']:>8} "
            f"{c['policy_neighbour_slots'] if c['policy_neighbour_slots'] is not None else 'n/a':>6}"
        )
        lines += _reason_lines(c, ("tick",))
    floor = result["scheduler_floor"]
    lines.append(
        f"scheduler floor, empty loops: {floor_line(floor)}, {floor['missed_deadlines']} deadlines missed; "
        f"loops scheduled {floor.get('scheduling', 'normal')}"
    )
    lines += [memory_monitor_line(monitor) for monitor in result["machine"].get("memory_monitor") or []]
    if result.get("host_pauses") is not None:
        lines.append(host_pauses_line(result["host_pauses"]))
    lines.append("swarm over Zenoh (ms)           age p50  age p99  jit p50  jit p99  cmp p50  missed")
    for s in result["swarm"]:
        a, j, c = s["age"], s["jitter"], s["tick_compute"]
        name = f"{s['drones']} {s['schedule']} {s['tick']} x{s['processes']}"
        lines.append(
            f"  {name:<28} {ms(a, 'p50_ms', 2, 8)} {ms(a, 'p99_ms', 2, 8)} {ms(j, 'p50_ms', 2, 8)} "
            f"{ms(j, 'p99_ms', 2, 8)} {ms(c, 'p50_ms', 2, 8)} {s['missed_deadlines']:>7}"
        )
        lines += _reason_lines(s, ("age", "jitter", "tick_compute"))
    lines.append("targets")
    for row in result["targets"]:
        verdict = "met" if row["met"] else "NOT met"
        measured = f"{ms(row, 'measured_ms', 3)} ms" + (f" ({row['reason']})" if "reason" in row else "")
        lines.append(f"  {row['what']}: {measured} (<= {row['target_ms']:g} ms) {verdict}")
        if "measured_outside_host_pauses_ms" in row:
            outside = row["measured_outside_host_pauses_ms"]
            share = row["excluded_share"]
            left_out = "" if share is None else f" ({100 * share:.1f} % of samples left out)"
            lines.append(
                f"    outside host pauses{left_out}: "
                + (
                    f"{outside:.3f} ms, " + ("met" if row["met_outside_host_pauses"] else "NOT met")
                    if outside is not None
                    else "no sample left"
                )
            )
        if "note" in row:
            lines.append(f"    {row['note']}")
    return "\n".join(lines)


def _reason_lines(row: dict, names: tuple[str, ...]) -> list[str]:
    """Below a table row that could not measure: its failure, or each figure without samples and why."""
    if "error" in row:
        return [f"    failed: {row['error']}"]
    return [f"    no samples, {note}" for note in unmeasured(row, names)]


# The panels of `plot_timelines`: (timeline name, target in ms, what it shows).
PLOT_PANELS = (
    ("floor lateness", TARGETS_MS["jitter_p99_6_loops"], f"{JITTER_DRONES} empty loops: wake-up lateness"),
    (
        f"{JITTER_DRONES} independent full x1 jitter",
        TARGETS_MS["jitter_p99_6_loops"],
        f"{JITTER_DRONES} DroneLoops, one process: wake-up lateness",
    ),
    (
        f"{JITTER_DRONES} independent full x{JITTER_DRONES} jitter",
        TARGETS_MS["jitter_p99_6_loops"],
        f"{JITTER_DRONES} DroneLoops, one process each, independent phases: wake-up lateness",
    ),
    (
        f"{JITTER_DRONES} aligned full x{JITTER_DRONES} jitter",
        TARGETS_MS["jitter_p99_6_loops"],
        f"{JITTER_DRONES} DroneLoops, one process each, aligned: wake-up lateness",
    ),
    ("16 aligned link x16 age", TARGETS_MS["age_p99_16_drones"], "16 drones, one process each: neighbour-state age"),
)


def plot_timelines(timelines: Timelines, pauses_s: np.ndarray | None, out_png: str | Path) -> Path:
    """One panel per `PLOT_PANELS` entry present in `timelines` with samples: each sample (ms, log scale)
    over the seconds of its run, the host pauses shaded, the target dashed, p99 with and without the paused
    samples in the title. A PNG at out_png."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [panel for panel in PLOT_PANELS if panel[0] in timelines and len(timelines[panel[0]])]
    figure = Figure(figsize=(10, 2.4 * max(len(panels), 1)), constrained_layout=True)
    FigureCanvasAgg(figure)
    pauses = np.zeros((0, 2)) if pauses_s is None else np.asarray(pauses_s, dtype=float).reshape(-1, 2)
    for i, (name, target_ms, what) in enumerate(panels):
        ax = figure.add_subplot(len(panels), 1, i + 1)
        samples = timelines[name]
        t0, t1 = float(samples[:, 0].min()), float(samples[:, 0].max())
        values_ms = samples[:, 1] * 1e3
        shown = np.maximum(values_ms, 1e-3)  # a log axis: a zero lateness drawn at 1 us
        ax.scatter(samples[:, 0] - t0, shown, s=3, color="tab:blue", label="sample")
        for start, end in pauses[(pauses[:, 1] > t0) & (pauses[:, 0] < t1)]:
            ax.axvspan(start - t0, end - t0, color="tab:red", alpha=0.25, lw=0)
        ax.axhline(target_ms, color="k", ls="--", lw=1, label=f"target {target_ms:g} ms")
        ax.set_yscale("log")
        ax.set_ylabel("ms")
        hit = overlapping(pauses, samples[:, 0] - samples[:, 1], samples[:, 0]) if len(pauses) else None
        p99 = np.percentile(values_ms, 99)
        title = f"{what}: p99 {p99:.2f} ms"
        if hit is not None and (~hit).any():
            title += f", {np.percentile(values_ms[~hit], 99):.2f} ms outside host pauses (shaded)"
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
    if panels:
        figure.axes[-1].set_xlabel("seconds into the run")
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    return out
