"""SwarmVecEnv against Stable-Baselines3's VecEnv contract, checked by hand (SB3 has no VecEnv checker):
shapes and dtypes, episode infos, terminal observations, black death for crashed drones, and a real PPO run.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from flightstack.action import velocity_to_action
from flightstack.scenario import scenario_path
from sim_bullet.vec_env import SwarmVecEnv

SMALL = {"areas": 2, "swarm.drones": 3}  # 2 areas x 3 drones: 6 slots


def small_arena(tmp_path: Path, episode_s: float) -> str:
    """The formation scenario in a 2 x 2 m walled arena without obstacles (the wall is near every spawn)."""
    data = yaml.safe_load(scenario_path("formation").read_text())
    data["episode_s"] = episode_s
    data["areas"] = 2
    data["arena"] = {"size_m": [2.0, 2.0], "height_m": 2.5, "boundary": True}
    data["swarm"]["drones"] = 3
    data["swarm"]["spawn"] = {"center_m": [0.0, 0.0], "size_m": [1.0, 1.0], "altitude_m": 1.0, "min_separation_m": 0.4}
    path = tmp_path / "small_arena.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path)


def east(env: SwarmVecEnv, slots: list[int]) -> np.ndarray:
    """Actions: full speed to world east for `slots`, zero for the others."""
    core = env.core
    actions = np.zeros((env.num_envs, 2), dtype=np.float32)
    yaw = core.sim.sensors_frame.pose.yaw_rad[slots]
    actions[slots] = velocity_to_action(core.action_spec, np.tile([1.0, 0.0, 0.0], (len(slots), 1)), yaw)
    return actions


def test_reset_and_step_have_the_shapes_and_dtypes_sb3_expects() -> None:
    env = SwarmVecEnv("formation", seed=0, episode_s=2.0, **SMALL)
    size = env.core.obs_spec.size
    assert env.num_envs == 6
    assert env.observation_space.shape == (size,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs = env.reset()
    assert obs.shape == (6, size) and obs.dtype == np.float32
    assert all(env.observation_space.contains(row) for row in obs)
    env.action_space.seed(0)
    for _ in range(3):
        obs, reward, done, infos = env.step(np.stack([env.action_space.sample() for _ in range(6)]))
        assert obs.shape == (6, size) and obs.dtype == np.float32 and np.isfinite(obs).all()
        assert reward.shape == (6,) and reward.dtype == np.float32
        assert done.shape == (6,) and done.dtype == bool and not done.any()
        assert isinstance(infos, list) and len(infos) == 6 and all(isinstance(i, dict) for i in infos)
    assert env.get_attr("tick_s") == [env.core.tick_s] * 6
    assert env.get_attr("tick_s", indices=[1, 4]) == [env.core.tick_s] * 2
    assert env.env_is_wrapped(object) == [False] * 6
    env.close()


@pytest.mark.slow
def test_vec_env_seed_is_used_by_the_next_reset() -> None:
    env = SwarmVecEnv("formation", seed=0, **SMALL)
    env.seed(11)
    seeded = env.reset()
    assert np.array_equal(seeded, SwarmVecEnv("formation", seed=11, **SMALL).reset())
    assert not np.array_equal(seeded, SwarmVecEnv("formation", seed=0, **SMALL).reset())


def test_a_time_limit_ends_every_slot_with_episode_info_and_terminal_observation() -> None:
    env = SwarmVecEnv("formation", seed=0, episode_s=0.5, **SMALL)  # 24 ticks
    env.reset()
    returns = np.zeros(6)
    for step in range(1, 25):
        obs, reward, done, infos = env.step(np.zeros((6, 2), dtype=np.float32))
        returns += reward
        if step < 24:
            assert not done.any() and not any("episode" in i for i in infos)
    assert done.all()
    for i, info in enumerate(infos):
        assert info["episode"]["l"] == 24
        assert info["episode"]["r"] == pytest.approx(returns[i], rel=1e-5)
        assert info["TimeLimit.truncated"] is True
        terminal = info["terminal_observation"]
        assert terminal.shape == obs[i].shape and terminal.any() and not np.array_equal(terminal, obs[i])
    assert env.core.tick.tolist() == [0, 0]  # both areas restarted
    assert len(env.finished_episode_metrics) == 2
    _, _, done, infos = env.step(np.zeros((6, 2), dtype=np.float32))
    assert not done.any() and not any(infos)
    env.close()


@pytest.mark.slow
def test_a_crashed_slot_is_done_once_then_waits_with_zeros_until_its_area_restarts(tmp_path: Path) -> None:
    # 96 ticks; drone 0 is flown into the arena's wall, so no wall shield (it would stop the drone short of it)
    env = SwarmVecEnv(small_arena(tmp_path, episode_s=2.0), seed=0, wall_shield=False)
    env.reset()
    returns, crashed_at = 0.0, None
    for step in range(1, 97):
        obs, reward, done, infos = env.step(east(env, [0]) if crashed_at is None else np.zeros((6, 2), np.float32))
        if crashed_at is None:
            returns += reward[0]
            if done[0]:
                crashed_at = step
                episode = infos[0]["episode"]
                assert episode["l"] == step and episode["r"] == pytest.approx(returns, rel=1e-5)
                assert infos[0]["TimeLimit.truncated"] is False
                assert "terminal_observation" in infos[0]
                assert not obs[0].any()
            else:
                assert obs[0].any()
        elif step < 96:
            assert not done[0] and "episode" not in infos[0]
            assert not obs[0].any() and reward[0] == 0.0
        if step < 96:
            assert not done[1:].any() and obs[1:].any(axis=1).all()
    assert crashed_at is not None and crashed_at < 90, "slot 0 never reached the wall"
    # The area's episode ended at tick 96: every slot of it starts again, the crashed one counted only once.
    assert env.core.tick[0] == 0 and env.core.sim.active.all()
    assert "episode" not in infos[0]
    assert all(infos[i]["episode"]["l"] == 96 for i in range(1, 6))
    assert obs[0].any()
    obs, _, done, _ = env.step(np.zeros((6, 2), np.float32))
    assert not done.any() and obs[0].any()
    env.close()


@pytest.mark.slow
def test_ppo_learns_on_the_vec_env() -> None:
    from stable_baselines3 import PPO

    env = SwarmVecEnv("formation", seed=0, episode_s=0.5, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SB3's notes about CPU and render_mode
        model = PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0)
        model.learn(256)
    assert model.num_timesteps >= 256
    assert len(model.ep_info_buffer) > 0
    assert all(set(e) >= {"r", "l"} and e["l"] == 24 for e in model.ep_info_buffer)
    action, _ = model.predict(env.reset(), deterministic=True)
    assert action.shape == (6, 2)
    env.close()


@pytest.mark.slow
def test_a_mixed_env_steps_every_scenario_side_by_side() -> None:
    from sim_bullet.vec_env import MixedVecEnv

    formation = SwarmVecEnv("formation", seed=1, episode_s=0.5, **SMALL)
    waypoints = SwarmVecEnv("waypoints", seed=2, episode_s=1.0, areas=1, **{"swarm.drones": 3})
    mixed = MixedVecEnv([formation, waypoints])
    assert mixed.num_envs == 6 + 3
    obs = mixed.reset()
    assert obs.shape == (9, formation.observation_space.shape[0])
    # the parts' own observations, in order: the first reset replays each part's constructor episode
    alone = SwarmVecEnv("formation", seed=1, episode_s=0.5, **SMALL).reset()
    np.testing.assert_array_equal(obs[:6], alone)
    actions = np.zeros((9, 2), dtype=np.float32)
    actions[6:] = 0.5  # only the waypoints slots move
    for _ in range(round(1.0 * 48)):
        mixed.step_async(actions)
        obs, rewards, dones, infos = mixed.step_wait()
    assert rewards.shape == (9,) and dones.shape == (9,) and len(infos) == 9
    assert mixed.last_reward_components["total"].shape == (9,)
    scenarios = {m["episode_s"] for m in mixed.finished_episode_metrics}
    assert scenarios == {0.5, 1.0}  # both parts finished episodes and reported them through the mixture
    assert not formation.finished_episode_metrics and not waypoints.finished_episode_metrics
    mixed.close()


def test_a_mixed_env_refuses_scenarios_with_different_observation_specs() -> None:
    from sim_bullet.vec_env import MixedVecEnv

    three = SwarmVecEnv("formation", seed=1, **SMALL)
    four = SwarmVecEnv("formation", seed=1, areas=1, **{"swarm.drones": 4})  # one more neighbour slot
    with pytest.raises(ValueError, match="cannot share a policy"):
        MixedVecEnv([three, four])
    three.close()
    four.close()
