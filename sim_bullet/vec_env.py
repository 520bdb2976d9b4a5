"""Stable-Baselines3 `VecEnv` over every drone of every training area: one slot per drone.

One shared network acts for all slots, each with its own observation (the design's centralised learning,
decentralised execution). A crashed drone's slot reports `done` once, then waits with a zero observation
and zero reward until its area's episode ends ("black death", as PettingZoo-to-SB3 wrappers do), so slots
stay aligned with drones. Areas reset on their own when their episode ends. Each finished slot episode
puts `{"episode": {"r", "l"}}` in its info, which SB3 logs as ep_rew_mean / ep_len_mean; finished area
episodes add `episode_metrics` and each step's `reward_components` are available to callbacks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from flightstack.scenario import Scenario

from .env import SwarmEnvCore


def slot_indices(num_envs: int, indices) -> list[int]:
    """SB3's `indices` argument (None, one index or several) as a list of slot indices."""
    if indices is None:
        return list(range(num_envs))
    return [indices] if isinstance(indices, int) else list(indices)


class _CorePlumbing:
    """SB3's per-slot attribute and method access, answered by the one core behind every slot."""

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.core, attr_name) for _ in self._indices(indices)]

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.core, method_name)(*method_args, **method_kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._indices(indices)]

    def _indices(self, indices) -> list[int]:
        return slot_indices(self.num_envs, indices)


class SwarmVecEnv(_CorePlumbing, VecEnv):
    def __init__(self, scenario: Scenario | str | Path, seed: int | None = None, **overrides) -> None:
        self.core = SwarmEnvCore(scenario, seed=seed, auto_reset=True, **overrides)
        size, dims = self.core.obs_spec.size, self.core.action_spec.dims
        observation_space = spaces.Box(-np.inf, np.inf, (size,), dtype=np.float32)
        action_space = spaces.Box(-1.0, 1.0, (dims,), dtype=np.float32)
        super().__init__(self.core.count, observation_space, action_space)
        self._actions = np.zeros((self.core.count, dims))
        self._returns = np.zeros(self.core.count)
        self._lengths = np.zeros(self.core.count, dtype=np.int64)
        self._in_episode = np.ones(self.core.count, dtype=bool)
        self.last_reward_components: dict[str, np.ndarray] = {}
        self.finished_episode_metrics: list[dict] = []

    def reset(self) -> np.ndarray:
        seeds = getattr(self, "_seeds", None) or [None]
        obs = self.core.reset(seeds[0])
        if hasattr(self, "_reset_seeds"):
            self._reset_seeds()
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._in_episode[:] = True
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.core.count, -1)

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.core.step(self._actions)
        reward = np.where(self._in_episode, reward, 0.0).astype(np.float32)
        self._returns += reward
        self._lengths += self._in_episode
        done = (terminated | truncated) & self._in_episode
        area_restarted = np.isin(np.arange(self.core.count) // self.core.n, info.finished_areas)
        infos: list[dict] = [{} for _ in range(self.core.count)]
        for i in np.flatnonzero(done).tolist():
            infos[i]["episode"] = {"r": float(self._returns[i]), "l": int(self._lengths[i])}
            infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            if info.terminal_observation is not None and area_restarted[i]:
                infos[i]["terminal_observation"] = info.terminal_observation[i]
            else:
                infos[i]["terminal_observation"] = obs[i]
        # A slot whose drone crashed waits, done once, until its area restarts.
        waiting = ~self._in_episode & area_restarted
        dones = done | waiting
        self._in_episode &= ~done
        self._in_episode |= area_restarted
        self._returns[area_restarted | done] = 0.0
        self._lengths[area_restarted | done] = 0
        obs = np.where(self._in_episode[:, None], obs, 0.0).astype(np.float32)
        self.last_reward_components = info.reward_components
        self.finished_episode_metrics.extend(info.episode_metrics.values())
        return obs, reward, dones, infos

    def close(self) -> None:
        self.core.close()

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.core, attr_name, value)


class MixedVecEnv(_CorePlumbing, VecEnv):
    """Several SwarmVecEnvs (one scenario each, the same observation and action spaces) as one VecEnv.

    Training on the mixture keeps every scenario in every rollout, so what one scenario teaches (obstacles,
    a leader, an alley) is not forgotten while another is learned, as it is when a curriculum trains one
    scenario at a time. Slots are the parts' slots in order."""

    def __init__(self, parts: list[SwarmVecEnv]) -> None:
        if not parts:
            raise ValueError("MixedVecEnv needs at least one environment")
        first = parts[0]
        for part in parts[1:]:
            if part.core.obs_spec.spec_id != first.core.obs_spec.spec_id:
                raise ValueError(
                    f"scenario {part.core.scenario.name} builds observation spec {part.core.obs_spec.spec_id}, "
                    f"{first.core.scenario.name} builds {first.core.obs_spec.spec_id}: they cannot share a policy"
                )
            if part.action_space != first.action_space:
                raise ValueError(f"scenario {part.core.scenario.name} has another action space")
        self.parts = parts
        self.core = first.core  # the spec holder for callers that read core.obs_spec
        self._bounds = np.cumsum([0] + [p.num_envs for p in parts])
        super().__init__(int(self._bounds[-1]), first.observation_space, first.action_space)
        self.last_reward_components: dict[str, np.ndarray] = {}
        self.finished_episode_metrics: list[dict] = []

    def _split(self, values: np.ndarray) -> list[np.ndarray]:
        return [values[a:b] for a, b in zip(self._bounds[:-1], self._bounds[1:], strict=True)]

    def reset(self) -> np.ndarray:
        return np.concatenate([part.reset() for part in self.parts])

    def step_async(self, actions: np.ndarray) -> None:
        for part, chunk in zip(self.parts, self._split(np.asarray(actions)), strict=True):
            part.step_async(chunk)

    def step_wait(self):
        results = [part.step_wait() for part in self.parts]
        obs = np.concatenate([r[0] for r in results])
        rewards = np.concatenate([r[1] for r in results])
        dones = np.concatenate([r[2] for r in results])
        infos = [info for r in results for info in r[3]]
        names = self.parts[0].last_reward_components.keys()
        self.last_reward_components = {
            name: np.concatenate([part.last_reward_components[name] for part in self.parts]) for name in names
        }
        for part in self.parts:
            self.finished_episode_metrics.extend(part.finished_episode_metrics)
            part.finished_episode_metrics.clear()
        return obs, rewards, dones, infos

    def close(self) -> None:
        for part in self.parts:
            part.close()

    def seed(self, seed: int | None = None):
        return [None] * self.num_envs

    def set_attr(self, attr_name, value, indices=None) -> None:
        for part in self.parts:
            setattr(part.core, attr_name, value)
