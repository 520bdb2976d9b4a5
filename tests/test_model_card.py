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
    assert lines[2].startswith("| formation | PPO | 0.95 [0.90, 1.00]")
    assert lines[3].startswith("| formation | baseline | - ")
