"""The demo's report: what the mission achieved, from the SITL's ground truth (`sitl/flight.npz`,
`sitl/metrics.json`) and each drone's own record (`drone_<i>.jsonl` flight log, `drone_<i>.summary.json`).
`build_report` writes report.md (with a timeline plot, timeline.png) and returns the data the caller writes
as report.json.

Ground truth decides what happened to the vehicles (alive, collisions, through the alley); the drones'
records decide what the swarm decided (who led when, the takeover, the waypoints). A missing or unreadable
file makes its part of the report empty and, where success depends on it, a named failure, never a crash.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .demo import DemoPlan

SUCCESS_RULE = (
    "the acting leader reached every waypoint of the mission after the takeover (and a follower did take over "
    "when a leader failure was scripted); no follower was lost (every drone but the failed leader landed by "
    "itself and none crashed); no intra-swarm collision"
)


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object from a file a process wrote (a summary, a record); None if it is missing, cut off or
    not an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _drone_log(path: Path) -> dict[str, Any]:
    """Ticks (t, x, y, role, leader, safety state) and events of one drone's flight log; empty if unreadable.
    t is the tick's time on the swarm's timebase (the ground station's clock, `swarm_t_s`), so that drones
    with clocks of their own line up with each other and with the ground station's events."""
    from ..flightlog import FlightLogError, read_log

    try:
        contents = read_log(path)
    except (OSError, FlightLogError):
        return {"ticks": [], "events": []}
    ticks = [
        (
            r.get("swarm_t_s", r["t_s"]),
            r["position_m"][0],
            r["position_m"][1],
            r["role"],
            r["leader"],
            r["safety"]["state"],
        )
        for r in contents.ticks()
    ]
    return {"ticks": ticks, "events": [r for r in contents.records if "event" in r]}


def _ground_truth(out: Path, drones: int, exit_x_m: float | None) -> dict[str, Any] | None:
    """Per drone from the SITL's flight.npz: alive at the end, through the alley, collisions by kind."""
    import numpy as np

    try:
        data = np.load(out / "sitl" / "flight.npz")
    except (OSError, ValueError):
        return None
    with data:
        pos, alive = data["pos_m"], data["alive"]
        kinds, who = data["collision_kind"].tolist(), data["collision_drone"].tolist()
    per_drone = []
    for i in range(drones):
        through = None if exit_x_m is None else bool(np.any((pos[:, i, 0] > exit_x_m) & alive[:, i]))
        collisions = Counter(kind for kind, d in zip(kinds, who, strict=True) if d == i)
        per_drone.append({"alive": bool(alive[-1, i]), "through_alley": through, "collisions": dict(collisions)})
    return {"drones": per_drone}


def _processes(rows: list[dict[str, Any]], usage: dict[str, dict]) -> dict[str, Any]:
    """Every process's CPU share (1.0: one CPU busy all the time) and threads over the mission: the drones'
    as they report them, the others' as the ground station measured them; with the machine's CPU count."""
    table = [
        {"process": f"drone {r['drone']}", "scheduling": r.get("scheduling"), **r.get("process", {})} for r in rows
    ]
    table += [{"process": name, "scheduling": "normal", **figures} for name, figures in usage.items()]
    shares = [p["cpu_share"] for p in table if p.get("cpu_share") is not None]
    return {"rows": table, "cpu_share_total": round(sum(shares), 3) if shares else None, "cpus": os.cpu_count()}


def _process_table(report: dict[str, Any]) -> list[str]:
    processes = report["processes"]
    ticks = {f"drone {r['drone']}": r for r in report["per_drone"]}
    lines = [
        "| process | scheduling | CPU share | threads | ticks (missed) | tick compute p50 / p99 (ms) | "
        "tick CPU p50 / p99 (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in processes["rows"]:
        r = ticks.get(p["process"], {})
        share = "-" if p.get("cpu_share") is None else f"{p['cpu_share']:.2f}"
        timing = (
            f"{r['ticks']} ({r['missed_ticks']}) | {_percentile_text(r.get('compute_ms'))} | "
            f"{_percentile_text(r.get('cpu_ms'))}"
            if r
            else "- | - | -"
        )
        lines.append(
            f"| {p['process']} | {p.get('scheduling') or '-'} | {share} | {p.get('threads') or '-'} | {timing} |"
        )
    total = processes["cpu_share_total"]
    lines += [
        "",
        f"CPU share: CPU seconds over the mission's wall seconds (1.00 is one CPU busy all the time); all together "
        f"{'-' if total is None else f'{total:.2f}'} of the {processes['cpus']} CPUs of this computer. Tick "
        "compute is wall time from the tick's start to its setpoint, waits for a CPU included; tick CPU is the "
        "loop thread's own CPU time in it.",
    ]
    return lines


def _percentile_text(block: dict | None) -> str:
    if not block or block.get("p50_ms") is None:
        return "-"
    return f"{block['p50_ms']:.2f} / {block['p99_ms']:.2f}"


def _timeline_png(out: Path, logs: dict[int, dict], events: dict[str, float], kill_s: float | None) -> bool:
    """x over mission time for every drone (thick while it leads), the kill and the takeover marked; False
    (nothing drawn) when no drone logged a tick or matplotlib is missing."""
    if not any(log["ticks"] for log in logs.values()):
        return False
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    go = events.get("go_s", 0.0)
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=100)
    for i, log in sorted(logs.items()):
        ticks = log["ticks"]
        if not ticks:
            continue
        t = [r[0] - go for r in ticks]
        x = [r[1] for r in ticks]
        (line,) = ax.plot(t, x, lw=1.0, label=f"drone {i}")
        lead_t = [ti if r[3] == "leader" else math.nan for ti, r in zip(t, ticks, strict=True)]
        ax.plot(lead_t, x, lw=3.0, color=line.get_color(), alpha=0.6)
    if kill_s is not None:
        ax.axvline(kill_s - go, color="red", ls="--", lw=1, label="leader motors cut")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("x east (m), estimate")
    ax.set_title("the swarm along the mission (thick: leading)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "timeline.png")
    plt.close(fig)
    return True


LOOP_MISSED_MAX = 0.01
"""The loops held their rate when every drone missed fewer than this share of its ticks ..."""
LOOP_COMPUTE_P99_PERIODS = 0.25
"""... and its tick's compute p99 (wall time, waits for the CPU included) stayed within this share of a period."""


def loop_verdict(rate_hz: float, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Whether the drones' loops (per-drone report rows) held their rate (LOOP_MISSED_MAX,
    LOOP_COMPUTE_P99_PERIODS), in words: when not, the machine could not give them the CPU when their
    deadlines came."""
    limit_ms = LOOP_COMPUTE_P99_PERIODS * 1e3 / rate_hz if rate_hz else math.inf
    late = []
    for r in rows:
        ticks, missed = r.get("ticks") or 0, r.get("missed_ticks") or 0
        share = missed / (ticks + missed) if ticks + missed else 0.0
        p99 = (r.get("compute_ms") or {}).get("p99_ms")
        if share >= LOOP_MISSED_MAX or (p99 is not None and p99 > limit_ms):
            text = f"drone {r['drone']} missed {100 * share:.1f} % of its ticks"
            late.append(text if p99 is None else f"{text}, compute p99 {p99:.1f} ms")
    held = not late
    if held:
        verdict = (
            f"the loops held {rate_hz:g} Hz: every drone missed under {100 * LOOP_MISSED_MAX:g} % of its ticks "
            f"and its tick compute p99 stayed under {limit_ms:.1f} ms"
        )
    else:
        verdict = (
            f"this machine did not hold the loops' {rate_hz:g} Hz ({'; '.join(late)}; limits: under "
            f"{100 * LOOP_MISSED_MAX:g} % missed, compute p99 under {limit_ms:.1f} ms): "
            + (
                "fewer drones or more CPUs would let them keep it"
                if all(str(r.get("scheduling") or "").startswith("SCHED_FIFO") for r in rows)
                else "a real-time priority for the loops (--realtime-priority), fewer drones or more CPUs would "
                "let them keep it"
            )
        )
    return {"held": held, "verdict": verdict, "rate_hz": rate_hz, "compute_p99_limit_ms": limit_ms}


def build_report(
    out: Path,
    plan: DemoPlan,
    events: dict[str, float],
    outcome: str,
    timed_out: bool,
    wall_s: float,
    usage: dict[str, dict] | None = None,
) -> dict[str, Any]:
    """report.md and the report's data (returned; the caller writes report.json). `usage`: CPU share and
    threads over the mission of the processes the ground station runs besides the drones (by name)."""
    n = plan.drones
    summaries: dict[int, Any] = {i: read_json(out / f"drone_{i}.summary.json") for i in range(n)}
    logs = {i: _drone_log(out / f"drone_{i}.jsonl") for i in range(n)}
    sitl = read_json(out / "sitl" / "metrics.json")
    truth = _ground_truth(out, n, plan.alley_exit_x_m)
    failed = [i for i, s in summaries.items() if s and s.get("killed_at_s") is not None]
    kill_s = summaries[failed[0]].get("killed_at_swarm_s", summaries[failed[0]]["killed_at_s"]) if failed else None
    flown = [i for i in range(n) if i not in failed]
    leaders = Counter(summaries[i]["leader"] for i in flown if summaries[i])
    acting = leaders.most_common(1)[0][0] if leaders else None
    acting_summary = summaries.get(acting) if acting is not None else None
    takeover_s = takeover_by = agreed_s = None
    if kill_s is not None:
        # The first surviving drone to tick as leader after the kill took over; the swarm agreed once every
        # drone still flying at the end follows the acting leader.
        firsts: dict[int, Any] = {
            i: next((r[0] for r in logs[i]["ticks"] if r[3] == "leader" and r[0] >= kill_s), None) for i in flown
        }
        firsts = {i: t for i, t in firsts.items() if t is not None}
        if firsts:
            takeover_by = min(firsts, key=firsts.__getitem__)
            takeover_s = firsts[takeover_by] - kill_s
        adopted = [
            next((r[0] for r in logs[i]["ticks"] if r[0] >= kill_s and r[4] == acting), None)
            for i in flown
            if summaries[i] and summaries[i].get("landed")
        ]
        if adopted and all(t is not None for t in adopted):
            agreed_s = max(t for t in adopted if t is not None) - kill_s
    reached = acting_summary["waypoints_reached"] if acting_summary else 0
    finished = bool(acting_summary and acting_summary.get("mission_finished"))
    rows, lost = [], []
    for i in range(n):
        s = summaries[i] or {}
        gt = truth["drones"][i] if truth else {}
        role = "failed leader" if i in failed else "acting leader" if i == acting else "follower"
        states = Counter(r[5] for r in logs[i]["ticks"])
        ok = s.get("landed") and s.get("exit_code") == 0 and gt.get("alive", True)
        if i not in failed and not ok:
            lost.append(i)
        stats = s.get("stats", {})
        rows.append(
            {
                "drone": i,
                "role": role,
                "through_alley": gt.get("through_alley"),
                "alive": gt.get("alive"),
                "collisions": gt.get("collisions", {}),
                "landed": s.get("landed"),
                "exit_code": s.get("exit_code"),
                "stop_reason": stats.get("stop_reason", s.get("error", "no summary")),
                "ticks": stats.get("ticks"),
                "missed_ticks": stats.get("missed_ticks"),
                "lateness_ms": stats.get("lateness"),
                "compute_ms": stats.get("compute"),
                "cpu_ms": stats.get("cpu"),
                "scheduling": s.get("scheduling"),
                "process": s.get("process") or {},
                "safety_states": dict(states),
                "refused": s.get("refused_by_reason") or {},
                "error": s.get("error", "no summary written"),
            }
        )
    followers = [r for r in rows if r["role"] != "failed leader"]
    through = sum(1 for r in followers if r["through_alley"])
    collisions = (sitl or {}).get("collisions", {})
    intra = int(collisions.get("drone", 0))
    failures = []
    if timed_out:
        failures.append("wall-clock limit reached")
    if plan.fail_at_s is not None and not failed:
        failures.append("the scripted leader failure did not happen")
    if plan.fail_at_s is not None and failed and takeover_s is None:
        failures.append("no follower took over")
    if not finished:
        failures.append(f"the acting leader reached {reached}/{plan.waypoints_total} waypoints")
    if lost:
        failures.append(f"followers lost: {lost}")
    if intra:
        failures.append(f"{intra} intra-swarm collision(s)")
    if sitl is None:
        failures.append("no ground-truth record from the SITL")
    success = not failures
    timeline = _timeline_png(out, logs, events, kill_s)
    report = {
        "scenario": plan.scenario_name,
        "seed": plan.seed,
        "drones": n,
        "policy": plan.configs[0].policy if plan.configs else None,
        "success": success,
        "failures": failures,
        "success_rule": SUCCESS_RULE,
        "outcome": outcome,
        "wall_s": round(wall_s, 1),
        "leader_failure_s": plan.fail_at_s,
        "failed_leader": failed[0] if failed else None,
        "acting_leader": acting,
        "takeover_s": takeover_s,
        "takeover_by": takeover_by,
        "swarm_agreed_s": agreed_s,
        "waypoints_reached": reached,
        "waypoints_total": plan.waypoints_total,
        "followers_through_alley": through,
        "followers": len(followers),
        "drones_lost": len(lost),
        "collisions": collisions,
        "min_inter_drone_m": (sitl or {}).get("min_inter_drone_m"),
        "refused_messages": sum(sum(r["refused"].values()) for r in rows),
        "per_drone": rows,
        "processes": _processes(rows, usage or {}),
        "loops": loop_verdict(plan.configs[0].loop.rate_hz if plan.configs else 0.0, rows),
    }
    (out / "report.md").write_text(_markdown(report, plan, timeline))
    return report


def _markdown(report: dict[str, Any], plan: DemoPlan, timeline: bool) -> str:
    def number(value: float | None, unit: str = "", digits: int = 2) -> str:
        return "-" if value is None else f"{value:.{digits}f}{unit}"

    collisions = report["collisions"]
    lines = [
        f"# flightstack demo: {report['scenario']} ({report['drones']} drones, seed {report['seed']}, "
        f"policy {report['policy']})",
        "",
        f"**{'SUCCESS' if report['success'] else 'FAILED'}**"
        + ("" if report["success"] else ": " + "; ".join(report["failures"])),
        "",
        f"Success means: {report['success_rule']}.",
        "",
        f"The mission phase ended because: {report['outcome']}. Wall time {report['wall_s']} s.",
        "",
        "![the flight (SITL ground truth)](sitl/flight.gif)",
        "",
        "| metric | value |",
        "|---|---|",
        f"| followers through the alley | {report['followers_through_alley']} / {report['followers']} |",
        f"| intra-swarm collisions | {collisions.get('drone', '-')} |",
        f"| obstacle collisions | {collisions.get('obstacle', '-')} (boundary {collisions.get('boundary', '-')}) |",
        f"| drones lost (the failed leader not counted) | {report['drones_lost']} |",
        f"| leader failure (mission time) | {number(report['leader_failure_s'], ' s')} (drone "
        f"{report['failed_leader']}) |",
        f"| takeover time (motors cut to the new leader's first tick as leader) | "
        f"{number(report['takeover_s'], ' s', 3)} (drone {report['takeover_by']}) |",
        f"| every landed drone follows the acting leader (drone {report['acting_leader']}) after | "
        f"{number(report['swarm_agreed_s'], ' s', 3)} |",
        f"| waypoints reached / total | {report['waypoints_reached']} / {report['waypoints_total']} |",
        f"| closest approach of two drones | {number(report['min_inter_drone_m'], ' m')} |",
        f"| messages refused by the drones (garbage, forgeries, other versions) | {report['refused_messages']} |",
        "",
        "## Per drone",
        "",
        "| drone | role | through alley | collisions | landed | loop lateness p50 / p99 (ms) | "
        "compute p50 / p99 (ms) | ticks (missed) | safety states seen | refused messages | loop ended |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["per_drone"]:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(r["collisions"].items())) or "none"
        states = ", ".join(f"{k} {v}" for k, v in sorted(r["safety_states"].items())) or "-"
        refused = ", ".join(f"{k} {v}" for k, v in sorted(r["refused"].items())) or "none"
        lines.append(
            f"| {r['drone']} | {r['role']} | {r['through_alley']} | {kinds} | {r['landed']} | "
            f"{_percentile_text(r['lateness_ms'])} | {_percentile_text(r['compute_ms'])} | "
            f"{r['ticks']} ({r['missed_ticks']}) | {states} | {refused} | {r['stop_reason']} |"
        )
    lines += [
        "",
        "## Loop timing and CPU",
        "",
        f"{report['loops']['verdict'][0].upper()}{report['loops']['verdict'][1:]}.",
        "",
    ]
    lines += _process_table(report)
    lines += ["", "![trajectories (SITL ground truth)](sitl/trajectories.png)", ""]
    if timeline:
        lines += ["![x along the mission, from the drones' own estimates](timeline.png)", ""]
    lines += [
        "## Files",
        "",
        "- `drone_<i>.json`: each drone's full onboard config; `drone_<i>.log`: its process output;",
        "  `drone_<i>.jsonl`: its flight log (every tick); `drone_<i>.summary.json`: its summary",
        "- `sitl/`: the SITL's ground truth (flight.jsonl as it flew, flight.npz, metrics.json, trajectories.png,",
        "  flight.gif); `sitl.log`",
        "- `scenario.yaml`: the resolved scenario; `report.json`: this report's data",
        "",
    ]
    return "\n".join(lines)


__all__ = ["LOOP_COMPUTE_P99_PERIODS", "LOOP_MISSED_MAX", "SUCCESS_RULE", "build_report", "loop_verdict"]
