"""`sim-bullet bench`, short: one configuration in-process for a second, the spawned-process runner on two
tiny swarms, and the command line's wiring. No speed targets here: those belong to the benchmark's own run."""

from __future__ import annotations

import io
import json
from dataclasses import asdict, fields
from pathlib import Path
from types import SimpleNamespace

import pytest

from sim_bullet import bench
from sim_bullet.bench import EPISODE_S, BenchResult, run_bench, run_config
from sim_bullet.cli import main


def test_one_configuration_reports_consistent_numbers() -> None:
    result = run_config(8, 1, seconds=1.0)
    assert (result.drones_per_area, result.areas, result.drones) == (8, 1, 8)
    assert result.physics_rate_hz == 240 and result.policy_rate_hz == 48
    assert result.rays_per_drone == 12
    assert result.policy_steps > 0 and result.agent_steps_per_s > 0
    assert 0.0 < result.sim_s <= 1.0 + 0.5  # simulator time only, inside the one-second loop
    # Only live drones count, so at most every drone at every step; the physics rate is 5 substeps per step.
    decisions = result.agent_steps_per_s * result.sim_s
    assert decisions <= result.drones * result.policy_steps * 1.001 + 1
    assert decisions >= 0.5 * result.drones * result.policy_steps  # crashes are rare, areas are reset
    assert result.physics_drone_steps_per_s == pytest.approx(5 * result.agent_steps_per_s, rel=1e-3)
    # The single area ends an episode every EPISODE_S of simulated time, besides any reset for crashes.
    assert result.area_resets >= result.policy_steps // round(EPISODE_S * 48)
    assert 0 <= result.crashes
    assert result.peak_rss_mb > 0


@pytest.mark.slow
def test_run_bench_runs_each_configuration_in_its_own_process() -> None:
    """About 5 s: two 1 s configurations plus a process start each."""
    result = run_bench(quick=True, sizes=((2, 1), (2, 2)), seconds=1.0)
    assert result["benchmark"] == "sim_bullet.step"
    assert result["quick"] is True and result["seconds_per_config"] == 1.0
    rows = result["configs"]
    assert [(r["drones_per_area"], r["areas"], r["drones"]) for r in rows] == [(2, 1, 2), (2, 2, 4)]
    assert all(set(r) == {f.name for f in fields(BenchResult)} for r in rows)
    assert all(r["agent_steps_per_s"] > 0 and r["policy_steps"] > 0 and r["peak_rss_mb"] > 0 for r in rows)
    ratio = result["cost_per_decision_vs_smallest"]
    assert ratio[0] == 1.0
    assert ratio[1] == pytest.approx(rows[0]["agent_steps_per_s"] / rows[1]["agent_steps_per_s"], abs=1e-3)
    assert json.loads(json.dumps(result)) == result


FAKE_ROW = asdict(
    BenchResult(
        drones_per_area=8,
        areas=1,
        drones=8,
        physics_rate_hz=240.0,
        policy_rate_hz=48.0,
        rays_per_drone=12,
        policy_steps=100,
        sim_s=0.5,
        agent_steps_per_s=1600.0,
        physics_drone_steps_per_s=8000.0,
        area_resets=0,
        crashes=0,
        peak_rss_mb=200.0,
    )
)


@pytest.mark.parametrize(("quick", "seconds"), [(True, 4.0), (False, 20.0)])
def test_each_configuration_runs_4_s_when_quick_and_20_s_otherwise(
    monkeypatch: pytest.MonkeyPatch, quick: bool, seconds: float
) -> None:
    started: list[tuple] = []

    class Context:  # the spawn context, recording what each worker would be given instead of starting it
        @staticmethod
        def Queue() -> None:
            return None

        @staticmethod
        def Process(target, args: tuple) -> SimpleNamespace:
            return SimpleNamespace(start=lambda: started.append(args[0]))  # (drones, areas, seconds)

    monkeypatch.setattr(bench.mp, "get_context", lambda method: Context)
    monkeypatch.setattr(bench, "_result_of", lambda proc, queue: FAKE_ROW)
    result = run_bench(quick=quick, sizes=((8, 1),), progress=io.StringIO())
    assert started == [(8, 1, seconds)] and result["seconds_per_config"] == seconds


@pytest.fixture
def fake_bench(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Replace the runner: the command line's job is to choose quick or not and to write what it returns."""
    calls: list[bool] = []

    def fake(quick: bool = False, **_) -> dict:
        calls.append(quick)
        return {"benchmark": "sim_bullet.step", "quick": quick, "configs": [FAKE_ROW]}

    monkeypatch.setattr(bench, "run_bench", fake)
    return calls


def test_bench_command_prints_and_writes_the_json(
    fake_bench: list[bool], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert fake_bench == [True]
    assert printed["configs"] == [FAKE_ROW]
    assert json.loads(out.read_text()) == printed


def test_bench_command_prints_one_line_per_configuration(
    fake_bench: list[bool], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench"]) == 0
    assert fake_bench == [False]
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1
    assert "1,600 agent steps/s" in lines[0] and "200 MB" in lines[0]


def test_main_json_is_the_runner_result(fake_bench: list[bool]) -> None:
    assert json.loads(bench.main_json(quick=True))["configs"] == [FAKE_ROW]
    assert fake_bench == [True]
