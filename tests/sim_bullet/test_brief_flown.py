"""The simulator flies the mission brief a ground station draws: the same spawn points, route and failure
time for the same seed, area by area, and each area's next episode its next brief."""

from __future__ import annotations

import numpy as np

from flightstack.brief import make_brief
from flightstack.scenario import load_scenario
from sim_bullet.env import SwarmEnvCore
from sim_bullet.sim_vehicles import SimWorld


def test_every_training_area_starts_at_its_briefs_spawn_points_and_flies_its_route_and_failure() -> None:
    scenario = load_scenario("leader_failure", areas=3)
    core = SwarmEnvCore(scenario, seed=11, auto_reset=False)
    try:
        n = core.n
        for g in range(core.groups):
            origin = tuple(core.sim.world.origins[g])
            brief = make_brief(core.scenario, 11, area=g, origin_m=origin, profile=core.sim.profile)
            assert core.sim.briefs[g] == brief
            assert np.allclose(core.sim.state.pos[g * n : (g + 1) * n], brief.spawn_m, atol=1e-9)
            assert np.array_equal(core.guidance.waypoints_m[g], np.array(brief.waypoints_m))
            assert core.failure_tick[g] == round(brief.leader_failure_s / core.tick_s)
        core.sim.reset_areas(np.array([1]))
        origin = tuple(core.sim.world.origins[1])
        assert core.sim.briefs[1] == make_brief(core.scenario, 11, episode=1, area=1, origin_m=origin)
    finally:
        core.close()


def test_the_in_process_backend_tells_its_drones_the_brief_a_ground_station_draws() -> None:
    scenario = load_scenario("demo")
    world = SimWorld(scenario, seed=5)
    try:
        brief = make_brief(scenario, 5)
        assert world.brief == brief
        assert [world.brief.loop_config(i) for i in range(world.n)] == [brief.loop_config(i) for i in range(world.n)]
        assert world.core.failure_tick[0] * world.tick_s == brief.leader_failure_s
    finally:
        world.close()
