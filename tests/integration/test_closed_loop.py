"""The closed-loop proof: six onboard loops, each with its own Zenoh session on loopback, fly one simulated
world in lockstep and reach the environment evaluation's metrics.

Each case flies the same seed through the environment (`sim_bullet.eval.run_episodes`, the numbers
`sim-bullet eval` reports) and through the loops, and compares them episode to episode. Lockstep makes the
loops' flight repeat exactly, so each comparison is deterministic. Episodes are shortened to keep the file
under half a minute: long enough to form (about 1.3 s), reach a waypoint and, in the leader failure, for a
follower to take over and lead for a few seconds. The tolerances come from a full-length comparison run when
they were set (20 paired episodes of each scenario, seeds EVAL_SEED + k): there the loops' episodes differed
from the environment's by at most 0.0065 in the followers' good-region fraction, two ticks in the time to
formation, 0.034 m in the mean spacing and one waypoint (a leader arriving at the last one around the
episode's end), and the takeover came exactly when the environment's did; the tolerances below are those
bounds with some room.
"""

from __future__ import annotations

import asyncio
import io
import json

import pytest

from flightstack.flightlog import read_log
from flightstack.scenario import load_scenario
from sim_bullet.eval import EVAL_SEED, policy_factory, run_episodes
from sim_bullet.sim_vehicles import fly_swarm

CASES = {
    "waypoints": {"episode_s": 12.0},
    "leader_failure": {"episode_s": 14.0, "events.leader_failure_s": [6.0, 9.0]},
}
TICK_S = 1.0 / 48.0


def environment_episode(scenario: str, overrides: dict, seed: int) -> dict:
    scenario_obj = load_scenario(scenario, **overrides)
    return run_episodes(scenario_obj, policy_factory("baseline"), 1, seed=seed, batch=1, progress=io.StringIO())[0]


@pytest.mark.parametrize("scenario", list(CASES))
def test_six_loops_over_zenoh_reach_the_environments_metrics(scenario, tmp_path):
    overrides = CASES[scenario]
    env = environment_episode(scenario, overrides, EVAL_SEED)
    report = asyncio.run(fly_swarm(scenario, seed=EVAL_SEED, overrides=overrides, out_dir=tmp_path))
    loop = report["metrics"]
    assert report["drones"] == 6 and loop["episode_s"] == pytest.approx(overrides["episode_s"])

    assert loop["formation_success"] is env["formation_success"] is True
    assert loop["drones_lost"] == env["drones_lost"] == 0
    assert loop["intra_swarm_collisions"] == env["intra_swarm_collisions"] == 0
    assert abs(loop["waypoints_reached"] - env["waypoints_reached"]) <= 1
    assert loop["time_to_formation_s"] == pytest.approx(env["time_to_formation_s"], abs=4 * TICK_S)
    assert loop["followers_in_good_region_fraction"] == pytest.approx(
        env["followers_in_good_region_fraction"], abs=0.02
    )
    assert loop["mean_inter_drone_m"] == pytest.approx(env["mean_inter_drone_m"], abs=0.04)
    assert loop["min_inter_drone_m"] > load_scenario(scenario).swarm.zones.too_close_m

    logs = [read_log(tmp_path / f"drone_{i}.jsonl") for i in range(6)]
    assert all(not log.truncated and log.header["drone_id"] == i for i, log in enumerate(logs))
    assert report["timing"]["missed_ticks"] == 0  # lockstep: no tick is ever late
    if scenario == "leader_failure":
        assert loop["leader_failed_s"] == pytest.approx(env["leader_failed_s"])
        assert loop["leader_takeover_s"] == pytest.approx(env["leader_takeover_s"], abs=2 * TICK_S)
        assert logs[0].records[-1] == {"event": "stop", "t_s": pytest.approx(loop["leader_failed_s"], abs=0.1),
                                       "reason": "vehicle down: disarmed"}  # fmt: skip
        successors = {[r for r in log.records if r.get("event") == "leader"][-1]["leader"] for log in logs[1:]}
        assert len(successors) == 1  # every follower reached the same answer (the drone furthest along)
        (successor,) = successors
        assert successor != 0 and [r["role"] for r in logs[successor].ticks()][-1] == "leader"
    else:
        assert len(logs[0].ticks()) == round(overrides["episode_s"] / TICK_S)


def test_six_loops_in_real_time_record_their_lateness(tmp_path):
    report = asyncio.run(
        fly_swarm("waypoints", seed=EVAL_SEED, mode="realtime", overrides={"episode_s": 2.0}, out_dir=tmp_path)
    )
    assert report["mode"] == "realtime" and len(report["loops"]) == 6
    for stats in report["loops"]:  # how late depends on the machine's load: measured, not asserted
        assert stats["ticks"] >= 24 and stats["lateness"]["p99_ms"] is not None
    lateness = read_log(tmp_path / "drone_3.jsonl").series("lateness_s")
    assert (lateness >= 0).all() and lateness.size == report["loops"][3]["ticks"]


def test_the_fly_command_writes_logs_and_metrics(tmp_path, capsys):
    from flightstack import cli

    out = tmp_path / "run"
    assert cli.main(["fly", "--drones", "3", "--duration-s", "1", "--seed", "3", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["drones"] == 3 and report["mode"] == "lockstep" and report["metrics"]["episode_s"] == 1.0
    assert json.loads((out / "metrics.json").read_text()) == report
    assert [len(read_log(out / f"drone_{i}.jsonl").ticks()) for i in range(3)] == [48, 48, 48]
    assert (out / "scenario.yaml").exists()
    with pytest.raises(SystemExit) as refused:
        cli.main(["fly", "--backend", "mavsdk"])
    assert refused.value.code == 2 and "--backend" in capsys.readouterr().err
    assert cli.main(["fly", "--drones", "3", "--duration-s", "1", "--out", str(out)]) == 2  # never overwritten
    assert "already holds flight logs" in capsys.readouterr().err


def test_lockstep_flights_repeat_exactly(tmp_path):
    runs = []
    for name in ("first", "second"):
        out = tmp_path / name
        report = asyncio.run(
            fly_swarm("leader_failure", seed=5, overrides={"episode_s": 3.0, "events.leader_failure_s": [1.0, 1.5]},
                      out_dir=out)
        )  # fmt: skip
        if report["timing"]["sync_timeouts"]:
            pytest.skip("a peer message took longer than the sync timeout: this run need not repeat")
        positions = [read_log(out / f"drone_{i}.jsonl").series("position_m") for i in range(6)]
        runs.append((report["metrics"], positions))
    (metrics_a, positions_a), (metrics_b, positions_b) = runs
    assert metrics_a == metrics_b and metrics_a["leader_takeover_s"] is not None
    for a, b in zip(positions_a, positions_b, strict=True):
        assert a.shape == b.shape and (a == b).all()
