"""tools/experiments.py's encoders experiment on a tiny budget: every encoder is fitted to the same labels,
measured on held-out decisions and flown; the JSON and the figure are written."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flightstack.scenario import load_scenario
from tests.support import REPO

sys.path.insert(0, str(REPO / "tools"))
import experiments


@pytest.mark.slow
def test_the_encoders_experiment_fits_every_encoder_to_the_same_labels_and_flies_it(tmp_path: Path) -> None:
    phases = [SimpleNamespace(scenario=load_scenario("formation", episode_s=2.0))]
    result = experiments.run_encoders(600, 2, 1, tmp_path, phases=phases, episode_s=2.0)
    assert result["decisions"] >= 600 and result["held_out"] >= 100
    rows = result["encoders"]
    assert list(rows) == list(experiments.ENCODERS)
    for row in rows.values():
        assert np.isfinite(row["held_out_mse"]) and 0.0 < row["held_out_mse"] < 1.0
        assert 0.0 <= row["formation"]["formation_success"] <= 1.0
        assert 0.0 <= row["narrow_alley"]["alley_passage_fraction"] <= 1.0
    # three different networks: different sizes, different errors on the same held-out labels
    assert len({row["parameters"] for row in rows.values()}) == 3
    assert len({row["held_out_mse"] for row in rows.values()}) == 3
    assert json.loads((tmp_path / "encoders.json").read_text()) == result
    assert (tmp_path / "encoders.png").stat().st_size > 10_000
