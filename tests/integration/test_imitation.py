"""The DAgger warm start: the student learns the baseline's actions, PPO then starts with a critic-only phase.

Real environment, real baseline, real SB3 policy; a 3-drone, 2 s-episode scenario keeps it short.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from flightstack.config import ConfigError
from flightstack.scenario import load_scenario
from sim_bullet.env import FOLLOWER, SwarmEnvCore
from sim_bullet.eval import baseline_policy
from sim_bullet.imitation import PretrainConfig, TeacherPull, fit_action_mean, freeze_all_but_critic, pretrain
from sim_bullet.train import load_train_config, train
from sim_bullet.vec_env import SwarmVecEnv
from tests.integration.test_train import ROLLOUT, read_lines, scalar_tags, tiny_config, tiny_scenario, write_yaml


def held_out(scenario, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Follower observations of baseline flights on seeds pretraining never saw, with the baseline's actions:
    8 whole episodes (8 areas for the 2 s episode), so that the measure does not hang on one start."""
    core = SwarmEnvCore(scenario, seed=seed, auto_reset=True, areas=8)
    teacher = baseline_policy(core)
    observations, labels = [], []
    obs = core.observe()
    for _ in range(core.episode_ticks):
        action = teacher(obs)
        live = core.sim.active & (core.role.reshape(-1) == FOLLOWER)
        observations.append(obs[live])
        labels.append(action[live])
        obs, *_ = core.step(action)
    core.close()
    return np.concatenate(observations).astype(np.float32), np.concatenate(labels)


def mean_error(model: PPO, obs: np.ndarray, labels: np.ndarray) -> float:
    with torch.no_grad():
        mean = model.policy.get_distribution(torch.as_tensor(obs)).distribution.mean.numpy()
    return float(np.mean((mean - labels) ** 2))


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory):
    return load_scenario(tiny_scenario(tmp_path_factory.mktemp("imitation"), "formation"))


def test_dagger_fits_the_baseline_on_observations_it_never_saw(scenario) -> None:
    torch.manual_seed(0)
    env = SwarmVecEnv(scenario, seed=5, areas=2)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    obs, labels = held_out(scenario, seed=999)
    before = mean_error(model, obs, labels)
    config = PretrainConfig(teacher="baseline", rounds=2, steps_per_round=3000, epochs=20, batch_size=256)
    summary = pretrain(model.policy, config, [scenario], areas=2, seed=3, progress=io.StringIO())
    after = mean_error(model, obs, labels)
    env.close()
    # An untrained actor's error is about the labels' variance. Two short DAgger rounds leave 15-31 % of it on
    # 8 unseen episodes (four held-out seeds tried); a fit that failed leaves all of it.
    assert after < 0.4 * before, (before, after)
    assert [r["teacher_share"] for r in summary["rounds"]] == [1.0, 0.5]
    # 5 % of each round's decisions are kept out of the fit; their error is the fit's honest measure
    assert summary["rounds"][1]["dataset"] > summary["rounds"][0]["dataset"] >= 0.9 * 3000
    assert summary["held_out_decisions"] >= 0.02 * summary["rounds"][1]["dataset"]
    assert summary["rounds"][1]["held_out_mse"] < 0.3 * before
    assert np.allclose(model.policy.log_std.detach().numpy(), config.log_std)


def test_the_critic_warm_up_leaves_the_actor_untouched(scenario) -> None:
    env = SwarmVecEnv(scenario, seed=5, areas=2)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=2, device="cpu")
    before = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    freeze_all_but_critic(model.policy, True)
    model.learn(64 * env.num_envs)
    changed = {name for name, p in model.policy.named_parameters() if not torch.equal(p, before[name])}
    assert changed and all(name.startswith(("mlp_extractor.value_net", "value_net")) for name in changed), changed
    freeze_all_but_critic(model.policy, False)
    assert all(p.requires_grad for p in model.policy.parameters())
    env.close()


def test_the_teacher_pull_moves_the_actor_towards_the_teacher_and_lets_go_as_it_decays(scenario) -> None:
    torch.manual_seed(1)
    env = SwarmVecEnv(scenario, seed=5, areas=2)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    core = SwarmEnvCore(scenario, seed=6, areas=1)
    config = PretrainConfig(teacher="baseline", batch_size=256, teacher_weight=1.0, teacher_decay_steps=1000)
    pull = TeacherPull(model.policy, config, core, seed=0)
    obs, labels = held_out(scenario, seed=999)
    before = mean_error(model, obs, labels)
    losses = [pull.step(obs, steps=0) for _ in range(15)]
    assert mean_error(model, obs, labels) < 0.3 * before, (before, losses)
    assert losses[-1] < 0.5 * losses[0] <= before  # each pass reports its batches' mean action MSE
    assert pull.weight(0) == 1.0 and pull.weight(500) == pytest.approx(0.5) and pull.weight(5000) == 0.0
    frozen = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    assert pull.step(obs, steps=1000) is None  # decayed: nothing moves
    leaders = obs.copy()
    leaders[:, core.obs_spec.slices()["role"]] = [0.0, 1.0]
    assert TeacherPull(model.policy, config, core, seed=0).step(leaders, steps=0) is None  # leaders fly scripted
    assert all(torch.equal(p, frozen[name]) for name, p in model.policy.named_parameters())
    core.close()
    env.close()


def test_a_warm_started_run_records_its_pretraining(tmp_path: Path) -> None:
    data = tiny_config(
        tmp_path,
        total_steps=3 * ROLLOUT,
        pretrain={
            "teacher": "chain", "rounds": 1, "steps_per_round": 500, "critic_warmup_steps": ROLLOUT,
            "teacher_weight": 0.5, "final_epochs": 2,
        },
        eval={"every_steps": 10 * ROLLOUT, "episodes": 2},
    )  # fmt: skip
    progress = io.StringIO()
    run = train(load_train_config(write_yaml(tmp_path / "train.yaml", data)), tmp_path / "run", progress=progress)
    summary = json.loads((run / "pretrain.json").read_text())
    assert summary["teacher"] == "chain" and summary["rounds"][0]["dataset"] >= 0.9 * 500
    assert summary["final_fit"]["epochs"] == 2 and summary["final_fit"]["held_out_mse"] is not None
    assert (run / "checkpoints" / "pretrained.zip").exists()
    text = progress.getvalue()
    assert "critic warm-up: only the value function trains" in text
    assert "critic warm-up over at" in text
    assert json.loads((run / "config.json").read_text())["pretrain"]["critic_warmup_steps"] == ROLLOUT
    # The imitated policy is evaluated as the warm-up ends (the periodic evaluation is not due yet), and
    # the teacher's pull ran in the PPO updates after it.
    assert [entry["steps"] for entry in read_lines(run / "evals.jsonl")] == [ROLLOUT]
    assert {"train/teacher_mse", "train/teacher_weight"} <= scalar_tags(run)


@pytest.mark.parametrize(
    ("pretrain_section", "key"),
    [
        ({"teacher": "expert"}, "pretrain.teacher"),
        ({"teacher": "baseline", "rounds": 0}, "pretrain.rounds"),
        ({"teacher": "baseline", "log_std": 3}, "pretrain.log_std"),
        ({"teacher": "baseline", "warmup": 10}, "pretrain.warmup"),
        ({"teacher": "chain", "teacher_weight": 2}, "pretrain.teacher_weight"),
    ],
)
def test_a_bad_pretrain_section_names_the_key(tmp_path: Path, pretrain_section: dict, key: str) -> None:
    path = write_yaml(tmp_path / "train.yaml", tiny_config(tmp_path, pretrain=pretrain_section))
    with pytest.raises(ConfigError) as caught:
        load_train_config(path)
    assert caught.value.key == key


def test_without_a_pretrain_section_there_is_no_teacher(tmp_path: Path) -> None:
    config = load_train_config(write_yaml(tmp_path / "train.yaml", tiny_config(tmp_path)))
    assert config.pretrain.teacher is None


def test_a_decaying_fit_follows_half_a_cosine_and_restores_the_rate() -> None:
    class Recorder(torch.optim.SGD):
        def __init__(self, params) -> None:
            super().__init__(params, lr=0.1)
            self.rates: list[float] = []

        def step(self, closure=None):
            self.rates.append(self.param_groups[0]["lr"])
            return super().step(closure)

    class Line(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.linear = torch.nn.Linear(3, 2)

        def get_distribution(self, obs):
            return SimpleNamespace(distribution=SimpleNamespace(mean=self.linear(obs)))

    line = Line()
    optimizer = Recorder(line.parameters())
    obs = np.random.default_rng(0).normal(size=(40, 3)).astype(np.float32)
    losses = fit_action_mean(line, optimizer, obs, obs[:, :2] * 2.0, 2, 10, np.random.default_rng(1), decay=True)
    expected = [0.1 * 0.5 * (1 + np.cos(np.pi * i / 8)) for i in range(8)]  # 2 epochs of 4 batches
    np.testing.assert_allclose(optimizer.rates, expected, atol=1e-12)
    assert optimizer.param_groups[0]["lr"] == 0.1 and losses[1] < losses[0]
