"""`sim-bullet export`: a tiny trained policy as one ONNX file that onnxruntime runs like torch, with a
dynamic batch axis, actions in [-1, 1], the specs and training config hash in its metadata; an export
that fails the parity check is refused and leaves no file."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import yaml
from stable_baselines3 import PPO

from flightstack.policy_runtime import POLICY_FORMAT, OnnxPolicy
from flightstack.scenario import load_scenario, scenario_path
from sim_bullet import cli, export
from sim_bullet.env import SwarmEnvCore
from sim_bullet.train import load_train_config, train

QUICK_PARITY = 300  # recorded observations for the exports that do not test the parity count itself


def tiny_scenario(folder: Path, drones: int) -> str:
    data = yaml.safe_load(scenario_path("formation").read_text())
    data["swarm"]["drones"] = drones
    data["episode_s"] = 2.0
    path = folder / f"formation_{drones}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path)


def tiny_run(folder: Path, **overrides: Any) -> Path:
    """One PPO rollout (64 steps of 2 areas x 3 drones) on a 3-drone formation scenario."""
    config = {
        "name": "tiny-export",
        "curriculum": None,
        "scenario": tiny_scenario(folder, 3),
        "areas": 2,
        "total_steps": 1,
        "ppo": {"n_steps": 64, "batch_size": 128, "n_epochs": 1},
        "policy": {"net_arch": [32, 32]},
    }
    path = folder / "train.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return train(load_train_config(path, **overrides), folder / "run", progress=io.StringIO())


def env_specs(scenario: str):
    core = SwarmEnvCore(load_scenario(scenario), areas=1)
    specs = core.obs_spec, core.action_spec
    core.close()
    return specs


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The tiny run exported through the CLI with the default 10k-observation parity check."""
    folder = tmp_path_factory.mktemp("export")
    run = tiny_run(folder)
    out = folder / "policy.onnx"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = cli.main(["export", str(run / "final.zip"), "--out", str(out)])
    assert code == 0
    obs_spec, action_spec = env_specs(str(folder / "formation_3.yaml"))
    return {
        "run": run,
        "onnx": out,
        "result": json.loads(printed.getvalue()),
        "model": PPO.load(run / "final.zip", device="cpu"),
        "obs_spec": obs_spec,
        "action_spec": action_spec,
        "scenario": str(folder / "formation_3.yaml"),
    }


def session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def fresh_observations(scenario: str, model: PPO, steps: int = 20) -> np.ndarray:
    """Observations of the policy flying a seed that neither training nor the parity check used."""
    core = SwarmEnvCore(load_scenario(scenario), seed=424_242, areas=3)
    rows, obs = [], core.observe()
    for _ in range(steps):
        rows.append(obs[core.sim.active])
        obs, *_ = core.step(model.predict(obs, deterministic=True)[0])
    core.close()
    return np.concatenate(rows).astype(np.float32)


@pytest.mark.slow
def test_the_result_reports_parity_on_10k_recorded_observations(exported: dict[str, Any]) -> None:
    result = exported["result"]
    assert result["onnx"] == str(exported["onnx"])
    assert result["parity_observations"] == 10_000
    assert 0.0 <= result["parity_max_abs_diff"] <= export.TOLERANCE == 1e-5


def test_the_graph_has_a_dynamic_batch_axis_and_actions_in_range(exported: dict[str, Any]) -> None:
    sess = session(exported["onnx"])
    (inp,), (out,) = sess.get_inputs(), sess.get_outputs()
    size, dims = exported["obs_spec"].size, exported["action_spec"].dims
    assert isinstance(inp.shape[0], str) and inp.shape[1] == size
    rng = np.random.default_rng(0)
    for batch in (1, 37):
        obs = rng.uniform(-20.0, 20.0, (batch, size)).astype(np.float32)  # far outside training: saturates
        (actions,) = sess.run(None, {inp.name: obs})
        assert actions.shape == (batch, dims) and out.name == "action"
        assert np.all(np.abs(actions) <= 1.0)


def test_onnx_matches_the_torch_policys_deterministic_predict(exported: dict[str, Any]) -> None:
    model = exported["model"]
    obs = fresh_observations(exported["scenario"], model)
    wild = np.random.default_rng(1).uniform(-3.0, 3.0, (64, obs.shape[1])).astype(np.float32)
    sess = session(exported["onnx"])
    for batch in (obs, wild, obs[:1]):
        expected = model.predict(batch, deterministic=True)[0]
        (got,) = sess.run(None, {"observation": batch})
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_the_metadata_carries_format_specs_and_config_hash(exported: dict[str, Any]) -> None:
    meta = {p.key: p.value for p in onnx.load(str(exported["onnx"])).metadata_props}
    config = json.loads((exported["run"] / "config.json").read_text())
    obs_spec, action_spec = exported["obs_spec"], exported["action_spec"]
    assert meta["format"] == POLICY_FORMAT
    assert meta["training_config_hash"] == config["hash"]
    assert meta["training_config_name"] == "tiny-export"
    assert meta["observation.spec_id"] == obs_spec.spec_id and "/K2/" in obs_spec.spec_id
    assert meta["action.spec_id"] == action_spec.spec_id
    assert {k: v for k, v in meta.items() if k.startswith(("observation.", "action."))} == {
        **obs_spec.to_metadata(),
        **action_spec.to_metadata(),
    }
    policy = OnnxPolicy(exported["onnx"], obs_spec, action_spec)  # the runtime accepts it for this scenario
    assert policy(np.zeros((2, obs_spec.size))).shape == (2, action_spec.dims)


def test_a_failed_parity_check_raises_and_leaves_no_file(
    exported: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(export, "TOLERANCE", -1.0)
    out = tmp_path / "refused.onnx"
    with pytest.raises(export.ExportError, match="export refused"):
        export.export(exported["run"] / "final.zip", out, parity_observations=QUICK_PARITY)
    assert not out.exists()


def test_the_latest_checkpoint_exports_too(exported: dict[str, Any], tmp_path: Path) -> None:
    # `sim-bullet export --help`: "a run's final.zip or checkpoints/latest.zip"
    out = tmp_path / "latest.onnx"
    result = export.export(exported["run"] / "checkpoints" / "latest.zip", out, parity_observations=QUICK_PARITY)
    assert result["parity_max_abs_diff"] <= export.TOLERANCE
    assert result["metadata"]["observation.spec_id"] == exported["obs_spec"].spec_id


def test_a_run_trained_with_overrides_exports_for_the_scenario_it_trained_on(tmp_path: Path) -> None:
    # `sim-bullet train --config FILE --set scenario=...`: config.json holds the resolved config.
    four = tiny_scenario(tmp_path, 4)
    run = tiny_run(tmp_path, scenario=four)
    assert json.loads((run / "config.json").read_text())["scenario"] == four
    result = export.export(run / "final.zip", tmp_path / "four.onnx", parity_observations=QUICK_PARITY)
    assert result["metadata"]["observation.spec_id"] == env_specs(four)[0].spec_id


@pytest.mark.parametrize("encoder", ["deepset", "attention"])
def test_a_neighbour_encoder_policy_exports_with_parity(tmp_path: Path, encoder: str) -> None:
    run = tiny_run(tmp_path, policy={"encoder": encoder, "deepset_width": 8, "net_arch": [16]})
    result = export.export(run / "final.zip", tmp_path / f"{encoder}.onnx", parity_observations=QUICK_PARITY)
    assert result["parity_max_abs_diff"] <= export.TOLERANCE
    model = PPO.load(run / "final.zip", device="cpu")
    obs = fresh_observations(str(tmp_path / "formation_3.yaml"), model, steps=5)
    (got,) = session(tmp_path / f"{encoder}.onnx").run(None, {"observation": obs})
    np.testing.assert_allclose(got, model.predict(obs, deterministic=True)[0], rtol=0, atol=1e-5)


def test_a_card_is_written_from_a_saved_evaluation_and_names_the_exported_checkpoint(
    exported: dict[str, Any], tmp_path: Path
) -> None:
    from sim_bullet.model_card import write_card

    def row(value: float) -> dict:
        return {"formation_success": {"mean": value, "ci95": [value, value], "n": 3}}

    evaluation = {
        "policy": {"formation": row(0.5)},
        "baseline": {"formation": row(0.25)},
        "teacher": {"name": "chain", "results": {"formation": row(0.75)}},
        "episodes": 3,
        "seed": 7,
    }
    card = write_card(exported["run"], exported["onnx"], tmp_path / "card", evaluation=evaluation).read_text()
    steps = exported["model"].num_timesteps
    assert f"the shipped policy is `final.zip` at {steps:,} steps" in card
    assert f"| formation | {exported['onnx'].stem} | 0.50" in card and "| formation | teacher `chain` | 0.75" in card
    assert "3 episodes per row" in card
    assert json.loads((tmp_path / "card" / "evaluation.json").read_text()) == evaluation


def test_a_card_reports_the_warm_starts_held_out_error_and_final_fit(exported: dict[str, Any], tmp_path: Path) -> None:
    from sim_bullet.model_card import write_card

    run = tmp_path / "run"
    shutil.copytree(exported["run"], run)
    config = json.loads((run / "config.json").read_text())
    config["pretrain"] = {**config["pretrain"], "teacher": "chain", "critic_warmup_steps": 1000}
    (run / "config.json").write_text(json.dumps(config))
    pretrain = {
        "teacher": "chain",
        "scenarios": ["formation", "narrow_alley"],
        "rounds": [{"round": 0, "teacher_share": 1.0, "dataset": 9500, "mse": 0.0065, "held_out_mse": 0.0058}],
        "final_fit": {"epochs": 10, "mse": 0.0011, "held_out_mse": 0.0012},
        "held_out_decisions": 500,
        "wall_s": 120.0,
        "log_std": -1.4,
    }
    (run / "pretrain.json").write_text(json.dumps(pretrain))
    row = {"formation_success": {"mean": 0.5, "ci95": [0.5, 0.5], "n": 3}}
    evaluation = {"policy": {"formation": row}, "baseline": {"formation": row}, "episodes": 3, "seed": 7}
    card = write_card(run, exported["onnx"], tmp_path / "card", evaluation=evaluation).read_text()
    assert "DAgger from the `chain` teacher on formation, narrow_alley: 1 rounds, 9,500 labelled" in card
    assert "action MSE 0.0065 (held out 0.0058), then 10 cosine-decayed epochs: 0.0011 (held out 0.0012" in card
    assert "500 decisions), 2.0 min before PPO; then a critic-only warm-up of 1,000 steps" in card
