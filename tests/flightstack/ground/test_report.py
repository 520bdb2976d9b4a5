"""The demo's report (flightstack.ground.report) from a run directory where nothing was written or a file is
broken: every missing part is a named failure in report.md and the returned data, never a crash. (The report of
a real flight is checked by tests/integration/test_demo.py.)"""

from __future__ import annotations

from flightstack.ground.demo import DemoPlan
from flightstack.ground.report import SUCCESS_RULE, build_report, loop_verdict


def empty_plan(tmp_path, drones: int = 3) -> DemoPlan:
    return DemoPlan(
        scenario_name="demo",
        scenario_path=tmp_path / "scenario.yaml",
        seed=0,
        drones=drones,
        episode_s=34.0,
        fail_at_s=18.2,
        waypoints_total=3,
        alley_exit_x_m=1.0,
        offboard_base=14540,
        control_endpoint="tcp/127.0.0.1:7447",
        configs=[],
        config_paths=[],
    )


def test_a_run_that_wrote_nothing_fails_with_every_reason_named(tmp_path):
    (tmp_path / "drone_1.summary.json").write_text("{not json")
    (tmp_path / "drone_2.jsonl").write_text("garbage\n")
    report = build_report(tmp_path, empty_plan(tmp_path), {}, "episode over", timed_out=True, wall_s=12.34)
    assert not report["success"] and report["wall_s"] == 12.3
    assert report["failures"] == [
        "wall-clock limit reached",
        "the scripted leader failure did not happen",
        "the acting leader reached 0/3 waypoints",
        "followers lost: [0, 1, 2]",
        "no ground-truth record from the SITL",
    ]
    assert [row["error"] for row in report["per_drone"]] == ["no summary written"] * 3
    markdown = (tmp_path / "report.md").read_text()
    assert "**FAILED**: wall-clock limit reached;" in markdown and f"Success means: {SUCCESS_RULE}." in markdown
    assert "| 2 | follower |" in markdown
    assert "timeline.png" not in markdown and not (tmp_path / "timeline.png").exists()  # no tick to draw


def test_the_loops_held_their_rate_only_when_every_drone_kept_its_ticks_and_its_compute_p99():
    def row(drone: int, ticks: int, missed: int, p99_ms: float | None) -> dict:
        return {"drone": drone, "ticks": ticks, "missed_ticks": missed, "compute_ms": {"p99_ms": p99_ms}}

    held = loop_verdict(48.0, [row(0, 1000, 9, 4.9), row(1, 2000, 0, None)])  # 0.9 % missed, 4.9 ms < 5.2 ms
    assert held["held"] and "held 48 Hz" in held["verdict"]
    assert held["compute_p99_limit_ms"] == 1e3 / 48.0 / 4
    missed = loop_verdict(48.0, [row(0, 990, 10, 2.0), row(1, 1000, 0, 2.0)])  # 1.0 % missed
    assert not missed["held"] and "drone 0 missed 1.0 % of its ticks" in missed["verdict"]
    assert "drone 1" not in missed["verdict"]
    slow = loop_verdict(48.0, [row(3, 1000, 0, 5.3)])
    assert not slow["held"] and "drone 3 missed 0.0 % of its ticks, compute p99 5.3 ms" in slow["verdict"]
    assert "--realtime-priority" in slow["verdict"]  # it ran at normal priority: the first thing to try
    realtime = loop_verdict(48.0, [row(3, 1000, 0, 5.3) | {"scheduling": "SCHED_FIFO 50"}])
    assert "--realtime-priority" not in realtime["verdict"] and "more CPUs" in realtime["verdict"]
    assert loop_verdict(48.0, [])["held"]  # nothing flew: the failures say so, not the timing
