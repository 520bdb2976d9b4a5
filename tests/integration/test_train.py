"""`sim-bullet train` in its short form: a 3-drone, 2-area, 2 s-episode scenario trained for ~3k steps.

The run directory's contents (resolved config with hash, TensorBoard scalars, checkpoint, progress lines,
evaluations, a loadable final policy), resuming from the checkpoint, promotion through a tiny curriculum
whose threshold always holds, the deep-set encoder, and the config errors that name file and key.
"""

from __future__ import annotations

import io
import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from stable_baselines3 import PPO

from flightstack.config import ConfigError
from flightstack.scenario import scenario_path
from sim_bullet import cli
from sim_bullet.curriculum import load_curriculum
from sim_bullet.env import SwarmEnvCore
from sim_bullet.policy_net import DeepSetExtractor
from sim_bullet.train import config_hash, load_train_config, train, training_phases
from tests.support import REPO

N_STEPS = 64
AREAS, DRONES = 2, 3
ROLLOUT = N_STEPS * AREAS * DRONES  # agent steps per PPO rollout: 384


def tiny_scenario(folder: Path, shipped: str) -> str:
    """A copy of a shipped scenario with 3 drones and 2 s episodes."""
    data = yaml.safe_load(scenario_path(shipped).read_text())
    data["swarm"]["drones"] = DRONES
    data["episode_s"] = 2.0
    path = folder / f"{shipped}_tiny.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path)


def tiny_config(folder: Path, **entries: Any) -> dict[str, Any]:
    return {
        "name": "tiny",
        "seed": 3,
        "curriculum": None,
        "scenario": tiny_scenario(folder, "formation"),
        "areas": AREAS,
        "total_steps": 3000,
        "eval": {"every_steps": 1000, "episodes": 2},
        "checkpoint_every_steps": 1000,
        "ppo": {"n_steps": N_STEPS, "batch_size": 128, "n_epochs": 2},
        "policy": {"net_arch": [32, 32]},
        **entries,
    }


def write_yaml(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def read_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def scalar_tags(run_dir: Path) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags: set[str] = set()
    for events in (run_dir / "tb").rglob("events.out.tfevents.*"):
        accumulator = EventAccumulator(str(events))
        accumulator.Reload()
        tags |= set(accumulator.Tags()["scalars"])
    return tags


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("train")
    config = load_train_config(write_yaml(folder / "train.yaml", tiny_config(folder)))
    progress = io.StringIO()
    run_dir = train(config, folder / "run", progress=progress)
    return {"folder": folder, "config": config, "run": run_dir, "progress": progress.getvalue()}


# -- one short run ----------------------------------------------------------------------------------------
def test_the_run_directory_holds_config_checkpoint_and_final_policy(trained: dict[str, Any]) -> None:
    run, config = trained["run"], trained["config"]
    assert run == trained["folder"] / "run"
    saved = json.loads((run / "config.json").read_text())
    assert saved["hash"] == config_hash(config) and len(saved["hash"]) == 16
    summary = {k: v for k, v in asdict(config).items() if k != "raw"}
    assert {k: v for k, v in saved.items() if k != "hash"} == json.loads(json.dumps(summary))
    # config.yaml is the resolved mapping that --resume and export read back
    assert config_hash(load_train_config(run / "config.yaml")) == config_hash(config)
    for name in ("latest.zip", "vecnormalize.pkl", "state.json"):
        assert (run / "checkpoints" / name).stat().st_size > 0
    best = json.loads((run / "checkpoints" / "state.json").read_text())["best"]
    assert best, "the run evaluated, so a best policy must have been kept"
    for phase, entry in best.items():  # the best evaluation of each phase is kept as its own policy
        assert (run / "checkpoints" / f"best-{phase}.zip").stat().st_size > 0
        assert entry["steps"] > 0 and "formation_success" in entry["metrics"]
    state = json.loads((run / "checkpoints" / "state.json").read_text())
    assert state["phase"] == 0 and state["promotions"] == []
    assert config.total_steps <= state["steps"] < config.total_steps + ROLLOUT
    assert state["wall_s"] > 0
    model = PPO.load(run / "final.zip", device="cpu")
    assert model.num_timesteps == state["steps"]
    core = SwarmEnvCore(training_phases(config)[0].scenario, areas=1)
    assert model.observation_space.shape == (core.obs_spec.size,)
    assert core.obs_spec.neighbour_slots == DRONES - 1
    core.close()
    obs = np.zeros((5, model.observation_space.shape[0]), dtype=np.float32)
    actions = model.predict(obs, deterministic=True)[0]
    assert actions.shape == (5, 2) and np.all(np.abs(actions) <= 1.0)


def test_progress_lines_and_evaluations_are_written(trained: dict[str, Any]) -> None:
    run = trained["run"]
    lines = read_lines(run / "progress.jsonl")
    assert len(lines) >= 10
    steps = [line["steps"] for line in lines]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert steps[-1] >= 0.9 * trained["config"].total_steps
    assert all(line["steps_per_s"] > 0 and line["wall_s"] >= 0 for line in lines)
    assert "[train tiny]" in trained["progress"] and "steps/s" in trained["progress"]
    evals = read_lines(run / "evals.jsonl")
    assert [e["steps"] // 1000 for e in evals] == [1, 2, 3]  # every eval.every_steps
    for entry in evals:
        assert {"formation_success", "drones_lost_fraction", "intra_swarm_collisions"} <= set(entry["metrics"])


def test_tensorboard_has_sb3_reward_and_metric_scalars(trained: dict[str, Any]) -> None:
    tags = scalar_tags(trained["run"])
    assert {"rollout/ep_rew_mean", "train/learning_rate", "curriculum/phase"} <= tags
    assert {"reward/total", "reward/swarmation", "metrics/formation_success", "eval/drones_lost_fraction"} <= tags


def test_the_same_seed_trains_the_same_policy(tmp_path: Path) -> None:
    config = load_train_config(write_yaml(tmp_path / "train.yaml", tiny_config(tmp_path)), total_steps=1)
    weights = []
    for name in ("a", "b"):
        run = train(config, tmp_path / name, progress=io.StringIO())
        weights.append(PPO.load(run / "final.zip", device="cpu").policy.state_dict())
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


# -- resume -----------------------------------------------------------------------------------------------
def test_resume_continues_from_the_checkpoint(
    trained: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    shutil.copytree(trained["run"], run)
    config_text = (run / "config.json").read_text()
    before = json.loads((run / "checkpoints" / "state.json").read_text())
    first_timesteps = PPO.load(run / "final.zip", device="cpu").num_timesteps
    progress_lines = len(read_lines(run / "progress.jsonl"))

    assert cli.main(["train", "--resume", str(run), "--set", "total_steps=4500"]) == 0
    assert f"policy: {run / 'final.zip'}" in capsys.readouterr().out

    after = json.loads((run / "checkpoints" / "state.json").read_text())
    assert 4500 <= after["steps"] < 4500 + ROLLOUT and after["steps"] > before["steps"]
    assert after["wall_s"] > before["wall_s"]
    model = PPO.load(run / "final.zip", device="cpu")
    assert model.num_timesteps == after["steps"] > first_timesteps
    assert PPO.load(run / "checkpoints" / "latest.zip", device="cpu").num_timesteps == after["steps"]
    assert (run / "config.json").read_text() == config_text
    lines = read_lines(run / "progress.jsonl")
    assert len(lines) > progress_lines
    assert all(line["steps"] > before["steps"] for line in lines[progress_lines:])
    assert read_lines(run / "evals.jsonl")[-1]["steps"] > before["steps"]


# -- curriculum promotion ---------------------------------------------------------------------------------
def tiny_curriculum(folder: Path) -> Path:
    """Two tiny phases (formation, waypoints) whose threshold always holds (drones_lost_fraction <= 1)."""
    curriculum = {
        "name": "tiny",
        "phases": [
            {
                "name": name,
                "scenario": tiny_scenario(folder, name),
                "min_steps": 0,
                "promote_when": {"drones_lost_fraction": 1.0},
            }
            for name in ("formation", "waypoints")
        ],
    }
    return write_yaml(folder / "curriculum.yaml", curriculum)


def promotion_config(folder: Path, every_steps: int, total_steps: int) -> Path:
    """A run through the tiny curriculum that evaluates every `every_steps`."""
    return write_yaml(
        folder / "train.yaml",
        tiny_config(
            folder,
            curriculum=str(tiny_curriculum(folder)),
            scenario=None,
            total_steps=total_steps,
            eval={"every_steps": every_steps, "episodes": 2},
        ),
    )


def check_promoted(run: Path, every_steps: int) -> None:
    state = json.loads((run / "checkpoints" / "state.json").read_text())
    assert state["phase"] == 1
    assert len(state["promotions"]) == 1
    promotion = state["promotions"][0]
    assert promotion["phase"] == "formation"
    assert every_steps <= promotion["steps"] < every_steps + AREAS * DRONES
    assert promotion["metrics"]["drones_lost_fraction"] <= 1.0
    evals = read_lines(run / "evals.jsonl")
    assert evals[0]["phase"] == "formation" and all(e["phase"] == "waypoints" for e in evals[1:])
    assert all(line["phase"] == "waypoints" for line in read_lines(run / "progress.jsonl")[-2:])


def test_promotion_at_a_rollout_boundary_is_recorded(tmp_path: Path) -> None:
    config = load_train_config(promotion_config(tmp_path, every_steps=ROLLOUT, total_steps=3 * ROLLOUT))
    progress = io.StringIO()
    run = train(config, tmp_path / "run", progress=progress)
    check_promoted(run, ROLLOUT)
    assert "promoted past formation" in progress.getvalue()
    more = load_train_config(promotion_config(tmp_path, every_steps=ROLLOUT, total_steps=5 * ROLLOUT))
    train(more, run, resume=True, progress=io.StringIO())  # resumes in the second phase
    check_promoted(run, ROLLOUT)
    assert json.loads((run / "checkpoints" / "state.json").read_text())["steps"] >= 5 * ROLLOUT


def test_promotion_in_the_middle_of_a_rollout_keeps_training(tmp_path: Path) -> None:
    # The evaluation falls wherever the step count crosses eval.every_steps, usually inside a rollout (the
    # shipped config: 1,000,000 is no multiple of 256 x 48 slots). SB3's collect_rollouts goes on stepping
    # the env it was handed, which _switch_phase has just closed.
    every_steps = ROLLOUT + 5 * AREAS * DRONES
    config = load_train_config(promotion_config(tmp_path, every_steps=every_steps, total_steps=3 * ROLLOUT))
    run = train(config, tmp_path / "run", progress=io.StringIO())
    check_promoted(run, every_steps)


def test_the_shipped_config_walks_the_default_curriculum() -> None:
    path = REPO / "sim_bullet" / "configs" / "ppo_curriculum.yaml"
    config = load_train_config(path)
    assert config.curriculum == "default" and config.scenario is None
    names = [p.name for p in training_phases(config)]
    assert names == [p.name for p in load_curriculum("default").phases]
    assert names[:2] == ["formation", "waypoints"]
    subset = load_train_config(path, phases=["waypoints", "formation"])
    assert [p.name for p in training_phases(subset)] == ["formation", "waypoints"]  # the curriculum's order


# -- the deep-set encoder ---------------------------------------------------------------------------------
def test_the_deepset_encoder_trains(tmp_path: Path) -> None:
    config = load_train_config(
        write_yaml(
            tmp_path / "train.yaml",
            tiny_config(tmp_path, total_steps=2 * ROLLOUT, policy={"encoder": "deepset", "deepset_width": 8}),
        )
    )
    run = train(config, tmp_path / "run", progress=io.StringIO())
    model = PPO.load(run / "final.zip", device="cpu")
    extractor = model.policy.features_extractor
    assert isinstance(extractor, DeepSetExtractor)
    assert model.num_timesteps >= 2 * ROLLOUT
    obs = np.zeros((3, model.observation_space.shape[0]), dtype=np.float32)
    assert model.predict(obs, deterministic=True)[0].shape == (3, 2)
    assert json.loads((run / "config.json").read_text())["policy"]["encoder"] == "deepset"


# -- config errors ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"learning_rate": 0.001}, "learning_rate"),  # belongs under ppo
        ({"ppo": {"n_step": 64}}, "ppo.n_step"),
        ({"eval": {"every_steps": 10, "episode": 2}}, "eval.episode"),
        ({"areas": "two"}, "areas"),
        ({"areas": 0}, "areas"),
        ({"total_steps": 1.5}, "total_steps"),
        ({"normalize_reward": "yes"}, "normalize_reward"),
        ({"ppo": {"gamma": 1.5}}, "ppo.gamma"),
        ({"ppo": {"learning_rate": 0}}, "ppo.learning_rate"),
        ({"eval": {"every_steps": 0}}, "eval.every_steps"),
        ({"curriculum": "default"}, "scenario"),  # both a curriculum and a scenario
        ({"scenario": None}, "scenario"),  # neither
        ({"phases": "formation"}, "phases"),
        ({"policy": {"encoder": "transformer"}}, "policy.encoder"),
        ({"policy": {"net_arch": []}}, "policy.net_arch"),
        ({"policy": {"net_arch": [64, 0]}}, "policy.net_arch"),
        ({"policy": {"encoder": "deepset", "deepset_width": 2}}, "policy.deepset_width"),
    ],
)
def test_a_bad_config_names_the_file_and_key(tmp_path: Path, change: dict[str, Any], key: str) -> None:
    path = write_yaml(tmp_path / "bad.yaml", {**tiny_config(tmp_path), **change})
    with pytest.raises(ConfigError) as caught:
        load_train_config(path)
    assert caught.value.source == str(path)
    assert caught.value.key == key


def test_a_bad_override_names_the_file_and_key(tmp_path: Path) -> None:
    path = write_yaml(tmp_path / "train.yaml", tiny_config(tmp_path))
    with pytest.raises(ConfigError) as caught:
        load_train_config(path, areas=-1)
    assert (caught.value.source, caught.value.key) == (str(path), "areas")
    assert load_train_config(path, areas=4).areas == 4


def test_an_unknown_phase_names_the_file_and_key(tmp_path: Path) -> None:
    data = tiny_config(tmp_path, curriculum="default", scenario=None, phases=["formation", "formaton"])
    path = write_yaml(tmp_path / "train.yaml", data)
    with pytest.raises(ConfigError, match="formaton") as caught:
        training_phases(load_train_config(path))
    assert (caught.value.source, caught.value.key) == (str(path), "phases")


def test_the_config_hash_ignores_the_file_but_not_the_settings(tmp_path: Path) -> None:
    data = tiny_config(tmp_path)
    first = load_train_config(write_yaml(tmp_path / "a.yaml", data))
    moved = load_train_config(write_yaml(tmp_path / "b.yaml", data))
    changed = load_train_config(write_yaml(tmp_path / "c.yaml", {**data, "seed": 4}))
    assert config_hash(first) == config_hash(moved) != config_hash(changed)


def test_a_mixed_run_trains_and_evaluates_every_scenario_at_once(tmp_path: Path) -> None:
    # The tiny curriculum: its 2 s episodes, not the shipped phases' 30 s and 40 s ones, are what each evaluation flies
    data = tiny_config(tmp_path, curriculum=str(tiny_curriculum(tmp_path)), scenario=None,
                       phases=["formation", "waypoints"], mixed=True, areas=1, total_steps=600,
                       eval={"every_steps": 300, "episodes": 1})  # fmt: skip
    run = train(load_train_config(write_yaml(tmp_path / "train.yaml", data)), tmp_path / "run", progress=io.StringIO())
    evals = read_lines(run / "evals.jsonl")
    assert evals and all(e["phase"] == "mixed" for e in evals)
    assert set(evals[0]["metrics"]) == {"formation", "waypoints"}
    assert "mission_completed" in evals[0]["metrics"]["waypoints"]
    state = json.loads((run / "checkpoints" / "state.json").read_text())
    assert state["phase"] == 0 and not state["promotions"]
    assert set(state["best"]["mixed"]["metrics"]["per_scenario"]) == {"formation", "waypoints"}
    assert (run / "checkpoints" / "best-mixed.zip").exists()
    progress = read_lines(run / "progress.jsonl")
    assert progress[-1]["phase"] == "mixed"


def test_sigterm_ends_a_run_with_its_final_policy_saved(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    data = tiny_config(tmp_path, total_steps=10_000_000, eval={"every_steps": 10_000_000, "episodes": 1})
    config = write_yaml(tmp_path / "train.yaml", data)
    run = tmp_path / "run"
    command = [sys.executable, "-m", "sim_bullet.cli", "train", "--config", str(config), "--out", str(run)]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300  # imports and environments take minutes on a loaded machine
    while not (run / "progress.jsonl").exists() and time.monotonic() < deadline:  # PPO is stepping
        time.sleep(0.2)
    assert (run / "progress.jsonl").exists(), "PPO never started within 300 s"
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr
    assert PPO.load(run / "final.zip", device="cpu").num_timesteps > 0
    assert json.loads((run / "checkpoints" / "state.json").read_text())["steps"] > 0
