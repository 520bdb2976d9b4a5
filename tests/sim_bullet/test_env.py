"""The swarm environment: the core batched over areas, its PettingZoo view, and the scenario sections it reads.

Situations are forced rather than waited for: a drone is flown into the arena wall to crash it, the leader
failure is pinned to one second, episodes last a few seconds. Drone d of area g is flat index g * N + d.
"""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pettingzoo.test import parallel_api_test

import sim_bullet
from flightstack.action import velocity_to_action
from flightstack.config import ConfigError
from flightstack.observation import ObservationInputs, build_observations, decode
from flightstack.scenario import load_scenario, scenario_path, shipped_scenarios, with_overrides
from sim_bullet.env import FOLLOWER, LEADER, REWARD_COMPONENTS, SwarmEnvCore
from sim_bullet.eval import baseline_policy

EAST = np.array([1.0, 0.0, 0.0])


def shipped_data(name: str) -> dict[str, Any]:
    return yaml.safe_load(scenario_path(name).read_text())


def write_yaml(tmp_path: Path, data: dict[str, Any], file_name: str = "scenario.yaml") -> Path:
    path = tmp_path / file_name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def small_arena(tmp_path: Path, drones: int = 3, episode_s: float = 6.0) -> Path:
    """The formation scenario shrunk to a 2 x 2 m walled arena without obstacles: the wall is at most
    1 m from any spawn point, so a drone flown east crashes within about a second."""
    data = shipped_data("formation")
    data["episode_s"] = episode_s
    data["arena"] = {"size_m": [2.0, 2.0], "height_m": 2.5, "boundary": True}
    data["swarm"]["drones"] = drones
    data["swarm"]["spawn"] = {"center_m": [0.0, 0.0], "size_m": [1.0, 1.0], "altitude_m": 1.0, "min_separation_m": 0.4}
    return write_yaml(tmp_path, data, "small_arena.yaml")


def east_actions(core: SwarmEnvCore, drones: list[int]) -> np.ndarray:
    """Actions (D, dims): full speed towards world east for `drones`, zero for the others."""
    actions = np.zeros((core.count, core.action_spec.dims))
    yaw = core.sim.sensors_frame.pose.yaw_rad[drones]
    actions[drones] = velocity_to_action(core.action_spec, np.tile(EAST, (len(drones), 1)), yaw)
    return actions


# -- PettingZoo -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("formation", {"episode_s": 2.0}),
        ("leader_failure", {"episode_s": 3.0, "events.leader_failure_s": [0.5, 1.0]}),
    ],
)
def test_parallel_api_test_passes(name: str, overrides: dict[str, Any]) -> None:
    env = sim_bullet.make_env(name, seed=0, **overrides)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=300)
    assert [str(w.message) for w in caught] == []
    env.close()


def test_make_env_observations_lie_in_the_declared_spaces() -> None:
    env = sim_bullet.make_env("leader_failure", seed=0, episode_s=2.0, **{"events.leader_failure_s": [1.0, 1.5]})
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents) == set(infos)
    assert [infos[a]["role"] for a in env.possible_agents] == [LEADER] + [FOLLOWER] * (len(env.possible_agents) - 1)
    for _ in range(3):
        obs, rewards, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    for agent, value in obs.items():
        assert env.observation_space(agent).contains(value)
        assert set(infos[agent]["reward_components"]) == set(REWARD_COMPONENTS)
        assert rewards[agent] == pytest.approx(infos[agent]["reward_components"]["total"])
    env.close()


def test_a_crashed_agent_is_terminated_once_and_never_comes_back(tmp_path: Path) -> None:
    env = sim_bullet.make_env(str(small_arena(tmp_path)), seed=0, wall_shield=False)  # drone 0 flies into the wall
    env.reset(seed=0)
    crashed_at = None
    for step in range(150):
        actions = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
        if "drone_0" in env.agents:
            actions["drone_0"] = east_actions(env.core, [0])[0].astype(np.float32)
        obs, rewards, terminations, truncations, infos = env.step(actions)
        if crashed_at is None:
            if terminations["drone_0"]:
                crashed_at = step
                assert not truncations["drone_0"]
                assert "drone_0" not in env.agents
            else:
                assert "drone_0" in env.agents
        else:
            for returned in (obs, rewards, terminations, truncations, infos):
                assert "drone_0" not in returned
            assert "drone_0" not in env.agents
    assert crashed_at is not None, "drone_0 never reached the wall"
    assert env.agents == ["drone_1", "drone_2"]
    env.reset(seed=0)
    assert env.agents == env.possible_agents
    env.close()


def test_reset_without_a_seed_starts_a_new_episode() -> None:
    """Gymnasium/PettingZoo: reset(seed=None) continues the random stream, it does not replay the last seed;
    otherwise every episode a trainer runs through make_env starts from the same spawns and obstacles."""
    env = sim_bullet.make_env("formation", episode_s=2.0)
    env.reset(seed=3)
    seeded = env.core.sim.state.pos.copy()
    env.reset(seed=3)
    assert np.array_equal(env.core.sim.state.pos, seeded)
    env.reset()
    assert not np.array_equal(env.core.sim.state.pos, seeded), "reset() replayed the episode of seed 3"
    env.close()


# -- core: crashes, observations, actions, rewards ----------------------------------------------------------
def test_a_crashed_drone_gets_zero_observation_and_zero_reward_until_reset(tmp_path: Path) -> None:
    core = SwarmEnvCore(str(small_arena(tmp_path)), seed=0, auto_reset=False, wall_shield=False)
    crashed_at = None
    for step in range(150):
        obs, reward, terminated, truncated, info = core.step(
            east_actions(core, [0]) if crashed_at is None else np.zeros((3, 2))
        )
        if crashed_at is None:
            if info.crashed[0]:
                crashed_at = step
                assert terminated[0] and not truncated[0] and not info.alive[0]
                assert info.reward_components["boundary_collision"][0] < 0  # the crash pays its penalty
            else:
                assert np.all(decode(core.obs_spec, obs)["neighbour_mask"].sum(axis=1) == 2)  # all in range
            continue
        assert not info.crashed[0] and not terminated[0] and not truncated[0] and not info.alive[0]
        assert np.all(obs[0] == 0.0)
        assert reward[0] == 0.0
        assert all(np.all(v[0] == 0.0) for v in info.reward_components.values())
        assert info.alive[1:].all() and obs[1:].any(axis=1).all()
        assert np.all(decode(core.obs_spec, obs[1:])["neighbour_mask"].sum(axis=1) == 1)  # it left their views
    assert crashed_at is not None, "drone 0 never reached the wall"
    obs = core.reset()
    assert core.sim.active.all() and obs[0].any()
    core.close()


@pytest.mark.parametrize("name", shipped_scenarios())
def test_observations_have_the_spec_size_and_are_finite(name: str) -> None:
    overrides = {"events.leader_failure_s": [0.02, 0.05]} if shipped_data(name).get("events") else {}
    core = SwarmEnvCore(name, seed=0, episode_s=2.0, **overrides)
    obs = core.observe()
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert obs.shape == (core.count, core.obs_spec.size) and obs.dtype == np.float32
        assert np.isfinite(obs).all()
        obs, *_ = core.step(rng.uniform(-1, 1, (core.count, core.action_spec.dims)))
    core.close()


def test_noise_changes_the_observations_not_the_ground_truth() -> None:
    noisy = SwarmEnvCore("formation", seed=0, **{"sensors.noise": True})
    clean = SwarmEnvCore("formation", seed=0, **{"sensors.noise": False})
    assert np.array_equal(noisy.sim.state.pos, clean.sim.state.pos)
    assert np.array_equal(noisy.sim.state.quat, clean.sim.state.quat)
    assert not np.array_equal(noisy.observe(), clean.observe())
    actions = np.zeros((noisy.count, 2))
    noisy_obs, *_ = noisy.step(actions)
    clean_obs, *_ = clean.step(actions)
    assert np.array_equal(noisy.sim.state.pos, clean.sim.state.pos)
    assert not np.array_equal(noisy_obs, clean_obs)
    noisy.close()
    clean.close()


def _observation_from(core: SwarmEnvCore, pos_m: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """What the observation would be with these positions and yaws (no velocity noise, fixed slots)."""
    G, N = core.groups, core.n
    inputs = ObservationInputs(
        pos_m=pos_m.reshape(G, N, 3),
        vel_m_s=core.sim.state.vel.reshape(G, N, 3),
        yaw_rad=yaw_rad.reshape(G, N),
        alive=core.sim.active.reshape(G, N),
        rays_m=core.sim.sensors_frame.rays_m.reshape(G, N, -1),
        geofence_m=core.geofence,
        sensed_counts=core.sensed,
        leader=core.leader.copy(),
        leader_waypoint_m=np.zeros((G, 3)),
        role=core.role,
    )
    return build_observations(core.obs_spec, inputs).reshape(core.count, -1)


def test_observations_are_built_from_the_pose_estimates_not_the_truth() -> None:
    from sim_bullet.sim import yaw_of

    overrides = {"observation.slot_policy": "nearest-first", "observation.velocity_sigma_m_s": 0.0}
    core = SwarmEnvCore("formation", seed=0, **overrides)
    obs, *_ = core.step(np.zeros((core.count, 2)))
    pose = core.sim.sensors_frame.pose
    assert not np.allclose(pose.pos_m, core.sim.state.pos)  # the fixes are noisy
    np.testing.assert_allclose(obs, _observation_from(core, pose.pos_m, pose.yaw_rad), atol=1e-6)
    truth = _observation_from(core, core.sim.state.pos, yaw_of(core.sim.state.quat))
    assert not np.allclose(obs, truth, atol=1e-4)
    core.close()


def test_a_forward_action_moves_a_follower_along_its_heading(tmp_path: Path) -> None:
    """One drone in each of two areas (two random yaws); +1 x in the action is forward, +1 y is left."""
    data = shipped_data("formation")
    data["arena"] = {"size_m": [4.0, 4.0], "height_m": 2.5, "boundary": True}
    data["swarm"]["drones"] = 1
    data["swarm"]["spawn"]["size_m"] = [0.0, 0.0]
    path = write_yaml(tmp_path, data)
    for action, turn in (([1.0, 0.0], 0.0), ([0.0, 1.0], np.pi / 2)):
        core = SwarmEnvCore(str(path), seed=0, areas=2)
        yaw = core.sim.sensors_frame.pose.yaw_rad.copy()
        assert abs(np.angle(np.exp(1j * (yaw[0] - yaw[1])))) > 0.5  # the two headings really differ
        start = core.sim.state.pos.copy()
        for _ in range(48):
            core.step(np.tile(action, (2, 1)))
        moved = (core.sim.state.pos - start)[:, :2]
        wanted = np.column_stack([np.cos(yaw + turn), np.sin(yaw + turn)])
        distance = np.linalg.norm(moved, axis=1)
        assert np.all(distance > 0.5)  # about 1 m/s for a second, less the acceleration
        np.testing.assert_array_less(0.97, (moved * wanted).sum(axis=1) / distance)
        assert np.allclose(core.sim.state.pos[:, 2], data["swarm"]["spawn"]["altitude_m"], atol=0.05)
        core.close()


def test_a_vertical_action_climbs_when_the_observation_is_three_dimensional(tmp_path: Path) -> None:
    data = shipped_data("formation")
    data["swarm"]["drones"] = 1
    data["arena"]["obstacles"] = None
    data["observation"] = {"dims": 3}
    core = SwarmEnvCore(str(write_yaml(tmp_path, data)), seed=0)
    assert core.action_spec.dims == 3
    start = core.sim.state.pos.copy()
    for _ in range(48):
        core.step(np.array([[0.0, 0.0, 1.0]]))
    climbed = core.sim.state.pos[0, 2] - start[0, 2]
    assert 0.25 < climbed < core.scenario.action.max_speed_z_m_s + 0.05
    assert np.linalg.norm((core.sim.state.pos - start)[0, :2]) < 0.1
    core.close()


def test_the_scripted_leader_ignores_its_action_and_earns_nothing() -> None:
    """Two runs that differ only in the leader's (wild) action are identical; the followers fly the baseline
    so that none of them blocks the leader's path (its guidance queues behind a drone in the way)."""
    runs = []
    for wild in ([1.0e6, -1.0e6], [-1.0, 1.0]):
        core = SwarmEnvCore("waypoints", seed=0, episode_s=4.0)
        policy = baseline_policy(core)
        first_waypoint = core._waypoints[0, 0, :2].copy()
        start = np.linalg.norm(core.sim.state.pos[0, :2] - first_waypoint)
        obs, trace = core.observe(), []
        for _ in range(96):
            actions = policy(obs)
            actions[0] = wild
            obs, reward, _, _, info = core.step(actions)
            assert info.role[0] == LEADER and np.all(info.role[1:] == FOLLOWER)
            assert reward[0] == 0.0
            assert all(v[0] == 0.0 for v in info.reward_components.values())
            trace.append((obs, reward, core.sim.state.pos.copy()))
        roles = decode(core.obs_spec, obs)["role"]
        assert roles[0].tolist() == [0.0, 1.0] and np.all(roles[1:] == [1.0, 0.0])
        end = np.linalg.norm(core.sim.state.pos[0, :2] - first_waypoint)
        assert end < start - 0.2  # about 0.25 m/s for 2 s, towards the waypoint
        runs.append(trace)
        core.close()
    for (obs_a, reward_a, pos_a), (obs_b, reward_b, pos_b) in zip(*runs, strict=True):
        assert np.array_equal(pos_a, pos_b) and np.array_equal(obs_a, obs_b) and np.array_equal(reward_a, reward_b)


def test_reward_components_sum_to_the_total() -> None:
    core = SwarmEnvCore(
        "formation", seed=1, episode_s=2.0, **{"rewards.alive_bonus": True, "rewards.drone_proximity": True}
    )
    rng = np.random.default_rng(0)
    seen_nonzero = set()
    for _ in range(60):
        _, reward, _, _, info = core.step(rng.uniform(-1, 1, (core.count, 2)))
        components = info.reward_components
        assert tuple(components) == REWARD_COMPONENTS
        parts = sum(value for name, value in components.items() if name != "total")
        np.testing.assert_allclose(parts, components["total"])
        np.testing.assert_allclose(reward, components["total"], rtol=1e-6)
        seen_nonzero |= {name for name, value in components.items() if np.any(value != 0)}
    assert {"swarmation", "rebound", "sensing_zone", "alive_bonus", "total"} <= seen_nonzero
    core.close()


# -- leader failure and takeover ----------------------------------------------------------------------------
def test_a_failed_leader_is_replaced_after_the_timeout() -> None:
    core = SwarmEnvCore(
        "leader_failure", seed=0, auto_reset=False, episode_s=3.0, **{"events.leader_failure_s": [1.0, 1.0]}
    )
    tick, timeout = core.tick_s, core.scenario.leader.timeout_s
    motors_off_s = takeover_s = new_leader = metrics = None
    for step in range(1, core.episode_ticks + 1):
        obs, reward, _, _, info = core.step(np.zeros((core.count, 2)))
        now = step * tick
        if motors_off_s is None and not core.sim.motors_on[0]:
            motors_off_s = now
        if new_leader is not None:  # a leader from the step after its election: its action was a follower's
            assert info.role[new_leader] == LEADER and info.role[0] == FOLLOWER
            assert reward[new_leader] == 0.0
        if takeover_s is None and core.leader[0] != 0:
            takeover_s, new_leader = now, int(core.leader[0])
            assert info.role[new_leader] == LEADER
        elif motors_off_s is None:
            assert info.role[0] == LEADER
        if info.episode_metrics:
            metrics = info.episode_metrics[0]
            break
    assert motors_off_s == pytest.approx(1.0, abs=tick + 1e-9)
    assert not core.sim.motors_on[0] and core.sim.state.pos[0, 2] < 0.5  # it fell
    assert new_leader is not None and new_leader != 0 and core.sim.motors_on[new_leader]
    assert takeover_s - motors_off_s == pytest.approx(timeout, abs=2 * tick + 1e-9)
    assert metrics is not None
    assert metrics["leader_failed_s"] == pytest.approx(1.0, abs=tick + 1e-9)
    assert metrics["leader_takeover_s"] == pytest.approx(timeout, abs=2 * tick + 1e-9)
    assert metrics["drones_lost"] == 0  # the scripted failure is not a loss
    blocks = decode(core.obs_spec, obs)
    assert blocks["role"][new_leader].tolist() == [0.0, 1.0]
    followers = [i for i in range(core.count) if i not in (0, new_leader)]
    assert np.all(blocks["leader_known"][followers] == 1.0) and blocks["leader_known"][new_leader] == 0.0
    core.close()


def test_the_new_leader_flies_the_remaining_waypoints() -> None:
    probe = SwarmEnvCore("leader_failure", seed=0)
    spawn = probe.sim.state.pos[0].round(3).tolist()  # the leader's spawn point
    probe.close()
    overrides = {
        "episode_s": 8.0,
        "events.leader_failure_s": [1.0, 1.0],
        "leader.waypoints": "mission",
        "leader.speed_m_s": 0.5,
        "mission.waypoints_m": [spawn, [0.0, 0.0, 1.0], [1.5, 0.0, 1.0], [-1.5, 0.0, 1.0]],
    }
    core = SwarmEnvCore("leader_failure", seed=0, auto_reset=False, **overrides)
    reached, at_failure, metrics = [], None, None
    for _ in range(core.episode_ticks):
        _, _, _, _, info = core.step(np.zeros((core.count, 2)))
        reached.append(core.tracker.areas[0].waypoints_reached)
        if at_failure is None and not core.sim.motors_on[0]:
            at_failure = reached[-1]
        if info.episode_metrics:
            metrics = info.episode_metrics[0]
            break
    assert core.leader[0] not in (0, -1)
    assert at_failure is not None and at_failure >= 1
    assert all(b >= a for a, b in itertools.pairwise(reached)), "waypoints_reached went back"
    assert metrics is not None and metrics["waypoints_reached"] > at_failure
    assert metrics["waypoints_total"] == 4
    core.close()


# -- episodes across areas, determinism ---------------------------------------------------------------------
def test_auto_reset_restarts_only_the_area_that_ended(tmp_path: Path) -> None:
    path = str(small_arena(tmp_path, episode_s=4.0))
    # Area 0's drones fly east into the arena's wall: no wall shield, which would stop them short of it.
    driven = SwarmEnvCore(path, seed=0, areas=2, auto_reset=True, wall_shield=False)
    hovering = SwarmEnvCore(path, seed=0, areas=2, auto_reset=True, wall_shield=False)
    restarted = None
    for step in range(1, 150):
        _, _, _, _, info = driven.step(east_actions(driven, [0, 1, 2]) if restarted is None else np.zeros((6, 2)))
        hovering.step(np.zeros((6, 2)))
        assert np.array_equal(driven.sim.state.pos[3:], hovering.sim.state.pos[3:])  # area 1 untouched
        if restarted is None and info.finished_areas.size:
            restarted = step
            assert info.finished_areas.tolist() == [0]
            assert info.episode_metrics[0]["drones_lost"] == 3
            assert info.terminal_observation is not None and not info.terminal_observation[:3].any()
            assert driven.tick.tolist() == [0, step]
            assert info.alive.all() and driven.sim.active.all()
    assert restarted is not None, "area 0 never lost its drones"
    assert driven.tick[0] == 149 - restarted and driven.tick[1] == 149
    driven.close()
    hovering.close()


def test_the_wall_shield_stops_a_drone_flown_at_a_wall_short_of_it(tmp_path: Path) -> None:
    # Each drone flown east at full speed on its own, as above but with the shield the vehicle has: it stops
    # in front of the arena's wall instead of crashing into it.
    for drone in range(3):
        core = SwarmEnvCore(str(small_arena(tmp_path, episode_s=4.0)), seed=0, auto_reset=False)
        for _ in range(3 * 48):
            _, _, _, _, info = core.step(east_actions(core, [drone]))
            assert not info.crashed.any()
        gap = core.geofence[0, 1] - core.sim.state.pos[drone, 0]
        assert 0.065 < gap < 0.3  # got there (the drone's radius is 0.065 m), and stopped in front of it
        core.close()


def _rollout(seed: int, steps: int = 50) -> tuple[np.ndarray, np.ndarray]:
    core = SwarmEnvCore("formation", seed=seed)
    rng = np.random.default_rng(123)
    observations, rewards = [core.observe()], []
    for _ in range(steps):
        obs, reward, *_ = core.step(rng.uniform(-1, 1, (core.count, 2)))
        observations.append(obs)
        rewards.append(reward)
    core.close()
    return np.array(observations), np.array(rewards)


def test_the_same_seed_gives_the_same_observations_and_rewards() -> None:
    obs_a, reward_a = _rollout(7)
    obs_b, reward_b = _rollout(7)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(reward_a, reward_b)
    obs_c, _ = _rollout(8, steps=1)
    assert not np.array_equal(obs_a[:2], obs_c)


# -- scenario validation of the environment's sections ------------------------------------------------------
def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    for part in parents:
        data = data.setdefault(part, {})
    data[leaf] = value


BAD_SECTIONS = {
    "unknown observation key": ("formation", {"observation.neighbor_slots": 3}, "observation.neighbor_slots"),
    "unknown action key": ("formation", {"action.max_speed_m_s": 1.0}, "action.max_speed_m_s"),
    "unknown leader key": ("waypoints", {"leader.speeed_m_s": 0.3}, "leader.speeed_m_s"),
    "unknown events key": ("leader_failure", {"events.leader_crash_s": [1.0, 2.0]}, "events.leader_crash_s"),
    "unknown rewards key": ("formation", {"rewards.swarmation_bonus": 10.0}, "rewards.swarmation_bonus"),
    "bad slot policy": ("formation", {"observation.slot_policy": "random"}, "observation.slot_policy"),
    "failure without leader": ("formation", {"events.leader_failure_s": [1.0, 2.0]}, "events.leader_failure_s"),
    "failure after the episode": (
        "leader_failure",
        {"events.leader_failure_s": [8.0, 60.0]},
        "events.leader_failure_s",
    ),
    "episode shorter than failure": ("leader_failure", {"episode_s": 10.0}, "events.leader_failure_s"),
    "failure range reversed": ("leader_failure", {"events.leader_failure_s": [20.0, 8.0]}, "events.leader_failure_s"),
    "good region beats a collision": ("formation", {"rewards.good_region": 100.0}, "rewards"),
    "too close milder than bad region": ("formation", {"rewards.too_close": -5.0}, "rewards"),
    "obstacle as bad as a drone collision": ("formation", {"rewards.obstacle_collision": -79.0}, "rewards"),
}


@pytest.mark.parametrize(("name", "changes", "key"), list(BAD_SECTIONS.values()), ids=list(BAD_SECTIONS))
def test_a_bad_environment_section_names_file_and_key(
    tmp_path: Path, name: str, changes: dict[str, Any], key: str
) -> None:
    data = shipped_data(name)
    for dotted, value in changes.items():
        _set(data, dotted, value)
    path = write_yaml(tmp_path, data)
    with pytest.raises(ConfigError) as raised:
        SwarmEnvCore(str(path), seed=0)
    assert raised.value.key == key
    assert str(path) in str(raised.value) and key in str(raised.value)
    if key == "rewards":  # an ordering involves several keys: the message names the broken rule
        changed = next(iter(changes)).split(".")[1]
        assert changed in raised.value.reason


def test_a_bad_override_through_make_env_names_the_shipped_file() -> None:
    with pytest.raises(ConfigError) as raised:
        sim_bullet.make_env("leader_failure", **{"leader.timeout": 1.0})
    assert raised.value.key == "leader.timeout"
    assert str(scenario_path("leader_failure")) in str(raised.value)


@pytest.mark.parametrize("name", shipped_scenarios())
def test_with_overrides_round_trips_and_revalidates(name: str) -> None:
    scenario = load_scenario(name)
    assert with_overrides(scenario, seed=scenario.seed) == scenario
    changed = with_overrides(scenario, **{"rewards.good_region": 30.0, "observation.slot_policy": "zero-fill"})
    assert changed.rewards.good_region == 30.0 and changed.observation.slot_policy == "zero-fill"
    assert changed.source == scenario.source
    with pytest.raises(ConfigError) as raised:
        with_overrides(scenario, **{"observation.slot_policy": "shuffled"})
    assert raised.value.key == "observation.slot_policy" and scenario.source in str(raised.value)


def test_a_loaded_scenario_with_overrides_drives_the_core() -> None:
    core = SwarmEnvCore(load_scenario("formation"), seed=0, episode_s=1.0, **{"swarm.drones": 3})
    assert core.episode_ticks == 48 and core.count == 3 and core.obs_spec.neighbour_slots == 2
    core.close()
