"""Model card pieces: the training-curve figure from real TensorBoard logs, and the results table."""

from __future__ import annotations

from pathlib import Path

from PIL import Image
from torch.utils.tensorboard import SummaryWriter

from sim_bullet.model_card import CURVES, plot_curves, read_scalars, results_table


def test_curves_are_read_from_tensorboard_logs_and_plotted(tmp_path: Path) -> None:
    writer = SummaryWriter(str(tmp_path / "tb" / "ppo_1"))
    for step in range(0, 1000, 100):
        for tag, _ in CURVES:
            writer.add_scalar(tag, step / 10.0, step)
    writer.close()
    scalars = read_scalars(tmp_path)
    steps, values = scalars["rollout/ep_rew_mean"]
    assert list(steps) == list(range(0, 1000, 100)) and values[-1] == 90.0
    png = plot_curves(tmp_path, tmp_path / "curves.png")
    with Image.open(png) as image:
        assert image.size[0] > 600 and len(set(image.convert("L").getdata())) > 10  # drawn, not blank


def test_results_table_has_one_row_per_scenario_and_policy() -> None:
    summary = {"formation_success": {"mean": 0.95, "ci95": [0.9, 1.0], "n": 100}}
    table = results_table({"formation": summary}, {"formation": {}})
    lines = table.splitlines()
    assert len(lines) == 4
    assert lines[2].startswith("| formation | policy | 0.95 [0.90, 1.00]")
    assert lines[3].startswith("| formation | baseline | - ")
    with_teacher = results_table({"formation": summary}, {"formation": {}}, ("chain", {"formation": summary}))
    assert with_teacher.splitlines()[4].startswith("| formation | teacher `chain` | 0.95 [0.90, 1.00]")


def test_targets_are_checked_against_the_evaluation_means() -> None:
    from sim_bullet.model_card import target_checks

    def row(**means):
        return {name: {"mean": value, "ci95": [value, value], "n": 1} for name, value in means.items()}

    good = {"formation_success": 0.97, "intra_swarm_collisions": 0.0}
    results = {
        "formation": row(**good),
        "waypoints": row(formation_success=0.96, followers_in_good_region_fraction=0.95),
        "narrow_alley": row(alley_passage_fraction=0.93, intra_swarm_collisions=0.0, **{"collisions.obstacle": 0.05}),
        "leader_failure": row(mission_completed=0.92),
        "formation, 3 drones": row(**good),
        "formation, 6 drones": row(**good),
        "formation, 12 drones": row(formation_success=0.97, intra_swarm_collisions=0.01),
    }
    met = dict(target_checks(results))
    assert met["formation: success >= 95 %, zero intra-swarm collisions"]
    assert all(value for label, value in met.items() if "12 drones" not in label)
    assert not met["formation, 12 drones: the formation target"]  # one collision in 100 episodes fails it
    from sim_bullet.model_card import BEATS_BASELINE

    assert BEATS_BASELINE not in met  # no baseline given: no comparison
    alley = {"alley_passage_fraction": 0.4, "intra_swarm_collisions": 1.2, "collisions.obstacle": 0.6}
    assert dict(target_checks(results, {"narrow_alley": row(**alley)}))[BEATS_BASELINE]
    for metric, value in (("alley_passage_fraction", 0.95), ("collisions.obstacle", 0.01)):
        assert not dict(target_checks(results, {"narrow_alley": row(**{**alley, metric: value})}))[BEATS_BASELINE]
    results["narrow_alley"] = row(alley_passage_fraction=0.93, intra_swarm_collisions=0.0)  # metric missing
    assert not dict(target_checks(results))[
        "narrow_alley: >= 90 % through, no intra-swarm collision, obstacle collisions <= 2 % of drones"
    ]
