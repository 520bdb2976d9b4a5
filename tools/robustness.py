"""The main job's robustness table: `flightstack demo --seed k` for a range of seeds, and the in-process
evaluation of the demo scenario (`sim-bullet eval --scenario demo`) for each controller, written as
robustness.json and robustness.md. Rerun it whenever the default policy changes; docs/robustness.md holds
the table of the shipped one.

    .venv/bin/python tools/robustness.py --out runs/robustness           # seeds 0-9, 100 episodes: ~20 min

Each demo runs as a user would run it (the real command, one process tree at a time, nothing else started
beside it), so its loop timing is the machine's; each evaluation flies `--episodes` episodes from the
evaluation seed. Progress lines go to stderr; `--json` prints the result on stdout.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from flightstack.arguments import CommandLineParser, count
from flightstack.policy_runtime import SHIPPED_POLICY

REPO = Path(__file__).resolve().parents[1]
CONTROLLERS = {"swarm-v3 (shipped)": str(SHIPPED_POLICY), "chain teacher": "chain", "baseline": "baseline"}
DEMO_TIMEOUT_S = 400.0


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run_demo(seed: int, out: Path) -> dict:
    """One `flightstack demo --seed` run; its report's headline (or why there is none)."""
    started = time.monotonic()
    command = [sys.executable, "-m", "flightstack.cli", "demo", "--seed", str(seed), "--out", str(out)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=DEMO_TIMEOUT_S, cwd=REPO)
        code = done.returncode
    except subprocess.TimeoutExpired:
        code = None
    return demo_row(seed, out, code, time.monotonic() - started)


def demo_row(seed: int, out: Path, code: int | None, wall_s: float) -> dict:
    """The table's row of one demo run from its run directory's report.json."""
    report_path = out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    per_drone = report.get("per_drone", [])
    missed = [
        (r.get("missed_ticks") or 0) / max((r.get("ticks") or 0) + (r.get("missed_ticks") or 0), 1) for r in per_drone
    ]
    p99 = [r["compute_ms"]["p99_ms"] for r in per_drone if (r.get("compute_ms") or {}).get("p99_ms") is not None]
    p50 = [r["compute_ms"]["p50_ms"] for r in per_drone if (r.get("compute_ms") or {}).get("p50_ms") is not None]
    return {
        "seed": seed,
        "exit_code": code,
        "success": bool(report.get("success")),
        "failures": report.get("failures", ["no report written" if code is not None else "timed out"]),
        "wall_s": round(wall_s, 1),
        "followers_through_alley": report.get("followers_through_alley"),
        "followers": report.get("followers"),
        "waypoints": f"{report.get('waypoints_reached')}/{report.get('waypoints_total')}",
        "takeover_s": report.get("takeover_s"),
        "min_inter_drone_m": report.get("min_inter_drone_m"),
        "compute_p50_ms_max": max(p50) if p50 else None,
        "compute_p99_ms_max": max(p99) if p99 else None,
        "missed_ticks_max_fraction": max(missed) if missed else None,
        "loops_held": (report.get("loops") or {}).get("held"),
    }


def run_eval(policy: str, episodes: int) -> dict:
    from sim_bullet.eval import evaluate

    metrics = evaluate(policy, "demo", episodes)["metrics"]
    keep = ("mission_completed", "intra_swarm_collisions", "collisions.obstacle", "alley_passage_fraction",
            "drones_lost_fraction")  # fmt: skip
    return {name: metrics[name] for name in keep if name in metrics}


def markdown(result: dict) -> str:
    def interval(m: dict) -> str:
        return f"{m['mean']:.2f} [{m['ci95'][0]:.2f}, {m['ci95'][1]:.2f}]"

    lines = [
        f"`flightstack demo --seed k` (swarm-v3, 6 drones), {result['machine']}:",
        "",
        "| seed | result | followers through | waypoints | takeover (s) | closest (m) | compute p50 / p99 (ms, worst "
        "drone) | missed ticks (worst drone) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for d in result["demos"]:
        outcome = "SUCCESS" if d["success"] else "FAILED: " + "; ".join(d["failures"])
        timing = (
            "-" if d["compute_p50_ms_max"] is None else f"{d['compute_p50_ms_max']:.2f} / {d['compute_p99_ms_max']:.2f}"
        )
        missed = "-" if d["missed_ticks_max_fraction"] is None else f"{100 * d['missed_ticks_max_fraction']:.2f} %"
        takeover = "-" if d["takeover_s"] is None else f"{d['takeover_s']:.2f}"
        closest = "-" if d["min_inter_drone_m"] is None else f"{d['min_inter_drone_m']:.2f}"
        lines.append(
            f"| {d['seed']} | {outcome} | {d['followers_through_alley']}/{d['followers']} | {d['waypoints']} | "
            f"{takeover} | {closest} | {timing} | {missed} |"
        )
    wins = sum(d["success"] for d in result["demos"])
    lines += ["", f"{wins} of {len(result['demos'])} seeds succeed.", ""]
    lines += [
        f"`sim-bullet eval --scenario demo --episodes {result['episodes']}` (mean [95 % interval]):",
        "",
        "| controller | mission completed | intra-swarm collisions | obstacle collisions | alley passage | "
        "drones lost |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in result["evals"].items():
        cells = [interval(m[key]) for key in ("mission_completed", "intra_swarm_collisions", "collisions.obstacle",
                                              "alley_passage_fraction", "drones_lost_fraction")]  # fmt: skip
        lines.append(f"| {name} | {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = CommandLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=count, default=10, help="demo seeds 0 .. N-1")
    parser.add_argument("--episodes", type=count, default=100, help="evaluation episodes per controller")
    parser.add_argument("--out", default="runs/robustness", help="directory of the demo runs and the table")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {
        "machine": f"{platform.machine()} with {os.cpu_count()} CPUs",
        "episodes": args.episodes,
        "demos": [],
        "evals": {},
    }
    started = time.monotonic()
    for k in range(args.seeds):
        result["demos"].append(run_demo(k, out / f"demo-seed{k}"))
        done = result["demos"][-1]
        rate = (k + 1) / (time.monotonic() - started)
        say(f"[robustness] demo seed {k}: {'SUCCESS' if done['success'] else 'FAILED'} in {done['wall_s']} s; "
            f"{k + 1}/{args.seeds}, ETA {(args.seeds - k - 1) / rate:.0f} s for the demos")  # fmt: skip
    for name, policy in CONTROLLERS.items():
        say(f"[robustness] evaluating {name} on {args.episodes} demo episodes")
        result["evals"][name] = run_eval(policy, args.episodes)  # its own progress line per batch
    (out / "robustness.json").write_text(json.dumps(result, indent=2))
    (out / "robustness.md").write_text(markdown(result))
    say(f"[robustness] wrote {out / 'robustness.md'} and robustness.json in {time.monotonic() - started:.0f} s")
    if args.json:
        print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
