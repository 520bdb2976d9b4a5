"""The classical baseline flown through the real environment: whole episodes of formation and of a leader failure."""

from __future__ import annotations

import pytest

from flightstack.scenario import load_scenario
from sim_bullet.eval import EVAL_SEED, baseline_policy, run_episodes, summarise

pytestmark = pytest.mark.slow  # whole episodes through the environment


def test_the_baseline_flies_formation_for_20_episodes_without_an_intra_swarm_collision() -> None:
    episodes = run_episodes(load_scenario("formation"), baseline_policy, 20, seed=EVAL_SEED, batch=20)
    assert len(episodes) == 20
    assert sum(m["intra_swarm_collisions"] for m in episodes) == 0
    summary = summarise(episodes)
    # It also forms: most episodes end in formation and followers spend most of the time in a good region.
    assert summary["formation_success"]["mean"] >= 0.7
    assert summary["followers_in_good_region_fraction"]["mean"] >= 0.8


def test_the_baseline_follows_a_leader_and_survives_its_failure() -> None:
    episodes = run_episodes(load_scenario("leader_failure"), baseline_policy, 16, seed=EVAL_SEED, batch=16)
    assert len(episodes) == 16
    for metrics in episodes:
        assert metrics["intra_swarm_collisions"] == 0
        assert metrics["leader_failed_s"] is not None
        assert 0.4 <= metrics["leader_takeover_s"] <= 0.6  # the 0.5 s timeout, to a tick
        assert metrics["mission_completed"]
