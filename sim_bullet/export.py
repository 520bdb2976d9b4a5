"""`sim-bullet export RUN/final.zip --out policy.onnx`: the trained actor as one self-contained ONNX file.

The graph is the deterministic actor (features, policy head, action mean, clipped to [-1, 1] as SB3's
`predict` does) with a dynamic batch axis. Its metadata carries the observation and action specs (id,
layout, every field), the training config hash and the policy format. The export is refused, and no file
is left, when torch and onnxruntime differ by more than `TOLERANCE` on observations recorded by flying the
policy in its training scenario.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightstack.policy_runtime import POLICY_FORMAT, OnnxPolicy

TOLERANCE = 1e-5


class ExportError(RuntimeError):
    pass


def record_observations(model, scenario, count: int, seed: int = 7) -> np.ndarray:
    """Observations met while the policy flies `scenario` (areas chosen so that ~count are gathered fast)."""
    from .env import SwarmEnvCore

    core = SwarmEnvCore(scenario, seed=seed, areas=4)
    rows = []
    obs = core.observe()
    while sum(len(r) for r in rows) < count:
        actions = model.predict(obs, deterministic=True)[0]
        rows.append(obs[core.sim.active])
        obs, *_ = core.step(actions)
    core.close()
    return np.concatenate(rows)[:count].astype(np.float32)


def run_dir_of(model_path: str | Path) -> Path:
    """The training run a model belongs to: its final.zip lies in the run directory, a checkpoint below it."""
    model_path = Path(model_path)
    return model_path.parent.parent if model_path.parent.name == "checkpoints" else model_path.parent


def export(model_path: str | Path, out_path: str | Path, *, parity_observations: int = 10_000) -> dict:
    import torch
    from stable_baselines3 import PPO

    from .train import load_train_config, training_phases

    model_path, out_path = Path(model_path), Path(out_path)
    run_dir = run_dir_of(model_path)
    config = json.loads((run_dir / "config.json").read_text())
    model = PPO.load(model_path, device="cpu")
    # the resolved config the run trained with (overrides applied), not the YAML it started from
    scenario = training_phases(load_train_config(run_dir / "config.yaml"))[0].scenario
    from .env import SwarmEnvCore

    probe = SwarmEnvCore(scenario, areas=1)
    obs_spec, action_spec = probe.obs_spec, probe.action_spec
    probe.close()
    if model.observation_space.shape != (obs_spec.size,):
        raise ExportError(f"{model_path}: the model takes {model.observation_space.shape}, the spec {obs_spec.size}")

    class Actor(torch.nn.Module):
        def __init__(self, policy) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, obs):
            features = self.policy.extract_features(obs, self.policy.pi_features_extractor)
            latent = self.policy.mlp_extractor.forward_actor(features)
            return torch.clamp(self.policy.action_net(latent), -1.0, 1.0)

    actor = Actor(model.policy).eval()
    dummy = torch.zeros((2, obs_spec.size), dtype=torch.float32)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        actor, (dummy,), str(out_path), input_names=["observation"], output_names=["action"],
        dynamic_axes={"observation": {0: "batch"}, "action": {0: "batch"}}, dynamo=False, opset_version=17,
    )  # fmt: skip
    import onnx

    graph = onnx.load(str(out_path))
    metadata = {
        "format": POLICY_FORMAT,
        "training_config_hash": config["hash"],
        "training_config_name": config["name"],
        "scenario": scenario.name,
        "training_checkpoint": model_path.name,
        "training_steps": str(model.num_timesteps),
        **obs_spec.to_metadata(),
        **action_spec.to_metadata(),
    }
    for key, value in metadata.items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(graph, str(out_path))
    # Parity on observations the policy actually meets.
    observations = record_observations(model, scenario, parity_observations)
    with torch.no_grad():
        reference = actor(torch.as_tensor(observations)).numpy()
    runtime = OnnxPolicy(out_path, obs_spec, action_spec)
    got = runtime(observations)
    worst = float(np.max(np.abs(got - reference)))
    if not worst <= TOLERANCE:
        out_path.unlink()
        raise ExportError(f"torch and onnxruntime differ by {worst:.3g} > {TOLERANCE} on {len(observations)} "
                          "recorded observations: export refused")  # fmt: skip
    return {"onnx": str(out_path), "parity_max_abs_diff": worst, "parity_observations": len(observations),
            "metadata": metadata}  # fmt: skip
