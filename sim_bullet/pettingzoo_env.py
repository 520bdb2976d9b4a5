"""PettingZoo `ParallelEnv` view of one training area of the swarm environment.

Agents are "drone_0" ... "drone_{N-1}"; every drone is an agent, the scripted leader included (its action
is ignored and its reward is zero; its observation's role block says it leads). A drone that crashes is
terminated and leaves `agents` for good, as PettingZoo's convention wants; at the episode's time limit all
remaining agents are truncated.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from flightstack.scenario import Scenario

from .env import SwarmEnvCore


class SwarmParallelEnv(ParallelEnv):
    metadata: ClassVar[dict] = {"name": "swarm_v1", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scenario: Scenario | str | Path, seed: int | None = None, **overrides) -> None:
        overrides = {**overrides, "areas": 1}
        self.core = SwarmEnvCore(scenario, seed=seed, auto_reset=False, **overrides)
        self.possible_agents = [f"drone_{i}" for i in range(self.core.n)]
        self.agents: list[str] = []
        size, dims = self.core.obs_spec.size, self.core.action_spec.dims
        self._observation_space = spaces.Box(-np.inf, np.inf, (size,), dtype=np.float32)
        self._action_space = spaces.Box(-1.0, 1.0, (dims,), dtype=np.float32)
        self.render_mode = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs = self.core.reset(seed)
        self.agents = list(self.possible_agents)
        observations = {agent: obs[i] for i, agent in enumerate(self.possible_agents)}
        infos = {agent: {"role": int(self.core.role[0, i])} for i, agent in enumerate(self.possible_agents)}
        return observations, infos

    def step(self, actions: dict[str, np.ndarray]):
        dims = self.core.action_spec.dims
        batch = np.zeros((self.core.count, dims))
        for agent, action in actions.items():
            batch[self.possible_agents.index(agent)] = action
        obs, reward, terminated, truncated, info = self.core.step(batch)
        live = self.agents
        observations = {a: obs[self.possible_agents.index(a)] for a in live}
        rewards = {a: float(reward[self.possible_agents.index(a)]) for a in live}
        terminations = {a: bool(terminated[self.possible_agents.index(a)]) for a in live}
        truncations = {a: bool(truncated[self.possible_agents.index(a)]) for a in live}
        infos = {}
        for a in live:
            i = self.possible_agents.index(a)
            infos[a] = {
                "role": int(info.role[i]),
                "reward_components": {name: float(v[i]) for name, v in info.reward_components.items()},
            }
            if info.episode_metrics:
                infos[a]["episode_metrics"] = info.episode_metrics[0]
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def close(self) -> None:
        self.core.close()


def make_env(scenario: Scenario | str | Path, **overrides) -> SwarmParallelEnv:
    """The swarm environment of one training area as a PettingZoo ParallelEnv.

    `overrides` are dotted scenario keys (`**{"swarm.drones": 8}`) plus `seed`.
    """
    seed = overrides.pop("seed", None)
    return SwarmParallelEnv(scenario, seed=seed, **overrides)
