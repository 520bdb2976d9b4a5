"""tools/robustness.py's table: a row per demo run from its report.json (success, the worst drone's timing,
a run that wrote no report), and the markdown of the demo and evaluation tables."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from tests.support import REPO

spec = importlib.util.spec_from_file_location("robustness", REPO / "tools" / "robustness.py")
assert spec is not None and spec.loader is not None
robustness = importlib.util.module_from_spec(spec)
spec.loader.exec_module(robustness)


def write_report(folder: Path, success: bool, drones: list[tuple[int, int, float, float]]) -> Path:
    """A run directory whose report.json has per-drone (ticks, missed, compute p50, p99)."""
    folder.mkdir(parents=True)
    per_drone = [
        {"drone": i, "ticks": t, "missed_ticks": m, "compute_ms": {"p50_ms": p50, "p99_ms": p99}}
        for i, (t, m, p50, p99) in enumerate(drones)
    ]
    report = {
        "success": success,
        "failures": [] if success else ["the acting leader reached 2/4 waypoints"],
        "followers_through_alley": 5,
        "followers": 5,
        "waypoints_reached": 4 if success else 2,
        "waypoints_total": 4,
        "takeover_s": 0.52,
        "min_inter_drone_m": 0.27,
        "per_drone": per_drone,
        "loops": {"held": success},
    }
    (folder / "report.json").write_text(json.dumps(report))
    return folder


def test_a_row_takes_the_worst_drones_timing_and_a_missing_report_is_a_failure(tmp_path: Path) -> None:
    run = write_report(tmp_path / "ok", True, [(1000, 0, 1.5, 3.0), (990, 10, 2.5, 4.5)])
    row = robustness.demo_row(0, run, 0, 61.26)
    assert row["success"] and row["waypoints"] == "4/4" and row["wall_s"] == 61.3
    assert (row["compute_p50_ms_max"], row["compute_p99_ms_max"]) == (2.5, 4.5)
    assert row["missed_ticks_max_fraction"] == 0.01 and row["loops_held"]
    missing = robustness.demo_row(1, tmp_path / "never-written", 2, 3.0)
    assert not missing["success"] and missing["failures"] == ["no report written"]
    assert missing["compute_p50_ms_max"] is None
    assert robustness.demo_row(2, tmp_path / "hung", None, 400.0)["failures"] == ["timed out"]


def test_the_markdown_has_a_row_per_seed_the_count_and_each_controllers_intervals(tmp_path: Path) -> None:
    demos = [
        robustness.demo_row(0, write_report(tmp_path / "a", True, [(1000, 0, 1.5, 3.0)]), 0, 60.0),
        robustness.demo_row(1, write_report(tmp_path / "b", False, [(1000, 20, 9.0, 30.0)]), 1, 70.0),
    ]
    interval = {"mean": 1.0, "ci95": [1.0, 1.0], "n": 100}
    evals = {"baseline": {name: interval for name in ("mission_completed", "intra_swarm_collisions",
                                                      "collisions.obstacle", "alley_passage_fraction",
                                                      "drones_lost_fraction")}}  # fmt: skip
    text = robustness.markdown({"machine": "x86_64 with 2 CPUs", "episodes": 100, "demos": demos, "evals": evals})
    assert "| 0 | SUCCESS | 5/5 | 4/4 | 0.52 | 0.27 | 1.50 / 3.00 | 0.00 % |" in text
    assert "| 1 | FAILED: the acting leader reached 2/4 waypoints |" in text and "| 9.00 / 30.00 | 1.96 % |" in text
    assert "1 of 2 seeds succeed." in text
    assert "| baseline | 1.00 [1.00, 1.00] |" in text and "--episodes 100" in text
