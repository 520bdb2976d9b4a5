"""A warm start for PPO: imitate the classical baseline with DAgger before reinforcement learning begins.

PPO from a random network spends most of its budget rediscovering what the flocking baseline already does
(gather, keep the spacing, follow the leader); the Unity project's 15-hour run (docs/reward-design.md) is
largely that. The baseline reads exactly the policy's observation and answers in its action space
(`flightstack/baseline.py`), so it can label any observation the student meets, which is what DAgger needs
(Ross, Gordon and Bagnell, 2011): round 0 flies the teacher, each later round flies a mixture that hands more
and more ticks to the student, every follower's observation is labelled with the teacher's action, and the
student is fitted to the aggregate by least squares on its action mean. Then PPO starts from a policy that
flies like the baseline and improves on what the reward pays for and the baseline cannot do (queueing through
an alley, no contact at all). The teacher is the baseline itself or the same flocking with its leader-follower
chain on (`TEACHERS`), which files through a gap rather than arriving side by side.

Two details keep PPO from wrecking the warm start: the action noise is set small after fitting
(`log_std`), and the critic, which knows nothing yet, trains alone for `critic_warmup_steps` (every other
parameter frozen) so the first policy updates do not follow advantages of a random value function.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from flightstack.baseline import FLOCKING_VARIANTS
from flightstack.scenario import Scenario

from .env import FOLLOWER, SwarmEnvCore
from .eval import baseline_policy

VALUE_PARAMETERS = ("mlp_extractor.value_net", "value_net")  # SB3 ActorCriticPolicy's critic-only parts
# Teachers by name: the flocking baseline's gain sets (`flightstack.baseline.FLOCKING_VARIANTS`).
TEACHERS = FLOCKING_VARIANTS


@dataclass(frozen=True)
class PretrainConfig:
    teacher: str | None = None  # a name of TEACHERS to warm-start from; None: no pre-training
    rounds: int = 4  # DAgger rounds; round r flies the teacher on a share 0.5**r of the ticks
    steps_per_round: int = 50_000  # follower decisions collected per scenario per round
    epochs: int = 6  # passes over the aggregate dataset after each round
    final_epochs: int = 0  # after the last round, passes over the aggregate with the rate falling to zero (cosine)
    holdout: float = 0.05  # share of each round's decisions kept out of fitting, to measure the held-out MSE
    batch_size: int = 2048
    learning_rate: float = 1e-3
    log_std: float = -1.2  # the Gaussian's log standard deviation PPO starts from (std 0.30)
    critic_warmup_steps: int = 0  # PPO steps that train only the critic
    teacher_weight: float = 0.0  # during PPO: after each update, pull the actor towards the teacher this much
    teacher_decay_steps: int = 0  # the pull falls linearly to zero over these PPO steps (0: it stays constant)


def actor_parameters(policy) -> list:
    return [p for name, p in policy.named_parameters() if not name.startswith((*VALUE_PARAMETERS, "log_std"))]


def freeze_all_but_critic(policy, frozen: bool) -> None:
    """Critic warm-up: while frozen, only the value branch and head receive gradients."""
    for name, parameter in policy.named_parameters():
        parameter.requires_grad_(not frozen or name.startswith(VALUE_PARAMETERS))


def collect(core: SwarmEnvCore, teacher, student, teacher_share: float, decisions: int, rng) -> tuple:
    """Fly `core` with a per-area mixture of teacher and student; every live follower's observation, labelled."""
    observations, labels = [], []
    collected = 0
    n = core.n
    obs = core.observe()
    while collected < decisions:
        label = teacher(obs)
        live = core.sim.active & (core.role.reshape(-1) == FOLLOWER)
        observations.append(obs[live].astype(np.float32))
        labels.append(label[live].astype(np.float32))
        collected += int(live.sum())
        if teacher_share >= 1.0:
            action = label
        else:
            by_teacher = np.repeat(rng.random(core.groups) < teacher_share, n)  # whole areas: no mixed swarms
            action = np.where(by_teacher[:, None], label, student(obs))
        obs, *_ = core.step(action)
    return np.concatenate(observations), np.concatenate(labels)


def fit_action_mean(
    policy, optimizer, observations: np.ndarray, labels: np.ndarray, epochs: int, batch_size: int, rng, decay=False
):
    """`epochs` passes of least squares on the action mean; the mean batch loss of each pass. decay: the
    optimizer's learning rate falls from its value to zero over the passes (half a cosine), and is restored."""
    import torch

    obs_t = torch.as_tensor(observations)
    lab_t = torch.as_tensor(labels)
    losses = []
    batches_per_epoch = -(-len(obs_t) // batch_size)
    total_batches = max(epochs * batches_per_epoch, 1)
    rates = [group["lr"] for group in optimizer.param_groups]
    done = 0
    for _ in range(epochs):
        order = torch.as_tensor(rng.permutation(len(obs_t)))
        total, batches = 0.0, 0
        for start in range(0, len(order), batch_size):
            if decay:
                share = 0.5 * (1.0 + np.cos(np.pi * done / total_batches))
                for group, rate in zip(optimizer.param_groups, rates, strict=True):
                    group["lr"] = rate * share
            index = order[start : start + batch_size]
            mean = policy.get_distribution(obs_t[index]).distribution.mean
            loss = torch.mean((mean - lab_t[index]) ** 2)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach())
            batches += 1
            done += 1
        losses.append(total / max(batches, 1))
    for group, rate in zip(optimizer.param_groups, rates, strict=True):
        group["lr"] = rate
    return losses


def mean_squared_error(policy, observations: np.ndarray, labels: np.ndarray, batch_size: int = 65536) -> float | None:
    """Mean squared error of the policy's action mean against `labels`, per action entry; None for no data."""
    import torch

    if len(observations) == 0:
        return None
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(observations), batch_size):
            obs = torch.as_tensor(observations[start : start + batch_size])
            mean = policy.get_distribution(obs).distribution.mean.numpy()
            total += float(np.sum((mean - labels[start : start + batch_size]) ** 2))
    return total / labels.size


def pretrain(policy, config: PretrainConfig, scenarios: list[Scenario], areas: int, seed: int, progress=None) -> dict:
    """DAgger from the baseline on every scenario in `scenarios`; returns a summary for the run directory."""
    import torch

    if config.teacher not in TEACHERS:
        raise ValueError(f"unknown teacher {config.teacher!r}: choose one of {sorted(TEACHERS)}")
    progress = progress or sys.stderr
    rng = np.random.default_rng(seed)
    optimizer = torch.optim.Adam(actor_parameters(policy), lr=config.learning_rate)
    cores = [SwarmEnvCore(sc, seed=seed + 7919 * i, auto_reset=True, areas=areas) for i, sc in enumerate(scenarios)]
    teachers = [baseline_policy(core, TEACHERS[config.teacher]) for core in cores]

    with torch.no_grad():  # the student flies with the action noise PPO will start from, not the initial std 1
        policy.log_std.fill_(config.log_std)

    def student(obs: np.ndarray) -> np.ndarray:
        return policy.predict(obs.astype(np.float32), deterministic=False)[0]

    data_obs: list[np.ndarray] = []
    data_labels: list[np.ndarray] = []
    held_obs: list[np.ndarray] = []
    held_labels: list[np.ndarray] = []
    rounds = []
    started = time.perf_counter()

    def fit(epochs: int, decay: bool) -> tuple[float, float | None]:
        all_obs, all_labels = np.concatenate(data_obs), np.concatenate(data_labels)
        policy.set_training_mode(True)
        losses = fit_action_mean(policy, optimizer, all_obs, all_labels, epochs, config.batch_size, rng, decay=decay)
        policy.set_training_mode(False)
        held = mean_squared_error(policy, np.concatenate(held_obs), np.concatenate(held_labels))
        return losses[-1], held

    try:
        for r in range(config.rounds):
            share = 0.5**r
            for core, teacher in zip(cores, teachers, strict=True):
                obs, labels = collect(core, teacher, student, share, config.steps_per_round, rng)
                out = rng.random(len(obs)) < config.holdout
                data_obs.append(obs[~out])
                data_labels.append(labels[~out])
                held_obs.append(obs[out])
                held_labels.append(labels[out])
            mse, held = fit(config.epochs, decay=False)
            dataset = sum(len(o) for o in data_obs)
            rounds.append({"round": r, "teacher_share": share, "dataset": dataset, "mse": mse, "held_out_mse": held})
            wall = time.perf_counter() - started
            eta = wall / (r + 1) * (config.rounds - r - 1)
            print(f"[pretrain] round {r + 1}/{config.rounds}: teacher share {share:.3f}, {dataset:,} "
                  f"labelled decisions, action MSE {mse:.4f} (held out {_text(held)}), {wall:.0f} s, ETA {eta:.0f} s",
                  file=progress, flush=True)  # fmt: skip
        final = None
        if config.final_epochs > 0:
            mse, held = fit(config.final_epochs, decay=True)
            final = {"epochs": config.final_epochs, "mse": mse, "held_out_mse": held}
            print(f"[pretrain] final fit, {config.final_epochs} epochs: action MSE {mse:.4f} (held out {_text(held)}), "
                  f"{time.perf_counter() - started:.0f} s", file=progress, flush=True)  # fmt: skip
    finally:
        for core in cores:
            core.close()
    return {
        "teacher": config.teacher,
        "scenarios": [sc.name for sc in scenarios],
        "rounds": rounds,
        "final_fit": final,
        "held_out_decisions": sum(len(o) for o in held_obs),
        "wall_s": round(time.perf_counter() - started, 1),
        "log_std": config.log_std,
    }


def _text(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


class TeacherPull:
    """A DAgger term inside PPO: after every PPO update, the followers' observations of the rollout just
    flown are labelled by the teacher and the actor takes one least-squares pass towards those labels,
    scaled by a weight that decays over training. PPO fine-tuning alone drifts away from the imitated
    behaviour before it finds a better one (the swarm-ppo-v1 card); the pull keeps the policy near the
    teacher where the reward has nothing better to say, and lets go as it decays."""

    def __init__(self, policy, config: PretrainConfig, core: SwarmEnvCore, seed: int) -> None:
        import torch

        if config.teacher not in TEACHERS:
            raise ValueError(f"unknown teacher {config.teacher!r}: choose one of {sorted(TEACHERS)}")
        self.policy, self.config = policy, config
        self.teacher = baseline_policy(core, TEACHERS[config.teacher])
        self.follower = core.obs_spec.slices()["role"].start  # role block: (follower, leader) one-hot
        self.optimizer = torch.optim.Adam(actor_parameters(policy), lr=config.learning_rate)
        self.rng = np.random.default_rng(seed)

    def weight(self, steps: int) -> float:
        cfg = self.config
        if cfg.teacher_decay_steps <= 0:
            return cfg.teacher_weight
        return cfg.teacher_weight * max(0.0, 1.0 - steps / cfg.teacher_decay_steps)

    def step(self, observations: np.ndarray, steps: int) -> float | None:
        """One weighted pass over the followers among `observations` (any leading shape); the mean action
        MSE of its batches, or None when the weight has decayed to zero or no follower was flown."""
        weight = self.weight(steps)
        obs = np.asarray(observations, dtype=np.float32).reshape(-1, observations.shape[-1])
        obs = obs[obs[:, self.follower] > 0.5]
        if weight <= 0.0 or len(obs) == 0:
            return None
        labels = self.teacher(obs)
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.learning_rate * weight
        self.policy.set_training_mode(True)
        losses = fit_action_mean(self.policy, self.optimizer, obs, labels, 1, self.config.batch_size, self.rng)
        self.policy.set_training_mode(False)
        return losses[0]


__all__ = [
    "TEACHERS",
    "PretrainConfig",
    "TeacherPull",
    "actor_parameters",
    "collect",
    "fit_action_mean",
    "freeze_all_but_critic",
    "mean_squared_error",
    "pretrain",
]
