"""The model card's experiments, each a set of training runs on the same budget (issue 4):

- areas:   the report's figure 3 claim, 1 training area against 8 (success against wall time);
- slots:   neighbour-slot policies random-slots (the report's), zero-fill, nearest-first, and the
           permutation-invariant deep-set encoder;
- rebound: the rebound reward on (report form) and off.

Each run trains the formation phase for `--minutes` of wall time from the shipped config, then the
comparison is written as JSON and a PNG of formation success (in-training evaluations) against wall time.

    .venv/bin/python tools/experiments.py areas --minutes 15 --out runs/experiments
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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

    from sim_bullet.scenario import load_scenario, scenario_to_dict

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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("experiment", choices=sorted(EXPERIMENTS))
    parser.add_argument("--minutes", type=float, default=15.0)
    parser.add_argument("--out", default="runs/experiments")
    args = parser.parse_args()
    print(json.dumps(run(args.experiment, args.minutes, Path(args.out)), indent=2))


if __name__ == "__main__":
    main()
