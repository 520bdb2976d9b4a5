"""Curriculum files: the training phases (each a scenario) and the metric thresholds that promote.

A threshold on a metric that should be small (collisions, losses, times) is an upper bound, any other is
a lower bound; both are compared with the mean over the evaluation episodes of the phase. A phase may
`set` scenario keys (dotted, as `--set` does), for example a swarm size.
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path

from flightstack.config import ConfigError, Section, load_yaml_mapping
from flightstack.scenario import Scenario, load_scenario

# Metrics where lower is better: their thresholds are upper bounds.
LOWER_IS_BETTER = (
    "intra_swarm_collisions",
    "drones_lost_fraction",
    "drones_lost",
    "time_to_formation_s",
    "leader_takeover_s",
    "collisions.obstacle",
    "collisions.boundary",
    "collisions.ground",
)
KNOWN_METRICS = LOWER_IS_BETTER + (
    "formation_success",
    "followers_in_good_region_fraction",
    "alley_passage_fraction",
    "mission_completed",
    "waypoints_reached",
    "formation_fraction_final_window",
    "reward.total",
)


@dataclass(frozen=True)
class Phase:
    name: str
    scenario: Scenario
    min_steps: int
    promote_when: dict[str, float]

    def promoted(self, metric_means: dict[str, float]) -> bool:
        """Every threshold met by the evaluation means (a metric that is missing fails)."""
        for name, threshold in self.promote_when.items():
            if name not in metric_means:
                return False
            value = metric_means[name]
            if (value > threshold) if name in LOWER_IS_BETTER else (value < threshold):
                return False
        return True


@dataclass(frozen=True)
class Curriculum:
    name: str
    description: str
    phases: tuple[Phase, ...]


def curriculum_path(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    if "/" in text or text.endswith((".yaml", ".yml")):
        return Path(text)
    return Path(str(importlib.resources.files("sim_bullet") / "curricula" / f"{text}.yaml"))


def load_curriculum(name_or_path: str | Path = "default") -> Curriculum:
    path = curriculum_path(name_or_path)
    top = Section(load_yaml_mapping(path), path)
    phases = []
    for s in top.sections("phases"):
        scenario_name = s.string("scenario")
        overrides = s.raw("set", {})
        if not isinstance(overrides, dict) or not all(isinstance(key, str) for key in overrides):
            raise s.error("set", f"must map dotted scenario keys to values, got {overrides!r}")
        try:
            scenario = load_scenario(scenario_name)
        except ConfigError as exc:
            raise ConfigError(path, s.key("scenario"), f"scenario {scenario_name!r} does not load: {exc}") from exc
        if overrides:
            try:
                scenario = load_scenario(scenario_name, **overrides)
            except ConfigError as exc:
                raise ConfigError(path, s.key("set"), f"scenario {scenario_name!r} refuses {overrides}: {exc}") from exc
        thresholds = s.section("promote_when")
        promote = {}
        for metric in list(thresholds.data):
            if metric not in KNOWN_METRICS:
                raise thresholds.error(metric, f"unknown metric (known: {sorted(KNOWN_METRICS)})")
            promote[metric] = thresholds.number(metric)
        thresholds.finish()
        phases.append(Phase(s.string("name"), scenario, s.number("min_steps", 0, lo=0, integer=True), promote))
        s.finish()
    if not phases:
        raise ConfigError(path, "phases", "a curriculum needs at least one phase")
    curriculum = Curriculum(top.string("name"), top.string("description", ""), tuple(phases))
    top.finish()
    return curriculum
