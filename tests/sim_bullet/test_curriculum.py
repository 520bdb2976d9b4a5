"""Curriculum files: the shipped default, the promotion rule, and errors that name the file and the key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from flightstack.config import ConfigError
from flightstack.scenario import load_scenario
from sim_bullet.curriculum import KNOWN_METRICS, LOWER_IS_BETTER, Phase, curriculum_path, load_curriculum
from sim_bullet.env import SwarmEnvCore
from sim_bullet.eval import flatten


def default_data() -> dict[str, Any]:
    return yaml.safe_load(curriculum_path("default").read_text())


def write(tmp_path: Path, data: dict[str, Any]) -> Path:
    path = tmp_path / "curriculum.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_the_default_curriculum_has_the_five_phases_in_order() -> None:
    curriculum = load_curriculum()
    assert curriculum.name == "default" and curriculum.description
    names = ["formation", "waypoints", "obstacles", "narrow_alley", "leader_failure"]
    assert [p.name for p in curriculum.phases] == names
    assert [p.scenario.name for p in curriculum.phases] == names
    for phase in curriculum.phases:
        assert phase.min_steps > 0 and phase.promote_when
        assert set(phase.promote_when) <= set(KNOWN_METRICS)
    assert curriculum.phases[0].promote_when == {"formation_success": 0.9, "intra_swarm_collisions": 0.0}
    assert load_curriculum(curriculum_path("default")) == curriculum  # by path as well as by name


def _phase(**promote_when: float) -> Phase:
    return Phase("p", load_scenario("formation"), 0, promote_when)


def test_lower_is_better_thresholds_are_upper_bounds() -> None:
    phase = _phase(intra_swarm_collisions=0.5, time_to_formation_s=10.0)
    assert phase.promoted({"intra_swarm_collisions": 0.5, "time_to_formation_s": 10.0})  # bounds included
    assert phase.promoted({"intra_swarm_collisions": 0.0, "time_to_formation_s": 2.0})
    assert not phase.promoted({"intra_swarm_collisions": 0.51, "time_to_formation_s": 2.0})
    assert not phase.promoted({"intra_swarm_collisions": 0.0, "time_to_formation_s": 10.5})


def test_other_thresholds_are_lower_bounds() -> None:
    phase = _phase(formation_success=0.9, **{"reward.total": 100.0})
    assert phase.promoted({"formation_success": 0.9, "reward.total": 100.0})
    assert phase.promoted({"formation_success": 1.0, "reward.total": 5000.0})
    assert not phase.promoted({"formation_success": 0.89, "reward.total": 5000.0})
    assert not phase.promoted({"formation_success": 1.0, "reward.total": 99.0})


def test_a_missing_metric_fails_promotion() -> None:
    phase = _phase(formation_success=0.5, drones_lost_fraction=0.1)
    assert not phase.promoted({"formation_success": 1.0})
    assert not phase.promoted({})
    assert _phase().promoted({})  # no thresholds: nothing to fail


@pytest.mark.parametrize("metric", LOWER_IS_BETTER)
def test_every_lower_is_better_metric_is_an_upper_bound(metric: str) -> None:
    phase = _phase(**{metric: 1.0})
    assert phase.promoted({metric: 0.0}) and not phase.promoted({metric: 2.0})


def test_every_known_metric_is_one_the_episode_metrics_report() -> None:
    """A threshold on a name the metrics never carry could never be met (narrow_alley: the alley metric)."""
    core = SwarmEnvCore("narrow_alley", seed=0, auto_reset=False, episode_s=0.1)
    metrics = None
    while metrics is None:
        *_, info = core.step(np.zeros((core.count, 2)))
        metrics = info.episode_metrics.get(0)
    core.close()
    assert metrics["leader_takeover_s"] is None  # only set after a takeover, then a number
    reported = {name: 0.0 if value is None else value for name, value in metrics.items()}
    assert set(KNOWN_METRICS) <= set(flatten(reported))


BAD_CURRICULA = {
    "unknown metric": (
        lambda d: d["phases"][1]["promote_when"].update(formation_sucess=0.9),
        "phases[1].promote_when.formation_sucess",
    ),
    "unknown scenario": (lambda d: d["phases"][2].update(scenario="obstacle_course"), "phases[2].scenario"),
    "no phases": (lambda d: d.update(phases=[]), "phases"),
    "phases missing": (lambda d: d.pop("phases"), "phases"),
    "unknown phase key": (lambda d: d["phases"][0].update(min_step=10), "phases[0].min_step"),
    "negative min_steps": (lambda d: d["phases"][0].update(min_steps=-1), "phases[0].min_steps"),
    "threshold not a number": (
        lambda d: d["phases"][4]["promote_when"].update(mission_completed="most"),
        "phases[4].promote_when.mission_completed",
    ),
    "unknown top-level key": (lambda d: d.update(phase=[]), "phase"),
    "set not a mapping": (lambda d: d["phases"][0].update(set=["swarm.drones", 3]), "phases[0].set"),
    "set of an unknown key": (lambda d: d["phases"][0].update(set={"swarm.drone": 3}), "phases[0].set"),
    "set of a bad value": (lambda d: d["phases"][0].update(set={"swarm.drones": 0}), "phases[0].set"),
}


@pytest.mark.parametrize(("change", "key"), list(BAD_CURRICULA.values()), ids=list(BAD_CURRICULA))
def test_a_bad_curriculum_names_file_and_key(tmp_path: Path, change, key: str) -> None:
    data = default_data()
    change(data)
    path = write(tmp_path, data)
    with pytest.raises(ConfigError) as raised:
        load_curriculum(path)
    assert raised.value.key == key
    assert str(path) in str(raised.value) and key in str(raised.value)


def test_an_unknown_scenario_says_which_scenario(tmp_path: Path) -> None:
    data = default_data()
    data["phases"][0]["scenario"] = "obstacle_course"
    with pytest.raises(ConfigError, match="obstacle_course"):
        load_curriculum(write(tmp_path, data))


def test_a_phase_may_set_scenario_keys() -> None:
    """The swarm_sizes curriculum trains formation with 3, 6 and 12 drones, all with 5 neighbour slots (one
    observation spec, as mixed training needs)."""
    phases = {p.name: p.scenario for p in load_curriculum("swarm_sizes").phases}
    assert {name: sc.swarm.drones for name, sc in phases.items() if name.startswith("formation")} == {
        "formation": 6, "formation_3": 3, "formation_12": 12,
    }  # fmt: skip
    cores = [SwarmEnvCore(sc, seed=0, areas=1) for sc in phases.values()]
    specs = {core.obs_spec.spec_id for core in cores}
    for core in cores:
        core.close()
    assert len(specs) == 1, specs
