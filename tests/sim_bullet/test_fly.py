"""`sim-bullet fly` and `render`, headless: the narrow-alley mission end to end with every file it writes,
a mission that must fail, and the metrics and departure planning on hand-built inputs with known answers."""

from __future__ import annotations

import contextlib
import io
import json
import math
from collections.abc import Callable
from dataclasses import replace
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from flightstack.guidance import GuidanceConfig
from flightstack.scenario import load_scenario, scenario_to_dict
from sim_bullet.cli import main
from sim_bullet.fly import departure_times, flight_metrics, fly, goal_slots
from sim_bullet.geometry import AreaLayout, FlightRecord

NARROW_GAP = "arena.alleys=[{center_m: [0.0, 0.0], gap_m: 0.12, length_m: 2.4}]"  # a drone is 0.13 m across


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def alley_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, Path]:
    """The main job's short form: the whole 40 s narrow-alley episode (about 2 s of CPU)."""
    run = tmp_path_factory.mktemp("fly") / "run"
    code, out, _ = run_cli(["fly", "--scenario", "narrow_alley", "--out", str(run), "--json"])
    return code, json.loads(out), run


@pytest.mark.slow
def test_the_narrow_alley_mission_succeeds(alley_run: tuple[int, dict, Path]) -> None:
    code, summary, run = alley_run
    assert code == 0
    assert summary["success"] is True
    metrics = summary["metrics"]
    assert metrics["drones"] == 6 and metrics["drones_lost"] == 0
    assert metrics["collisions"] == {"ground": 0, "obstacle": 0, "boundary": 0, "drone": 0}
    assert metrics["alley_passage_fraction"] == 1.0
    assert metrics["waypoints_finished_fraction"] == 1.0
    assert 0.0 < metrics["duration_s"] <= 40.0
    assert metrics["min_inter_drone_m"] > 2 * 0.065  # never touched
    assert json.loads((run / "summary.json").read_text()) == summary


def test_the_run_directory_holds_every_output(alley_run: tuple[int, dict, Path]) -> None:
    _, summary, run = alley_run
    assert summary["files"] == {"record": "flight.npz", "trajectories": "trajectories.png", "animation": "flight.gif"}
    with Image.open(run / "flight.gif") as gif:
        assert gif.format == "GIF"
        assert gif.n_frames > 1
    with Image.open(run / "trajectories.png") as png:
        assert png.format == "PNG"
        assert png.width > 100 and png.height > 100
        png.verify()
    data = np.load(run / "flight.npz")
    steps = len(data["t_s"])
    assert data["pos_m"].shape == (steps, 6, 3)
    assert data["vel_m_s"].shape == (steps, 6, 3) and data["alive"].shape == (steps, 6)
    assert data["area_of_drone"].tolist() == [0] * 6
    assert data["t_s"][-1] == pytest.approx(summary["metrics"]["duration_s"])
    assert np.diff(data["t_s"]) == pytest.approx(np.full(steps - 1, 1 / 48))
    assert data["alive"].all()
    # Everyone went through: the last recorded x is east of the alley's exit at x = 1.2.
    assert np.all(data["pos_m"][-1, :, 0] > 1.2)


def test_the_resolved_scenario_reloads_to_the_flown_one(alley_run: tuple[int, dict, Path]) -> None:
    _, summary, run = alley_run
    reloaded = load_scenario(run / "scenario.yaml")
    original = replace(load_scenario("narrow_alley"), seed=summary["seed"])
    assert scenario_to_dict(reloaded) == scenario_to_dict(original)


def test_seed_and_overrides_are_recorded_in_the_run_directory(tmp_path: Path) -> None:
    """A short flight (2 s) with another seed and a changed key: the resolved scenario holds both."""
    run = tmp_path / "run"
    argv = ["fly", "--scenario", "narrow_alley", "--out", str(run), "--json", "--no-gif"]
    code, out, _ = run_cli([*argv, "--seed", "7", "--duration", "2", "--set", "mission.speed_m_s=0.4"])
    summary = json.loads(out)
    assert code == 1  # two seconds is too short to finish
    assert summary["seed"] == 7 and summary["files"]["animation"] is None
    assert not (run / "flight.gif").exists()
    reloaded = load_scenario(run / "scenario.yaml")
    assert reloaded.seed == 7 and reloaded.mission.speed_m_s == 0.4
    assert len(np.load(run / "flight.npz")["t_s"]) == 2 * 48 + 1


def test_a_gap_narrower_than_a_drone_fails_the_mission(tmp_path: Path) -> None:
    run = tmp_path / "run"
    code, out, _ = run_cli(["fly", "--out", str(run), "--json", "--no-gif", "--set", NARROW_GAP])
    summary = json.loads(out)
    assert code == 1
    assert summary["success"] is False
    metrics = summary["metrics"]
    assert metrics["alley_passage_fraction"] == 0.0
    assert metrics["waypoints_finished_fraction"] == 0.0
    assert metrics["drones_lost"] == 6  # every drone hits the alley's walls, none squeezes through
    assert metrics["collisions"]["obstacle"] == 6 and metrics["collisions"]["drone"] == 0
    assert load_scenario(run / "scenario.yaml").arena.alleys[0].gap_m == 0.12


def test_a_failed_mission_prints_a_one_line_verdict(tmp_path: Path) -> None:
    code, out, _ = run_cli(["fly", "--out", str(tmp_path / "run"), "--no-gif", "--set", NARROW_GAP])
    assert code == 1
    assert out.startswith("narrow_alley: FAILED; lost 6/6")
    assert out.strip().endswith(str(tmp_path / "run"))
    assert len(out.splitlines()) == 1


@pytest.mark.slow
def test_render_rewrites_the_pictures_of_a_run(alley_run: tuple[int, dict, Path]) -> None:
    _, _, run = alley_run
    (run / "flight.gif").unlink()
    (run / "trajectories.png").unlink()
    code, out, _ = run_cli(["render", str(run)])
    assert code == 0
    assert str(run / "flight.gif") in out
    with Image.open(run / "flight.gif") as gif:
        assert gif.n_frames > 1
    with Image.open(run / "trajectories.png") as png:
        assert png.format == "PNG"


def test_a_scenario_without_waypoints_is_refused_naming_mission_waypoints(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"formation\.yaml: mission\.waypoints_m"):
        fly(load_scenario("formation"), tmp_path / "direct", gif=False)


def test_the_cli_reports_a_scenario_without_waypoints_as_a_configuration_error(tmp_path: Path) -> None:
    """Through the command line it is a configuration error (exit 2, message on stderr), not a traceback."""
    code, _, err = run_cli(["fly", "--scenario", "formation", "--out", str(tmp_path / "run")])
    assert code == 2
    assert "mission.waypoints_m" in err and "formation.yaml" in err


@pytest.fixture
def metrics_case(write_scenario: Callable[..., str]):
    """Two areas of three drones, 10 m apart, three samples, an alley whose exit is at local x = 0.5.

    Area 0: drones 0, 1, 2; drone 1 comes within 0.4 m of drone 0 at t = 1, then crashes 0.1 m from it.
    Area 1: drones 3, 4, 5; drone 4 comes within 0.3 m of drone 3 at t = 2; drone 5 is down from the start,
    0.2 m from drone 3 and east of the alley. Dead drones count for neither spacing nor passage, and drones
    of different areas are never compared."""
    scenario = load_scenario(
        write_scenario(
            **{
                "swarm.drones": 3,
                "areas": 2,
                "arena.size_m": [8.0, 4.0],
                "arena.alleys": [{"center_m": [0.0, 0.0], "gap_m": 0.5, "length_m": 1.0}],
            }
        )
    )
    local = np.zeros((3, 6, 3))
    local[:, :, 2] = 1.0
    local[:, 1, 0] = [1.0, 0.4, 0.1]  # drone 1 east of the exit at t = 0, alive then
    local[:, 2, 1] = 2.0
    local[:, 3, 0] = 0.4
    local[:, 4, 0] = [3.0, 3.0, 0.7]  # drone 4 east of the exit
    local[:, 5, 0] = 0.6  # east of the exit, but dead
    origins = np.array([[0.0, 0.0, 0.0]] * 3 + [[10.0, 0.0, 0.0]] * 3)
    pos = local + origins
    alive = np.ones((3, 6), bool)
    alive[2, 1] = False
    alive[:, 5] = False
    areas = [AreaLayout(i, (10.0 * i, 0.0), (8.0, 4.0), 2.5, (), np.zeros((3, 3))) for i in range(2)]
    record = FlightRecord(
        t_s=np.array([0.0, 1.0, 2.0]),
        pos_m=pos,
        vel_m_s=np.zeros_like(pos),
        alive=alive,
        area_of_drone=np.repeat([0, 1], 3),
        areas=areas,
        collisions=[(0.0, 5, "obstacle"), (2.0, 1, "drone"), (2.0, 0, "drone"), (2.0, 1, "ground")],
    )
    finished = np.array([True, False, True, True, True, False])
    return scenario, record, finished


def test_flight_metrics_on_a_hand_built_flight(metrics_case) -> None:
    scenario, record, finished = metrics_case
    metrics = flight_metrics(record, scenario, finished)
    assert metrics["drones"] == 6
    assert metrics["duration_s"] == 2.0
    assert metrics["drones_lost"] == 2
    assert metrics["collisions"] == {"ground": 1, "obstacle": 1, "boundary": 0, "drone": 2}
    assert metrics["waypoints_finished_fraction"] == pytest.approx(4 / 6)
    assert metrics["min_inter_drone_m"] == pytest.approx(0.3)
    assert metrics["alley_passage_fraction"] == pytest.approx(2 / 6)
    # The mean over every pair of live drones of the same area, sample by sample.
    gaps = [
        float(np.linalg.norm(record.pos_m[t, a] - record.pos_m[t, b]))
        for t in range(3)
        for area in range(2)
        for a, b in combinations(range(3 * area, 3 * area + 3), 2)
        if record.alive[t, a] and record.alive[t, b]
    ]
    assert len(gaps) == 3 + 3 + 1 + 1 + 1 + 1
    assert metrics["mean_inter_drone_m"] == pytest.approx(np.mean(gaps))
    assert metrics["min_inter_drone_m"] == pytest.approx(min(gaps))


def test_flight_metrics_with_a_single_drone_has_no_spacing(write_scenario: Callable[..., str]) -> None:
    scenario = load_scenario(write_scenario())
    pos = np.array([[[0.0, 0.0, 1.0]], [[0.1, 0.0, 1.0]]])
    area = AreaLayout(0, (0.0, 0.0), (3.0, 2.0), 2.5, (), np.zeros((1, 3)))
    record = FlightRecord(
        np.array([0.0, 0.5]), pos, np.zeros_like(pos), np.ones((2, 1), bool), np.zeros(1, int), [area]
    )
    metrics = flight_metrics(record, scenario, np.array([True]))
    assert metrics["min_inter_drone_m"] is None and metrics["mean_inter_drone_m"] is None
    assert metrics["drones_lost"] == 0 and "alley_passage_fraction" not in metrics
    assert json.dumps(metrics)


@pytest.mark.parametrize("spacing_m", [0.3, 0.55, 1.0])
@pytest.mark.parametrize("count", [1, 2, 6, 7, 8, 19, 40])
def test_goal_slots_are_distinct_and_spaced(count: int, spacing_m: float) -> None:
    slots = goal_slots(count, spacing_m)
    assert slots.shape == (count, 2)
    assert np.array_equal(slots[0], [0.0, 0.0])  # the first drone takes the waypoint itself
    for a, b in combinations(range(count), 2):
        assert np.linalg.norm(slots[a] - slots[b]) >= spacing_m - 1e-9, (a, b)
    # Compact: rings are filled before a new one is started, so nothing lies beyond the rings it needs.
    assert np.linalg.norm(slots, axis=1).max() <= spacing_m * math.ceil(math.sqrt(count)) + 1e-9


def test_departures_go_by_distance_to_the_first_waypoint_within_each_area() -> None:
    config = GuidanceConfig(speed_m_s=0.5, separation_m=0.45)
    step = 1.5 * 0.45 / 0.5
    pos = np.array(
        [
            [3.0, 0.0, 1.0],  # area 0: 3 m from its first waypoint at (0, 0)
            [1.0, 0.0, 1.0],  # 1 m
            [0.0, 2.0, 1.0],  # 2 m
            [12.0, 0.0, 1.0],  # area 1, first waypoint at (10, 0): 2 m
            [10.5, 0.0, 1.0],  # 0.5 m
            [10.0, -3.5, 1.0],  # 3.5 m
        ]
    )
    waypoints = np.zeros((6, 2, 3))
    waypoints[3:, :, 0] = 10.0
    waypoints[:, 1, 0] += 5.0  # the second waypoint does not matter
    times = departure_times(pos, waypoints, 3, config)
    assert times == pytest.approx(np.array([2, 0, 1, 1, 0, 2]) * step)
    faster = departure_times(pos, waypoints, 3, GuidanceConfig(speed_m_s=1.0, separation_m=0.45))
    assert faster == pytest.approx(times / 2)
    one_area = departure_times(pos, waypoints, 6, config)  # all six as one group: one queue of six
    assert sorted(np.round(one_area / step).astype(int).tolist()) == list(range(6))
