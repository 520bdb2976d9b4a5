"""The classical baseline flown through the real environment: whole episodes of formation and of a leader failure.

Each scenario's batch keeps one CPU busy for about half a minute, and the two share nothing (their own worlds
and seeds), so `episodes` flies the formation batch in a second process while this one flies the leader
failure: the same episodes as one after the other, in the time of the longer."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import pytest

from flightstack.scenario import load_scenario
from sim_bullet.eval import EVAL_SEED, baseline_policy, run_episodes, summarise

pytestmark = pytest.mark.slow  # whole episodes through the environment


@pytest.fixture(scope="module")
def episodes() -> dict[str, list[dict]]:
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        formation = pool.submit(run_episodes, load_scenario("formation"), baseline_policy, 20, seed=EVAL_SEED,
                                batch=20)  # fmt: skip
        leader_failure = run_episodes(load_scenario("leader_failure"), baseline_policy, 16, seed=EVAL_SEED, batch=16)
        return {"formation": formation.result(timeout=600), "leader_failure": leader_failure}


def test_the_baseline_flies_formation_for_20_episodes_without_an_intra_swarm_collision(episodes) -> None:
    formation = episodes["formation"]
    assert len(formation) == 20
    assert sum(m["intra_swarm_collisions"] for m in formation) == 0
    summary = summarise(formation)
    # It also forms: most episodes end in formation and followers spend most of the time in a good region.
    assert summary["formation_success"]["mean"] >= 0.7
    assert summary["followers_in_good_region_fraction"]["mean"] >= 0.8


def test_the_baseline_follows_a_leader_and_survives_its_failure(episodes) -> None:
    leader_failure = episodes["leader_failure"]
    assert len(leader_failure) == 16
    for metrics in leader_failure:
        assert metrics["intra_swarm_collisions"] == 0
        assert metrics["leader_failed_s"] is not None
        assert 0.4 <= metrics["leader_takeover_s"] <= 0.6  # the 0.5 s timeout, to a tick
        assert metrics["mission_completed"]
