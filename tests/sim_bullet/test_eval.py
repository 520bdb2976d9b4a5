"""Evaluation: summaries with bootstrap intervals on known data, episodes flown by the baseline, and the
`sim-bullet eval` command in its short headless form (two 4 s formation episodes)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from flightstack.scenario import load_scenario
from sim_bullet import cli
from sim_bullet.eval import EVAL_SEED, baseline_policy, evaluate, flatten, run_episodes, summarise

EPISODE_KEYS = {
    "formation_success",
    "formation_fraction_final_window",
    "time_to_formation_s",
    "collisions",
    "intra_swarm_collisions",
    "drones_lost",
    "drones_lost_fraction",
    "min_inter_drone_m",
    "mean_inter_drone_m",
    "followers_in_good_region_fraction",
    "waypoints_reached",
    "mission_completed",
    "leader_failed_s",
    "leader_takeover_s",
    "episode_s",
    "reward",
}
EVAL_ARGS = ["eval", "--policy", "baseline", "--scenario", "formation", "--episodes", "2", "--set", "episode_s=4"]


# -- summaries -------------------------------------------------------------------------------------------
def test_flatten_joins_nested_keys_and_keeps_numbers_only() -> None:
    flat = flatten({"a": 1, "b": {"c": 2.5, "d": {"e": True}}, "f": None, "g": "text", "h": np.int64(3)})
    assert flat == {"a": 1.0, "b.c": 2.5, "b.d.e": 1.0, "h": 3.0}
    assert all(type(v) is float for v in flat.values())


def test_summarise_on_known_data() -> None:
    episodes = [
        {"x": 1.0, "const": 4.0, "ok": True, "maybe": None, "nested": {"a": 1, "b": {"c": 10.0}}},
        {"x": 2.0, "const": 4.0, "ok": False, "maybe": 3.0, "nested": {"a": 3, "b": {"c": 20.0}}},
        {"x": 6.0, "const": 4.0, "ok": True, "maybe": None, "nested": {"a": 5, "b": {"c": 30.0}}},
        {"x": 7.0, "const": 4.0, "ok": True, "maybe": 5.0, "nested": {"a": 7, "b": {"c": 40.0}}},
    ]
    summary = summarise(episodes, seed=0)
    assert set(summary) == {"x", "const", "ok", "maybe", "nested.a", "nested.b.c"}
    assert summary["x"]["mean"] == 4.0
    assert summary["ok"]["mean"] == 0.75  # booleans count as 0 / 1
    assert summary["maybe"] == {"mean": 4.0, "ci95": summary["maybe"]["ci95"], "n": 2}  # None skipped
    assert summary["nested.a"]["mean"] == 4.0 and summary["nested.b.c"]["mean"] == 25.0
    assert summary["const"]["ci95"] == [4.0, 4.0]
    for name, entry in summary.items():
        low, high = entry["ci95"]
        assert low <= entry["mean"] <= high, name
        assert entry["n"] == (2 if name == "maybe" else 4)
    low, high = summary["x"]["ci95"]
    assert 1.0 <= low < 4.0 < high <= 7.0  # bootstrap means stay inside the data's range
    assert summarise(episodes, seed=0) == summary  # the bootstrap is seeded


def test_summarise_edge_cases() -> None:
    summary = summarise([{"one": 2.5, "never": None}])
    assert summary == {"one": {"mean": 2.5, "ci95": [2.5, 2.5], "n": 1}}
    assert summarise([]) == {}
    assert summarise([{"x": float("nan")}, {"x": 1.0}])["x"] == {"mean": 1.0, "ci95": [1.0, 1.0], "n": 1}


# -- episodes ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_episodes() -> list[dict]:
    scenario = load_scenario("formation", episode_s=4.0)
    return run_episodes(scenario, baseline_policy, 2, progress=io.StringIO())


def test_run_episodes_returns_one_metrics_dict_per_episode(two_episodes: list[dict]) -> None:
    assert len(two_episodes) == 2
    for metrics in two_episodes:
        assert EPISODE_KEYS <= set(metrics)
        assert metrics["episode_s"] == pytest.approx(4.0)
        assert set(metrics["collisions"]) == {"intra_swarm", "obstacle", "boundary", "ground"}
        assert 0 <= metrics["drones_lost"] <= 6
        assert metrics["leader_takeover_s"] is None and metrics["leader_failed_s"] is None  # no leader here
        assert 0.0 < metrics["min_inter_drone_m"] <= metrics["mean_inter_drone_m"]
        assert 0.0 <= metrics["followers_in_good_region_fraction"] <= 1.0
        assert isinstance(metrics["formation_success"], bool)
        assert "total" in metrics["reward"]
        json.dumps(metrics)  # plain Python values
    assert two_episodes[0] != two_episodes[1]  # each episode its own area and random stream


def test_run_episodes_is_reproducible_and_reports_progress(two_episodes: list[dict]) -> None:
    progress = io.StringIO()
    again = run_episodes(load_scenario("formation", episode_s=4.0), baseline_policy, 2, progress=progress)
    assert again == two_episodes
    assert "2/2 episodes" in progress.getvalue()


def test_run_episodes_in_batches_returns_every_episode() -> None:
    scenario = load_scenario("formation", episode_s=1.0, **{"swarm.drones": 3})
    episodes = run_episodes(scenario, baseline_policy, 3, batch=2, seed=EVAL_SEED, progress=io.StringIO())
    assert len(episodes) == 3 and all(m["episode_s"] == pytest.approx(1.0) for m in episodes)


# -- the command line -------------------------------------------------------------------------------------
def test_eval_cli_prints_json_with_means_and_intervals(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*EVAL_ARGS, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scenario"] == "formation" and report["policy"] == "baseline" and report["episodes"] == 2
    assert "per_episode" not in report
    metrics = report["metrics"]
    for name in ("formation_success", "drones_lost", "min_inter_drone_m", "reward.total", "collisions.obstacle"):
        assert set(metrics[name]) == {"mean", "ci95", "n"}
        low, high = metrics[name]["ci95"]
        assert low <= metrics[name]["mean"] <= high and metrics[name]["n"] == 2


def test_eval_cli_writes_json_and_markdown(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    assert cli.main([*EVAL_ARGS, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "eval.json").read_text())
    assert len(report["per_episode"]) == 2 and "formation_success" in report["metrics"]
    table = (out / "eval.md").read_text()
    assert table.startswith("| metric | mean | 95 % interval | episodes |")
    assert "| formation_success |" in table and "| reward.total |" in table
    assert "| formation_success |" in printed
    # the first episode as pictures: a trajectory plot and an animated GIF of its whole length
    from PIL import Image

    with Image.open(out / "episode0.gif") as gif:
        assert gif.n_frames > 1
    with Image.open(out / "episode0_trajectories.png") as png:
        assert png.size[0] > 200 and png.size[1] > 200


def test_evaluate_rejects_an_unknown_policy() -> None:
    with pytest.raises(ValueError, match=r"--policy: ppo-latest: .*\['baseline', 'chain'\].* or the path of an"):
        evaluate("ppo-latest", "formation", 1, overrides={"episode_s": 1.0})


def test_eval_cli_with_an_unknown_policy_fails_with_a_message(capsys: pytest.CaptureFixture[str]) -> None:
    """Like every other user mistake on this command line: a non-zero exit and a message, not a traceback."""
    argv = ["eval", "--policy", "ppo-latest", "--scenario", "formation", "--episodes", "1", "--set", "episode_s=1"]
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse choices would also do
        code = exc.code
    assert code not in (0, None)
    err = capsys.readouterr().err
    assert "ppo-latest" in err and "Traceback" not in err


def test_the_imitation_teacher_flies_by_name_and_differs_from_the_baseline() -> None:
    from sim_bullet.env import SwarmEnvCore
    from sim_bullet.eval import policy_factory

    core = SwarmEnvCore(load_scenario("narrow_alley"), seed=3, areas=1)
    teacher, baseline = policy_factory("chain")(core), policy_factory("baseline")(core)
    assert teacher.gains.chain and not baseline.gains.chain
    obs = core.observe()
    for _ in range(200):  # into the flight, where the leader pulls and the chain orders the followers
        obs, *_ = core.step(baseline(obs))
    core.close()
    assert not np.allclose(teacher(obs), baseline(obs))


# -- the main job's mission: a floor that catches a regression of the policy, the takeover or the shield -----
DEMO_FLOOR_EPISODES = 8
"""One batch of 8 demo episodes from the evaluation seed (`sim-bullet eval --scenario demo --episodes 100`
flies all 100 to the end with swarm-v3, without a collision)."""


@pytest.mark.slow
def test_the_shipped_policy_flies_the_demo_mission_to_its_end_without_a_collision() -> None:
    from flightstack.policy_runtime import SHIPPED_POLICY
    from sim_bullet.eval import policy_factory

    episodes = run_episodes(
        load_scenario("demo"), policy_factory(str(SHIPPED_POLICY)), DEMO_FLOOR_EPISODES, progress=io.StringIO()
    )
    completed = sum(bool(e["mission_completed"]) for e in episodes)
    # Each episode's leader fails after the alley and a follower takes over; before the takeover rule chose
    # the head of the column, 3 of these 8 ran out of time with followers queued in the alley.
    assert completed >= DEMO_FLOOR_EPISODES - 1, [e["waypoints_reached"] for e in episodes]
    assert sum(e["intra_swarm_collisions"] for e in episodes) == 0
    assert sum(e["collisions"]["obstacle"] for e in episodes) == 0
    assert all(e["leader_takeover_s"] is not None for e in episodes)
    assert np.mean([e["alley_passage_fraction"] for e in episodes]) >= 0.9
