"""The model cards' experiments: training runs on one budget per arm, and an imitation comparison:

- areas:   the design's claim that several training areas converge faster (docs/reward-design.md, Training
           areas), 1 training area against 8 (success against wall time);
- slots:   neighbour-slot policies random-slots (the design's), zero-fill, nearest-first, and the
           permutation-invariant deep-set encoder;
- rebound: the rebound reward on (report form) and off;
- encoders: the policy network's neighbour encoders (plain MLP, deep set, attention) imitating the
           chain teacher on one labelled dataset: held-out action error and closed-loop flight.

Each run of the first three trains the formation phase for `--minutes` of wall time from the shipped config, then the
comparison is written as JSON and a PNG of formation success (in-training evaluations) against wall time.

    .venv/bin/python tools/experiments.py areas --minutes 15 --out runs/experiments

The encoders experiment trains no PPO: it labels the teacher's own flights on every phase of the
`swarm_sizes` curriculum (`--decisions` follower decisions per phase, a sixth as many on other seeds held
out), fits each encoder to the same data for `--epochs` (cosine-decayed), and flies each fit
deterministically on formation and narrow_alley (`--episodes` each, the evaluation seeds):

    .venv/bin/python tools/experiments.py encoders --decisions 60000 --epochs 15 --episodes 48 --out runs/experiments
"""

from __future__ import annotations

import io
import json
import sys
import time
from pathlib import Path

import numpy as np

from flightstack.arguments import CommandLineParser, count, number
from sim_bullet.train import load_train_config, train

CONFIG = Path(__file__).resolve().parents[1] / "sim_bullet" / "configs" / "ppo_curriculum.yaml"

EXPERIMENTS = {
    "areas": {"1 area": {"areas": 1}, "8 areas": {"areas": 8}},
    "slots": {
        "random-slots": {},
        "zero-fill": {"scenario_overrides": {"observation.slot_policy": "zero-fill"}},
        "nearest-first": {"scenario_overrides": {"observation.slot_policy": "nearest-first"}},
        "deep set": {"policy.encoder": "deepset"},
    },
    "rebound": {"rebound on": {}, "rebound off": {"scenario_overrides": {"rewards.rebound_factor": 0.0}}},
}


def run(experiment: str, minutes: float, out: Path) -> dict:
    import yaml

    from flightstack.scenario import load_scenario, scenario_to_dict

    results = {}
    for label, overrides in EXPERIMENTS[experiment].items():
        overrides = dict(overrides)
        scenario_overrides = overrides.pop("scenario_overrides", {})
        run_dir = out / experiment / label.replace(" ", "-")
        run_dir.mkdir(parents=True, exist_ok=True)
        scenario_file = run_dir / "formation.yaml"
        data = scenario_to_dict(load_scenario("formation", **scenario_overrides))
        scenario_file.write_text(yaml.safe_dump(data, sort_keys=False))
        budget = {"curriculum": None, "scenario": str(scenario_file), "max_wall_s": minutes * 60}
        config = load_train_config(CONFIG, **budget, **{"eval.every_steps": 250_000}, **overrides)
        train(config, run_dir / "run")
        evals = [json.loads(line) for line in (run_dir / "run" / "evals.jsonl").read_text().splitlines()]
        results[label] = [(e["wall_s"], e["metrics"].get("formation_success", 0.0)) for e in evals]
    (out / f"{experiment}.json").write_text(json.dumps(results, indent=2))
    _plot(results, out / f"{experiment}.png", experiment)
    return results


ENCODERS = ("mlp", "deepset", "attention")
ENCODER_SCENARIOS = {  # scenario: the metrics reported from its episodes
    "formation": ("formation_success", "intra_swarm_collisions"),
    "narrow_alley": ("alley_passage_fraction", "intra_swarm_collisions", "collisions.obstacle"),
}


def labelled(decisions: int, seed: int, phases=None) -> tuple[np.ndarray, np.ndarray, object]:
    """The chain teacher flying every phase of `swarm_sizes` (or `phases`, which must share one observation
    spec), each follower decision labelled; (observations, labels, the observation spec)."""
    from sim_bullet.curriculum import load_curriculum
    from sim_bullet.env import SwarmEnvCore
    from sim_bullet.eval import baseline_policy
    from sim_bullet.imitation import TEACHERS, collect

    rng = np.random.default_rng(seed)
    observations, labels, specs = [], [], set()
    for i, phase in enumerate(phases or load_curriculum("swarm_sizes").phases):
        core = SwarmEnvCore(phase.scenario, seed=seed + 7919 * i, auto_reset=True, areas=3)
        obs, label = collect(core, baseline_policy(core, TEACHERS["chain"]), None, 1.0, decisions, rng)
        specs.add(core.obs_spec)
        core.close()
        observations.append(obs)
        labels.append(label)
    if len(specs) != 1:
        raise ValueError(f"the phases observe with {len(specs)} different specs; an encoder fits one")
    return np.concatenate(observations), np.concatenate(labels), specs.pop()


def run_encoders(
    decisions: int, epochs: int, episodes: int, out: Path, phases=None, encoders=ENCODERS, **scenario_overrides
) -> dict:
    """The encoders experiment; `phases` (default: `swarm_sizes`'s) and `scenario_overrides` (dotted keys,
    applied to the closed-loop scenarios) exist to make it small in tests."""
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    from flightstack.scenario import load_scenario
    from sim_bullet.eval import run_episodes, summarise
    from sim_bullet.imitation import actor_parameters, fit_action_mean, mean_squared_error
    from sim_bullet.policy_net import policy_kwargs
    from sim_bullet.train import PolicyConfig

    torch.set_num_threads(1)
    started = time.perf_counter()
    train_obs, train_labels, spec = labelled(decisions, 11, phases)
    held_obs, held_labels, _ = labelled(max(decisions // 6, 1), 99_001, phases)
    print(f"[encoders] {len(train_obs):,} labelled decisions, {len(held_obs):,} held out, "
          f"{time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)  # fmt: skip
    results: dict = {"decisions": len(train_obs), "held_out": len(held_obs), "epochs": epochs, "encoders": {}}
    for encoder in encoders:
        torch.manual_seed(0)
        obs_space = spaces.Box(-np.inf, np.inf, (train_obs.shape[1],), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (train_labels.shape[1],), np.float32)
        kwargs = policy_kwargs(PolicyConfig(encoder=encoder), spec)
        policy = ActorCriticPolicy(obs_space, act_space, lambda _: 1e-3, **kwargs)
        optimizer = torch.optim.Adam(actor_parameters(policy), lr=2e-3)
        fit_started = time.perf_counter()
        rng = np.random.default_rng(0)
        losses = fit_action_mean(policy, optimizer, train_obs, train_labels, epochs, 2048, rng, decay=True)
        row = {
            "parameters": sum(p.numel() for p in actor_parameters(policy)),
            "fit_s": round(time.perf_counter() - fit_started, 1),
            "train_mse": losses[-1],
            "held_out_mse": mean_squared_error(policy, held_obs, held_labels),
        }

        def factory(core, policy=policy):
            def act(obs: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    mean = policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32)).distribution.mean
                return mean.clamp(-1.0, 1.0).numpy()

            return act

        for name, metrics in ENCODER_SCENARIOS.items():
            summary = summarise(
                run_episodes(load_scenario(name, **scenario_overrides), factory, episodes, progress=io.StringIO())
            )
            row[name] = {m: summary[m]["mean"] for m in metrics if m in summary}
        results["encoders"][encoder] = row
        print(f"[encoders] {encoder}: {json.dumps(row)}", file=sys.stderr, flush=True)
    results["wall_s"] = round(time.perf_counter() - started, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "encoders.json").write_text(json.dumps(results, indent=2))
    _plot_encoders(results, out / "encoders.png")
    return results


def _plot_encoders(results: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = results["encoders"]
    names = list(rows)
    figure = Figure(figsize=(10, 4), dpi=120)
    FigureCanvasAgg(figure)
    error = figure.add_subplot(1, 2, 1)
    error.bar(names, [rows[n]["held_out_mse"] for n in names], color="tab:red")
    error.set_ylabel("held-out action MSE (lower is better)")
    error.set_title(f"imitating the chain teacher, {results['decisions']:,} decisions")
    flight = figure.add_subplot(1, 2, 2)
    width = 0.38
    x = np.arange(len(names))
    flight.bar(
        x - width / 2,
        [rows[n]["formation"].get("formation_success", 0) for n in names],
        width,
        label="formation success",
    )
    flight.bar(
        x + width / 2,
        [rows[n]["narrow_alley"].get("alley_passage_fraction", 0) for n in names],
        width,
        label="alley passage",
    )
    flight.set_xticks(x, names)
    flight.set_ylim(0, 1)
    flight.set_title("closed loop (evaluation seeds)")
    flight.legend()
    figure.tight_layout()
    figure.savefig(path)


def _plot(results: dict, path: Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 4.5), dpi=120)
    FigureCanvasAgg(figure)
    axis = figure.add_subplot(1, 1, 1)
    for label, points in results.items():
        if points:
            wall, success = zip(*points, strict=True)
            axis.plot([w / 60 for w in wall], success, marker="o", label=label)
    axis.set_xlabel("wall time (min)")
    axis.set_ylabel("formation success (evaluation)")
    axis.set_title(f"experiment: {title}")
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path)


def main() -> None:
    parser = CommandLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("experiment", choices=[*sorted(EXPERIMENTS), "encoders"])
    minutes = number(0.0, lo_open=True)
    parser.add_argument("--minutes", type=minutes, default=15.0, help="training runs: wall time per arm")
    parser.add_argument("--decisions", type=count, default=60_000, help="encoders: labelled decisions per phase")
    parser.add_argument("--epochs", type=count, default=15, help="encoders: passes over the labelled data")
    parser.add_argument("--episodes", type=count, default=48, help="encoders: closed-loop episodes per scenario")
    parser.add_argument("--out", default="runs/experiments")
    args = parser.parse_args()
    if args.experiment == "encoders":
        result = run_encoders(args.decisions, args.epochs, args.episodes, Path(args.out))
    else:
        result = run(args.experiment, args.minutes, Path(args.out))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
