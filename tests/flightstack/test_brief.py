"""Mission briefs: one draw per (scenario, seed, episode, area), spawn points that keep their separation,
the leader's route and failure time as the scenario asks, and the loop and safety configs built from them."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

from flightstack.brief import BriefError, make_brief
from flightstack.scenario import load_scenario


def test_the_same_seed_gives_the_same_brief_and_every_seed_episode_and_area_its_own() -> None:
    scenario = load_scenario("formation")
    first = make_brief(scenario, 3)
    assert make_brief(scenario, 3) == first
    others = [make_brief(scenario, 4), make_brief(scenario, 3, episode=1), make_brief(scenario, 3, area=1)]
    for other in others:
        assert other.spawn_m != first.spawn_m
    assert make_brief(scenario).seed == scenario.seed


def test_an_area_origin_moves_the_whole_brief() -> None:
    scenario = load_scenario("waypoints")
    here = make_brief(scenario, 0)
    there = make_brief(scenario, 0, origin_m=(10.0, -4.0))
    shift = np.array([10.0, -4.0, 0.0])
    assert np.allclose(np.array(there.spawn_m) - here.spawn_m, shift)
    assert np.allclose(np.array(there.waypoints_m) - here.waypoints_m, shift)
    assert there.geofence_m == pytest.approx(tuple(np.add(here.geofence_m, [10.0, 10.0, -4.0, -4.0])))


@pytest.mark.parametrize("name", ["formation", "obstacles", "narrow_alley", "demo"])
def test_spawn_points_lie_in_the_region_at_altitude_and_keep_their_separation(name: str) -> None:
    scenario = load_scenario(name)
    spawn = scenario.swarm.spawn
    for seed in range(5):
        points = np.array(make_brief(scenario, seed).spawn_m)
        assert points.shape == (scenario.swarm.drones, 3)
        assert np.all(points[:, 2] == spawn.altitude_m)
        assert np.all(np.abs(points[:, :2] - spawn.center_m) <= np.array(spawn.size_m) / 2 + 1e-12)
        for a, b in itertools.combinations(points[:, :2], 2):
            assert math.dist(a, b) >= spawn.min_separation_m


def test_no_spawn_point_touches_an_alley_wall(write_scenario: Callable[..., str]) -> None:
    """A spawn region straddling an alley's north wall (y = 0.2 .. 0.25 over x = -1 .. 1): every point keeps
    half the separation (0.15 m) from the wall's footprint."""
    path = write_scenario(
        **{
            "arena.alleys": [{"center_m": [0.0, 0.0], "gap_m": 0.4, "length_m": 2.0, "block_sides": False}],
            "swarm.drones": 4,
            "swarm.spawn.size_m": [1.6, 1.6],
        }
    )
    scenario = load_scenario(path)
    for seed in range(10):
        for x, y, _ in make_brief(scenario, seed).spawn_m:
            dy = max(0.2 - y, y - 0.25, 0.0) if abs(x) <= 1.0 else math.inf
            assert dy >= 0.15 - 1e-12


def test_a_swarm_the_spawn_region_cannot_hold_is_refused_naming_file_and_key(
    write_scenario: Callable[..., str],
) -> None:
    path = write_scenario(**{"swarm.drones": 6, "swarm.spawn.size_m": [0.5, 0.5], "swarm.spawn.min_separation_m": 1.0})
    with pytest.raises(BriefError) as raised:
        make_brief(load_scenario(path))
    assert path in str(raised.value) and "swarm.spawn" in str(raised.value)


def test_the_failure_time_falls_in_the_scenarios_window_on_the_tick_grid() -> None:
    scenario = load_scenario("demo")
    lo, hi = scenario.events.leader_failure_s
    times = {make_brief(scenario, seed).leader_failure_s for seed in range(20)}
    assert len(times) > 10
    tick_s = 1.0 / scenario.physics.policy_rate_hz
    for t in times:
        assert lo - tick_s / 2 <= t <= hi + tick_s / 2
        assert t / tick_s == pytest.approx(round(t / tick_s), abs=1e-9)
    assert make_brief(load_scenario("waypoints")).leader_failure_s is None


def test_the_route_is_the_mission_or_drawn_inside_the_arenas_margin() -> None:
    demo = load_scenario("demo")
    assert demo.leader.waypoints == "mission"
    assert make_brief(demo, 7).waypoints_m == demo.mission.waypoints_m
    scenario = load_scenario("waypoints", **{"leader.waypoints": "random", "leader.random_count": 6})
    half = np.array(scenario.arena.size_m) / 2 - scenario.leader.margin_m
    routes = [np.array(make_brief(scenario, seed).waypoints_m) for seed in range(5)]
    for route in routes:
        assert route.shape == (6, 3)
        assert np.all(np.abs(route[:, :2]) <= half)
        assert np.all(route[:, 2] == scenario.swarm.spawn.altitude_m)
    assert not np.array_equal(routes[0], routes[1])
    assert make_brief(load_scenario("formation")).waypoints_m == ()


def test_each_drone_is_told_the_same_mission_specs_and_fence() -> None:
    scenario = load_scenario("demo")
    brief = make_brief(scenario, 2)
    configs = [brief.loop_config(i) for i in range(brief.drones)]
    assert [c.drone_id for c in configs] == list(range(scenario.swarm.drones))
    for config in configs:
        assert config.mission is not None and config.mission.waypoints_m == brief.waypoints_m
        assert config.mission.initial_leader == 0 and config.mission.leader_timeout_s == scenario.leader.timeout_s
        assert config.rate_hz == scenario.physics.policy_rate_hz and config.seed == 2
        assert config.geofence_m == (-scenario.arena.size_m[0] / 2, scenario.arena.size_m[0] / 2,
                                     -scenario.arena.size_m[1] / 2, scenario.arena.size_m[1] / 2)  # fmt: skip
        assert config.obs_spec.neighbour_slots == scenario.swarm.drones - 1
        assert config.obs_spec.sense_m == scenario.swarm.zones.sense_m
        assert config.action_spec.max_speed_xy_m_s == scenario.action.max_speed_xy_m_s
    assert brief.safety_config().geofence.z_max == scenario.arena.height_m
    with pytest.raises(ValueError, match="drone_id"):
        brief.loop_config(brief.drones)
