"""`sim-bullet card RUN_DIR --policy FILE.onnx --out DIR`: the model card of a shipped policy.

Writes the four training curves the research report shows for its own run (docs/reward-design.md, The Unity
training run: cumulative reward, episode length, learning rate, policy loss) as one PNG from the run's
TensorBoard logs, evaluates the policy and the classical baseline on every scenario and on swarm sizes 3, 6
and 12 (evaluation seeds only), and writes `model_card.md` with the training config, steps, wall time and the
results table, plus `evaluation.json`.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np

from flightstack.scenario import load_scenario

from .eval import EVAL_SEED, policy_factory, run_episodes, summarise

CURVES = (
    ("rollout/ep_rew_mean", "cumulative reward per episode"),
    ("rollout/ep_len_mean", "episode length (steps)"),
    ("train/learning_rate", "learning rate"),
    ("train/policy_gradient_loss", "policy loss"),
)
SCENARIOS = ("formation", "waypoints", "obstacles", "narrow_alley", "leader_failure")
SWARM_SIZES = (3, 6, 12)
TABLE_METRICS = (
    ("formation_success", "formation success"),
    ("followers_in_good_region_fraction", "followers in good region"),
    ("intra_swarm_collisions", "intra-swarm collisions / episode"),
    ("collisions.obstacle", "obstacle collisions / episode"),
    ("drones_lost_fraction", "drones lost"),
    ("alley_passage_fraction", "alley passage"),
    ("mission_completed", "mission completed"),
)


def read_scalars(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    series: dict[str, tuple[list, list]] = {}
    for events in sorted((run_dir / "tb").rglob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in accumulator.Tags()["scalars"]:
            steps, values = series.setdefault(tag, ([], []))
            for event in accumulator.Scalars(tag):
                steps.append(event.step)
                values.append(event.value)
    return {tag: (np.array(s), np.array(v)) for tag, (s, v) in series.items()}


def plot_curves(run_dir: Path, out_png: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    scalars = read_scalars(run_dir)
    figure = Figure(figsize=(10, 7), dpi=120)
    FigureCanvasAgg(figure)
    for i, (tag, title) in enumerate(CURVES):
        axis = figure.add_subplot(2, 2, i + 1)
        if tag in scalars:
            steps, values = scalars[tag]
            order = np.argsort(steps)
            axis.plot(steps[order] / 1e6, values[order], color="#1f77b4", linewidth=1.2)
        axis.set_title(title)
        axis.set_xlabel("agent steps (millions)")
        axis.grid(alpha=0.3)
    figure.suptitle(f"training curves: {run_dir.name}")
    figure.tight_layout()
    figure.savefig(out_png)
    return out_png


def evaluate_everywhere(policy: str, episodes: int, progress=None) -> dict[str, dict]:
    progress = progress or sys.stderr
    results = {}
    for name in SCENARIOS:
        scenario = load_scenario(name)
        episodes_run = run_episodes(scenario, policy_factory(policy), episodes, seed=EVAL_SEED, progress=progress)
        results[name] = summarise(episodes_run)
    formation = load_scenario("formation")
    for drones in SWARM_SIZES:
        if drones == formation.swarm.drones and (formation.observation.neighbour_slots or drones - 1) == 5:
            results[f"formation, {drones} drones"] = results["formation"]  # the same scenario, the same seeds
            continue
        scenario = load_scenario("formation", **{"swarm.drones": drones, "observation.neighbour_slots": 5})
        results[f"formation, {drones} drones"] = summarise(
            run_episodes(scenario, policy_factory(policy), episodes, seed=EVAL_SEED, progress=progress)
        )
    return results


def _mean(results: dict, scenario: str, metric: str) -> float | None:
    entry = results.get(scenario, {}).get(metric)
    return None if entry is None else entry["mean"]


BEATS_BASELINE = "narrow_alley: beats the baseline on alley passage and on intra-swarm and obstacle collisions"


def target_checks(results: dict, baseline: dict | None = None) -> list[tuple[str, bool]]:
    """The release targets, each with whether the evaluation means meet it (a missing metric fails); with the
    baseline's results also the comparison with it (more passage, no more collisions of either kind)."""

    def at_least(scenario, metric, bound):
        value = _mean(results, scenario, metric)
        return value is not None and value >= bound

    def at_most(scenario, metric, bound):
        value = _mean(results, scenario, metric)
        return value is not None and value <= bound

    def formation_target(name):
        return at_least(name, "formation_success", 0.95) and at_most(name, "intra_swarm_collisions", 0.0)

    alley = (
        at_least("narrow_alley", "alley_passage_fraction", 0.9)
        and at_most("narrow_alley", "intra_swarm_collisions", 0.0)
        and at_most("narrow_alley", "collisions.obstacle", 0.02 * 6)  # 2 % of the 6 drones, per episode
    )
    waypoints = at_least("waypoints", "formation_success", 0.95) and at_least(
        "waypoints", "followers_in_good_region_fraction", 0.9
    )
    checks = [
        ("formation: success >= 95 %, zero intra-swarm collisions", formation_target("formation")),
        ("waypoints: success >= 95 %, followers in a good region >= 90 %", waypoints),
        ("narrow_alley: >= 90 % through, no intra-swarm collision, obstacle collisions <= 2 % of drones", alley),
        (
            "leader_failure: mission completed after takeover >= 90 %",
            at_least("leader_failure", "mission_completed", 0.9),
        ),
    ]
    for drones in SWARM_SIZES:
        name = f"formation, {drones} drones"
        checks.append((f"{name}: the formation target", formation_target(name)))
    if baseline is not None:
        passage = _mean(baseline, "narrow_alley", "alley_passage_fraction")
        intra = _mean(baseline, "narrow_alley", "intra_swarm_collisions")
        obstacle = _mean(baseline, "narrow_alley", "collisions.obstacle")
        beats = (
            None not in (passage, intra, obstacle)
            and (_mean(results, "narrow_alley", "alley_passage_fraction") or 0.0) > passage
        )
        beats = beats and at_most("narrow_alley", "intra_swarm_collisions", intra)
        beats = beats and at_most("narrow_alley", "collisions.obstacle", obstacle)
        checks.append((BEATS_BASELINE, bool(beats)))
    return checks


def evaluate_all(policies: list[str], episodes: int, workers: int = 1) -> list[dict[str, dict]]:
    """`evaluate_everywhere` for each policy, `workers` of them at a time in spawned processes."""
    if workers <= 1 or len(policies) <= 1:
        return [evaluate_everywhere(policy, episodes) for policy in policies]
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(max_workers=min(workers, len(policies)), mp_context=get_context("spawn")) as pool:
        return list(pool.map(evaluate_everywhere, policies, [episodes] * len(policies)))


def results_table(
    policy_results: dict, baseline_results: dict, teacher: tuple[str, dict] | None = None, policy_name: str = "policy"
) -> str:
    """Rows of the policy (named `policy_name`) and the baseline per scenario, and the imitation teacher's
    `(name, results)` when given."""
    header = "| scenario | policy | " + " | ".join(title for _, title in TABLE_METRICS) + " |"
    rows = [header, "|" + "---|" * (len(TABLE_METRICS) + 2)]
    flown = [(policy_name, policy_results), ("baseline", baseline_results)]
    if teacher is not None:
        flown.append((f"teacher `{teacher[0]}`", teacher[1]))
    for scenario in policy_results:
        for label, results in flown:
            cells = []
            for metric, _ in TABLE_METRICS:
                s = results[scenario].get(metric)
                cells.append("-" if s is None else f"{s['mean']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]")
            rows.append(f"| {scenario} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def shipped_checkpoint(onnx_path: Path) -> str:
    """Which checkpoint the ONNX file was exported from, as its metadata says (older exports: unknown)."""
    import onnx

    props = {p.key: p.value for p in onnx.load(str(onnx_path), load_external_data=False).metadata_props}
    if "training_steps" not in props:
        return "the shipped policy's checkpoint is not recorded in its file"
    return f"the shipped policy is `{props.get('training_checkpoint', '?')}` at {int(props['training_steps']):,} steps"


def write_card(
    run_dir: Path,
    onnx_path: Path,
    out_dir: Path,
    episodes: int = 100,
    teacher: str | None = None,
    workers: int = 1,
    evaluation: dict | None = None,
) -> Path:
    """Evaluate the policy, the baseline (and the imitation teacher, by name) everywhere, `workers`
    evaluations at a time, and write the card, its curves, its evaluation and training config. With
    `evaluation` (a card's evaluation.json) nothing flies: the card is written from it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    shipped = out_dir / onnx_path.name
    if onnx_path.resolve() != shipped.resolve():
        shutil.copyfile(onnx_path, shipped)
    config = json.loads((run_dir / "config.json").read_text())
    state = json.loads((run_dir / "checkpoints" / "state.json").read_text())
    plot_curves(run_dir, out_dir / "training_curves.png")
    if evaluation is None:
        flown = [str(shipped), "baseline"] + ([teacher] if teacher else [])
        policy_results, baseline_results, *teacher_results = evaluate_all(flown, episodes, workers)
        evaluation = {"policy": policy_results, "baseline": baseline_results, "episodes": episodes, "seed": EVAL_SEED}
        if teacher:
            evaluation["teacher"] = {"name": teacher, "results": teacher_results[0]}
    else:
        policy_results, baseline_results = evaluation["policy"], evaluation["baseline"]
        episodes = evaluation["episodes"]
        teacher = evaluation.get("teacher", {}).get("name")
        teacher_results = [evaluation["teacher"]["results"]] if teacher else []
    (out_dir / "evaluation.json").write_text(json.dumps(evaluation, indent=2))
    shutil.copyfile(run_dir / "config.yaml", out_dir / "training_config.yaml")
    best = state.get("best", {})
    best_lines = "; ".join(
        f"{phase} at {entry['steps']:,} steps, formation success {entry['metrics'].get('formation_success', 0):.2f}"
        for phase, entry in best.items()
    )
    best_lines = best_lines or "none"
    checks = target_checks(policy_results, baseline_results)
    pretrain_line = ""
    if (run_dir / "pretrain.json").exists():
        pre = json.loads((run_dir / "pretrain.json").read_text())
        last = pre["rounds"][-1]
        scenarios = ", ".join(dict.fromkeys(pre["scenarios"]))
        fit = f"action MSE {last['mse']:.4f}"
        if last.get("held_out_mse") is not None:
            fit += f" (held out {last['held_out_mse']:.4f})"
        final = pre.get("final_fit")
        if final:
            fit += (
                f", then {final['epochs']} cosine-decayed epochs: {final['mse']:.4f} "
                f"(held out {final['held_out_mse']:.4f}, {pre['held_out_decisions']:,} decisions)"
            )
        pretrain_line = (
            f"\n- **Warm start**: DAgger from the `{pre['teacher']}` teacher on {scenarios}: "
            f"{len(pre['rounds'])} rounds, {last['dataset']:,} labelled follower decisions, {fit}, "
            f"{pre['wall_s'] / 60:.1f} min before PPO; then a critic-only warm-up of "
            f"{config['pretrain']['critic_warmup_steps']:,} steps"
        )
        if config["pretrain"].get("teacher_weight", 0.0) > 0:
            pretrain_line += (
                f"; during PPO the teacher's pull (weight {config['pretrain']['teacher_weight']}, decaying to "
                f"zero over {config['pretrain']['teacher_decay_steps']:,} steps)"
            )
    if config.get("mixed"):
        curriculum_line = "every scenario of the curriculum at once (`mixed: true`), areas of each side by side"
    else:
        promotions = [p["phase"] for p in state["promotions"]]
        curriculum_line = f"phases reached {state['phase'] + 1}; promotions {promotions}"
    card = f"""# Model card: {shipped.stem}

- **Status**: meets {sum(met for _, met in checks)} of {len(checks)} of the targets (checklist below)
- **Policy file**: `{shipped.name}` (ONNX, dynamic batch; observation/action specs and config hash in its metadata)
- **Training**: `sim-bullet train --config training_config.yaml` (config hash `{config["hash"]}`), PPO
  (Stable-Baselines3), one network shared by every drone of {config["areas"]} training areas,
  encoder `{config["policy"]["encoder"]}`, net {config["policy"]["net_arch"]}
- **Steps**: the run trained {state["steps"]:,} agent steps in {state["wall_s"] / 60:.0f} min of PPO wall time;
  {shipped_checkpoint(shipped)}{pretrain_line}
- **Best evaluations kept** (in-training, {config["eval_episodes"]} episodes per scenario): {best_lines}
- **Curriculum**: {curriculum_line}
- **Evaluation**: {episodes} episodes per row, sensor noise on, seeds from {EVAL_SEED} (never used in training);
  mean [95 % bootstrap interval]; reproduce with `sim-bullet card RUN --policy {shipped.name} --out DIR`

![training curves](training_curves.png)

## Targets

{chr(10).join(f"- [{'x' if met else ' '}] {label}" for label, met in checks)}

## Evaluation

{results_table(policy_results, baseline_results, (teacher, teacher_results[0]) if teacher else None, shipped.stem)}
"""
    (out_dir / "model_card.md").write_text(card)
    return out_dir / "model_card.md"
