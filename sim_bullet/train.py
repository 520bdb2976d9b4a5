"""`sim-bullet train --config FILE`: PPO (Stable-Baselines3) with one network shared by every drone.

The run walks the curriculum's phases (or one scenario): every drone of every training area is a slot of
one `SwarmVecEnv`; rewards are normalised by a running return estimate (VecNormalize); every
`eval.every_steps` the current policy flies evaluation episodes of the phase's scenario and the phase is
left once the curriculum's thresholds hold. A run directory under `runs/` holds the resolved config,
TensorBoard logs (SB3's rollout/train scalars plus every reward component and the episode metrics),
checkpoints (`checkpoints/latest.zip` with its reward normaliser and `state.json`) and `progress.jsonl`;
`--resume RUN_DIR` continues from the latest checkpoint.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from flightstack.config import ConfigError, Section, apply_overrides, load_yaml_mapping
from flightstack.scenario import load_scenario

from .curriculum import Phase, load_curriculum
from .eval import run_episodes, summarise
from .imitation import TEACHERS, PretrainConfig, TeacherPull, freeze_all_but_critic, pretrain


@dataclass(frozen=True)
class PPOConfig:
    n_steps: int = 256
    batch_size: int = 4096
    n_epochs: int = 5
    learning_rate: float = 3e-4
    linear_lr: bool = True  # decay the learning rate linearly to zero over total_steps (as the Unity project's run)
    gamma: float = 0.99
    gae_lambda: float = 0.9
    ent_coef: float = 0.005
    clip_range: float = 0.2
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5


@dataclass(frozen=True)
class PolicyConfig:
    encoder: str = "mlp"  # "mlp" on the flat observation, or a permutation-invariant neighbour encoder:
    # "deepset" (slots alone, mean and max pooled) or "attention" (slots with the drone's context, + softmax heads)
    net_arch: tuple[int, ...] = (128, 128)
    deepset_width: int = 64


@dataclass(frozen=True)
class TrainConfig:
    name: str
    seed: int = 1
    curriculum: str | None = "default"
    scenario: str | None = None  # instead of a curriculum: one scenario
    phases: tuple[str, ...] = ()  # a subset of the curriculum's phases, in its order
    mixed: bool = False  # train every phase's scenario at once (areas of each) instead of one after another
    areas: int = 8
    total_steps: int = 20_000_000
    max_wall_s: float = 3600.0
    normalize_reward: bool = True
    eval_every_steps: int = 500_000
    eval_episodes: int = 16
    checkpoint_every_steps: int = 1_000_000
    ppo: PPOConfig = field(default_factory=PPOConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    source: str = ""
    raw: dict = field(default_factory=dict, compare=False)  # the resolved YAML mapping, overrides applied


def load_train_config(path: str | Path, **overrides) -> TrainConfig:
    """Read and validate a training config; overrides use dotted keys (`ppo.n_steps=64`)."""
    path = Path(path)
    raw = apply_overrides(load_yaml_mapping(path), overrides, path)
    top = Section(copy.deepcopy(raw), path)
    ppo_s = top.section("ppo", {})
    ppo = PPOConfig(
        n_steps=ppo_s.number("n_steps", 256, lo=8, integer=True),
        batch_size=ppo_s.number("batch_size", 4096, lo=8, integer=True),
        n_epochs=ppo_s.number("n_epochs", 5, lo=1, integer=True),
        learning_rate=ppo_s.number("learning_rate", 3e-4, lo=0, lo_open=True),
        linear_lr=ppo_s.boolean("linear_lr", True),
        gamma=ppo_s.number("gamma", 0.99, lo=0, hi=1),
        gae_lambda=ppo_s.number("gae_lambda", 0.9, lo=0, hi=1),
        ent_coef=ppo_s.number("ent_coef", 0.005, lo=0),
        clip_range=ppo_s.number("clip_range", 0.2, lo=0, lo_open=True),
        vf_coef=ppo_s.number("vf_coef", 0.5, lo=0),
        max_grad_norm=ppo_s.number("max_grad_norm", 0.5, lo=0, lo_open=True),
    )
    ppo_s.finish()
    pol_s = top.section("policy", {})
    arch = pol_s.raw("net_arch", [128, 128])
    if not isinstance(arch, list) or not arch or not all(isinstance(w, int) and w > 0 for w in arch):
        raise pol_s.error("net_arch", f"must be a list of positive layer widths, got {arch!r}")
    policy = PolicyConfig(
        encoder=pol_s.string("encoder", "mlp", choices=("mlp", "deepset", "attention")),
        net_arch=tuple(arch),
        deepset_width=pol_s.number("deepset_width", 64, lo=4, integer=True),
    )
    pol_s.finish()
    pre_s = top.section("pretrain", {})
    pre = PretrainConfig(
        teacher=pre_s.string("teacher", "none", choices=("none", *TEACHERS)),
        rounds=pre_s.number("rounds", 4, lo=1, hi=20, integer=True),
        steps_per_round=pre_s.number("steps_per_round", 50_000, lo=100, integer=True),
        epochs=pre_s.number("epochs", 6, lo=1, integer=True),
        final_epochs=pre_s.number("final_epochs", 0, lo=0, integer=True),
        holdout=pre_s.number("holdout", 0.05, lo=0, hi=0.5),
        batch_size=pre_s.number("batch_size", 2048, lo=8, integer=True),
        learning_rate=pre_s.number("learning_rate", 1e-3, lo=0, lo_open=True),
        log_std=pre_s.number("log_std", -1.2, lo=-5, hi=1),
        critic_warmup_steps=pre_s.number("critic_warmup_steps", 0, lo=0, integer=True),
        teacher_weight=pre_s.number("teacher_weight", 0.0, lo=0, hi=1),
        teacher_decay_steps=pre_s.number("teacher_decay_steps", 0, lo=0, integer=True),
    )
    pre_s.finish()
    if pre.teacher == "none":
        pre = PretrainConfig(**{**asdict(pre), "teacher": None})
    curriculum = top.raw("curriculum", "default")
    scenario = top.raw("scenario", None)
    if (curriculum is None) == (scenario is None):
        raise top.error("scenario", "give exactly one of curriculum and scenario")
    phases = top.raw("phases", [])
    if not isinstance(phases, list) or not all(isinstance(p, str) for p in phases):
        raise top.error("phases", f"must be a list of phase names, got {phases!r}")
    eval_s = top.section("eval", {})
    config = TrainConfig(
        name=top.string("name"),
        seed=top.number("seed", 1, lo=0, integer=True),
        curriculum=curriculum,
        scenario=scenario,
        phases=tuple(phases),
        mixed=top.boolean("mixed", False),
        areas=top.number("areas", 8, lo=1, hi=512, integer=True),
        total_steps=top.number("total_steps", 20_000_000, lo=1, integer=True),
        max_wall_s=top.number("max_wall_s", 3600.0, lo=1),
        normalize_reward=top.boolean("normalize_reward", True),
        eval_every_steps=eval_s.number("every_steps", 500_000, lo=1, integer=True),
        eval_episodes=eval_s.number("episodes", 16, lo=1, integer=True),
        checkpoint_every_steps=top.number("checkpoint_every_steps", 1_000_000, lo=1, integer=True),
        ppo=ppo,
        policy=policy,
        pretrain=pre,
        source=str(path),
        raw=raw,
    )
    eval_s.finish()
    top.finish()
    return config


def training_phases(config: TrainConfig) -> list[Phase]:
    if config.scenario is not None:
        scenario = load_scenario(config.scenario)
        return [Phase(scenario.name, scenario, 0, {})]  # the scenario's own name, never its path
    phases = list(load_curriculum(config.curriculum).phases)
    if config.phases:
        known = [p.name for p in phases]
        unknown = [name for name in config.phases if name not in known]
        if unknown:
            raise ConfigError(config.source, "phases", f"unknown phases {unknown} (curriculum has {known})")
        phases = [p for p in phases if p.name in config.phases]
    return phases


def config_hash(config: TrainConfig) -> str:
    import hashlib

    data = json.dumps({k: v for k, v in asdict(config).items() if k not in ("source", "raw")}, sort_keys=True)
    return hashlib.sha256(data.encode()).hexdigest()[:16]


def phase_env(config: TrainConfig, phases: list[Phase], index: int):
    """The phase's SwarmVecEnv (seeded per phase; mixed: every phase's, side by side) and its reward
    normaliser wrapped around it."""
    from stable_baselines3.common.vec_env import VecNormalize

    from .vec_env import MixedVecEnv, SwarmVecEnv

    if config.mixed:
        parts = [SwarmVecEnv(p.scenario, seed=config.seed + 1000 * i, areas=config.areas) for i, p in enumerate(phases)]
        env = MixedVecEnv(parts)
    else:
        env = SwarmVecEnv(phases[index].scenario, seed=config.seed + 1000 * index, areas=config.areas)
    return env, VecNormalize(env, norm_obs=False, norm_reward=config.normalize_reward, gamma=config.ppo.gamma)


def train(config: TrainConfig, run_dir: Path | None = None, resume: bool = False, progress=None) -> Path:
    """Train; returns the run directory (its `final.zip` is the policy)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from .policy_net import policy_kwargs

    torch.set_num_threads(1)  # the simulator uses the other core's time; small MLPs do not gain from threads
    progress = progress or sys.stderr
    phases = training_phases(config)
    run_dir = run_dir or Path("runs") / f"train-{config.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    checkpoints = run_dir / "checkpoints"
    checkpoints.mkdir(parents=True, exist_ok=True)
    state = {"phase": 0, "steps": 0, "wall_s": 0.0, "promotions": []}
    if resume and (checkpoints / "state.json").exists():
        state = json.loads((checkpoints / "state.json").read_text())
    else:
        # config.yaml is what --resume and export read back; config.json records the hash and source.
        (run_dir / "config.yaml").write_text(yaml.safe_dump(config.raw, sort_keys=False))
        summary = {k: v for k, v in asdict(config).items() if k != "raw"}
        (run_dir / "config.json").write_text(json.dumps({**summary, "hash": config_hash(config)}, indent=2))

    env, venv = phase_env(config, phases, state["phase"])
    spec = env.core.obs_spec
    lr = config.ppo.learning_rate
    schedule = (lambda remaining: lr * remaining) if config.ppo.linear_lr else lr
    if resume and (checkpoints / "latest.zip").exists():
        venv = VecNormalize.load(str(checkpoints / "vecnormalize.pkl"), env)
        model = PPO.load(checkpoints / "latest.zip", env=venv, device="cpu")
    else:
        p = config.ppo
        model = PPO(
            "MlpPolicy", venv, n_steps=p.n_steps, batch_size=p.batch_size, n_epochs=p.n_epochs,
            learning_rate=schedule, gamma=p.gamma, gae_lambda=p.gae_lambda, ent_coef=p.ent_coef,
            clip_range=p.clip_range, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm, seed=config.seed,
            policy_kwargs=policy_kwargs(config.policy, spec), tensorboard_log=str(run_dir / "tb"), device="cpu",
            verbose=0,
        )  # fmt: skip
        if config.pretrain.teacher is not None:
            scenarios = [phase.scenario for phase in phases]
            summary = pretrain(model.policy, config.pretrain, scenarios, config.areas, config.seed, progress)
            (run_dir / "pretrain.json").write_text(json.dumps(summary, indent=2))
            model.save(checkpoints / "pretrained.zip")
    callback = _TrainingCallback(config, phases, state, run_dir, env, venv, spec, progress)
    with _stop_on_signals() as stop:
        callback.stop = stop
        try:
            model.learn(
                config.total_steps - state["steps"], callback=callback, reset_num_timesteps=not resume,
                tb_log_name="ppo",
            )  # fmt: skip
        finally:
            callback.save(model, final=True)
            callback.venv.close()
    if stop.is_set():
        raise KeyboardInterrupt  # asked to stop: the run is saved; the command line's interrupted path
    return run_dir


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """While PPO learns, SIGINT and SIGTERM only ask it to stop (the callback ends `learn` at the next step):
    an exception raised wherever the signal lands (inside numba loading a compiled function, in a torch
    call) could leave the run unsaved or crash the interpreter. Only from the main thread, where signal
    handlers live; the previous handlers come back afterwards."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    numbers = (signal.SIGINT, signal.SIGTERM)
    previous = {number: signal.signal(number, lambda *_: stop.set()) for number in numbers}
    try:
        yield stop
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def _score(means: dict[str, float]) -> float:
    """One number to rank evaluations of a phase: formation and passage count, collisions and losses cost."""
    gains = means.get("formation_success", 0.0) + means.get("alley_passage_fraction", 0.0)
    gains += means.get("mission_completed", 0.0)
    return gains - means.get("intra_swarm_collisions", 0.0) - means.get("drones_lost_fraction", 0.0)


def _make_callback_class():
    from stable_baselines3.common.callbacks import BaseCallback

    class TrainingCallback(BaseCallback):
        def __init__(self, config, phases, state, run_dir, env, venv, spec, progress):
            super().__init__()
            self.config, self.phases, self.state, self.run_dir = config, phases, state, run_dir
            self.env, self.venv, self.spec, self.progress = env, venv, spec, progress
            self.started = time.perf_counter() - state["wall_s"]
            self.next_eval = state["steps"] + config.eval_every_steps
            self.next_checkpoint = state["steps"] + config.checkpoint_every_steps
            self.next_line = state["steps"]
            self.component_sums: dict[str, float] = {}
            self.component_count = 0
            self.pending_switch = False
            self.critic_warmup = state["steps"] < config.pretrain.critic_warmup_steps
            self.pull = None
            self.flown: np.ndarray | None = None  # the last rollout's observations, for the teacher's pull
            self.stop: threading.Event | None = None  # set by SIGINT or SIGTERM (`_stop_on_signals`)

        def _on_training_start(self) -> None:
            pre = self.config.pretrain
            if pre.teacher is not None and pre.teacher_weight > 0:
                self.pull = TeacherPull(self.model.policy, pre, self.env.core, self.config.seed)
            if self.critic_warmup:
                freeze_all_but_critic(self.model.policy, True)
                steps = self.config.pretrain.critic_warmup_steps
                print(f"[train {self.config.name}] critic warm-up: only the value function trains for {steps:,} steps",
                      file=self.progress, flush=True)  # fmt: skip

        def _on_step(self) -> bool:
            steps = self.state["steps"] = self.num_timesteps  # continues across --resume
            if self.stop is not None and self.stop.is_set():
                return False
            for name, values in self.env.last_reward_components.items():
                self.component_sums[name] = self.component_sums.get(name, 0.0) + float(values.mean())
            self.component_count += 1
            wall = time.perf_counter() - self.started
            self.state["wall_s"] = wall
            if steps >= self.next_line:
                self._report(steps, wall)
                self.next_line = steps + min(100_000, max(self.config.total_steps // 20, 1))
            if steps >= self.next_eval:
                self.next_eval = steps + self.config.eval_every_steps
                if self._evaluate_and_maybe_promote(steps):
                    return False
            if steps >= self.next_checkpoint:
                self.next_checkpoint = steps + self.config.checkpoint_every_steps
                self.save(self.model)
            return wall < self.config.max_wall_s

        def _report(self, steps: int, wall: float) -> None:
            rate = steps / max(wall, 1e-9)
            remaining = (self.config.total_steps - steps) / max(rate, 1e-9)
            finished = self.env.finished_episode_metrics[-64:]
            line = {
                "steps": steps, "wall_s": round(wall, 1), "steps_per_s": round(rate),
                "phase": "mixed" if self.config.mixed else self.phases[self.state["phase"]].name,
            }  # fmt: skip
            for name in ("formation_success", "intra_swarm_collisions", "followers_in_good_region_fraction"):
                values = [m[name] for m in finished if m.get(name) is not None]
                if values:
                    line[name] = round(float(np.mean(values)), 3)
                    self.logger.record(f"metrics/{name}", float(np.mean(values)))
            for name, total in self.component_sums.items():
                self.logger.record(f"reward/{name}", total / max(self.component_count, 1))
            self.component_sums, self.component_count = {}, 0
            self.logger.record("curriculum/phase", self.state["phase"])
            print(f"[train {self.config.name}] {steps:,} steps, {rate:,.0f} steps/s, ETA {remaining / 60:.0f} min, "
                  f"phase {line['phase']}, " + ", ".join(f"{k} {v}" for k, v in line.items() if k in
                  ("formation_success", "intra_swarm_collisions", "followers_in_good_region_fraction")),
                  file=self.progress, flush=True)  # fmt: skip
            with (self.run_dir / "progress.jsonl").open("a") as out:
                out.write(json.dumps(line) + "\n")

        def _evaluate(self, phase: Phase, steps: int, tag: str) -> dict[str, float]:
            model = self.model

            def factory(core):
                return lambda obs: model.predict(obs, deterministic=True)[0]

            episodes = run_episodes(phase.scenario, factory, self.config.eval_episodes, seed=10_000 + steps % 997,
                                    batch=self.config.eval_episodes, progress=io.StringIO())  # fmt: skip
            means = {name: s["mean"] for name, s in summarise(episodes).items()}
            for name in ("formation_success", "intra_swarm_collisions", "followers_in_good_region_fraction",
                         "alley_passage_fraction", "mission_completed", "drones_lost_fraction"):  # fmt: skip
                if name in means:
                    self.logger.record(f"{tag}/{name}", means[name])
            return means

        def _evaluate_mixed(self, steps: int) -> None:
            """Every scenario of the mixture; the best checkpoint is the best summed score."""
            per_scenario = {p.name: self._evaluate(p, steps, f"eval/{p.name}") for p in self.phases}
            with (self.run_dir / "evals.jsonl").open("a") as out:
                entry = {"steps": steps, "wall_s": round(self.state["wall_s"], 1), "phase": "mixed"}
                out.write(json.dumps({**entry, "metrics": per_scenario}) + "\n")
            score = sum(_score(means) for means in per_scenario.values())
            best = self.state.setdefault("best", {})
            if score > best.get("mixed", {}).get("score", -np.inf):
                formation = np.mean([m.get("formation_success", 0.0) for m in per_scenario.values()])
                metrics = {"formation_success": float(formation), "per_scenario": per_scenario}
                best["mixed"] = {"score": score, "steps": steps, "metrics": metrics}
                self.model.save(self.run_dir / "checkpoints" / "best-mixed.zip")

        def _evaluate_and_maybe_promote(self, steps: int) -> bool:
            if self.config.mixed:
                self._evaluate_mixed(steps)
                return False
            phase = self.phases[self.state["phase"]]
            means = self._evaluate(phase, steps, "eval")
            with (self.run_dir / "evals.jsonl").open("a") as out:
                out.write(
                    json.dumps(
                        {
                            "steps": steps,
                            "wall_s": round(self.state["wall_s"], 1),
                            "phase": phase.name,
                            "metrics": means,
                        }
                    )
                    + "\n"
                )
            # Keep the best policy of each phase: PPO's last iterate is not always its best.
            score = _score(means)
            best = self.state.setdefault("best", {})
            if score > best.get(phase.name, {}).get("score", -np.inf):
                best[phase.name] = {"score": score, "steps": steps, "metrics": means}
                self.model.save(self.run_dir / "checkpoints" / f"best-{phase.name}.zip")
            promote = phase.promote_when and phase.promoted(means) and steps >= phase.min_steps
            if promote and self.state["phase"] + 1 < len(self.phases):
                self.state["promotions"].append({"phase": phase.name, "steps": steps, "metrics": means})
                self.pending_switch = True  # at the end of this rollout: SB3 is still stepping the old env
            return False

        def _on_rollout_start(self) -> None:
            """After each PPO update (and before the next rollout): the teacher's pull, if configured."""
            if self.pull is None or self.flown is None or self.critic_warmup:
                return
            mse = self.pull.step(self.flown, self.num_timesteps)
            self.flown = None
            if mse is not None:
                self.logger.record("train/teacher_mse", mse)
                self.logger.record("train/teacher_weight", self.pull.weight(self.num_timesteps))

        def _on_rollout_end(self) -> None:
            if self.pull is not None:
                self.flown = self.model.rollout_buffer.observations.copy()
            if self.critic_warmup and self.num_timesteps >= self.config.pretrain.critic_warmup_steps:
                self.critic_warmup = False
                freeze_all_but_critic(self.model.policy, False)
                print(f"[train {self.config.name}] critic warm-up over at {self.num_timesteps:,} steps: "
                      "the whole policy trains", file=self.progress, flush=True)  # fmt: skip
                self._evaluate_and_maybe_promote(self.num_timesteps)  # the imitated policy is a candidate too
            if self.pending_switch:
                self.pending_switch = False
                name = self.phases[self.state["phase"]].name
                self.state["phase"] += 1
                print(f"[train {self.config.name}] promoted past {name} at {self.num_timesteps:,} steps",
                      file=self.progress, flush=True)  # fmt: skip
                self._switch_phase()

        def _switch_phase(self) -> None:
            index = self.state["phase"]
            env, venv = phase_env(self.config, self.phases, index)
            if env.core.obs_spec.spec_id != self.spec.spec_id:
                name = self.phases[index].name
                raise ConfigError(self.config.source, "phases", f"phase {name} changes the observation spec")
            venv.ret_rms = self.venv.ret_rms
            self.model.set_env(venv)
            # The next rollout starts from the new phase's first observations.
            self.model._last_obs = venv.reset()
            self.model._last_episode_starts = np.ones(venv.num_envs, dtype=bool)
            self.venv.close()
            self.env, self.venv = env, venv

        def save(self, model, final: bool = False) -> None:
            checkpoints = self.run_dir / "checkpoints"
            model.save(checkpoints / "latest.zip")
            self.venv.save(str(checkpoints / "vecnormalize.pkl"))
            (checkpoints / "state.json").write_text(json.dumps(self.state, indent=2))
            if final:
                model.save(self.run_dir / "final.zip")

    return TrainingCallback


def _TrainingCallback(*args):
    return _make_callback_class()(*args)
