"""Scenario files: the shipped ones load and fly; each mistake is a ConfigError naming the file and key."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from flightstack.config import ConfigError
from flightstack.scenario import load_scenario, scenario_path, shipped_scenarios
from sim_bullet.sim import SwarmSim

REMOVE = object()


@pytest.mark.parametrize("name", shipped_scenarios())
def test_every_shipped_scenario_loads_and_flies(name: str) -> None:
    scenario = load_scenario(name)
    assert scenario.name == name
    assert Path(scenario.source) == scenario_path(name) and Path(scenario.source).is_file()
    assert scenario.physics.substeps * scenario.physics.policy_rate_hz == pytest.approx(scenario.physics.rate_hz)
    with SwarmSim(scenario, seed=0) as sim:
        assert sim.count == scenario.areas * scenario.swarm.drones
        result = sim.step(np.zeros((sim.count, 3)), altitude_sp=sim.state.pos[:, 2].copy())
        assert result.active.all() and np.all(result.collision == 0)


def test_the_shipped_scenarios_are_all_there() -> None:
    assert {"formation", "narrow_alley", "obstacles"} <= set(shipped_scenarios())


def test_overrides_are_applied_and_validated() -> None:
    scenario = load_scenario("formation", **{"swarm.drones": 3, "physics.policy_rate_hz": 24})
    assert scenario.swarm.drones == 3 and scenario.physics.substeps == 10
    with pytest.raises(ConfigError) as raised:
        load_scenario("formation", **{"physics.rate_hx": 240})
    assert raised.value.key == "physics.rate_hx"
    assert str(scenario_path("formation")) in str(raised.value)


BAD_SCENARIOS = {
    # missing required keys
    "missing name": ({"name": REMOVE}, "name"),
    "missing arena": ({"arena": REMOVE}, "arena"),
    "missing arena size": ({"arena.size_m": REMOVE}, "arena.size_m"),
    "missing drone count": ({"swarm.drones": REMOVE}, "swarm.drones"),
    "missing spawn size": ({"swarm.spawn.size_m": REMOVE}, "swarm.spawn.size_m"),
    # misspelt keys
    "typo top level": ({"aeras": 2}, "aeras"),
    "typo physics": ({"physics.rate_hx": 240}, "physics.rate_hx"),
    "typo spawn": ({"swarm.spawn.altitude": 1.0}, "swarm.spawn.altitude"),
    "typo obstacles": ({"arena.obstacles": {"count": 2, "clearence_m": 0.3}}, "arena.obstacles.clearence_m"),
    # wrong types
    "drones as text": ({"swarm.drones": "six"}, "swarm.drones"),
    "drones not integer": ({"swarm.drones": 2.5}, "swarm.drones"),
    "drones as bool": ({"swarm.drones": True}, "swarm.drones"),
    "switch as text": ({"physics.drag": "yes"}, "physics.drag"),
    "size as scalar": ({"arena.size_m": 3.0}, "arena.size_m"),
    "size too short": ({"arena.size_m": [3.0]}, "arena.size_m"),
    "size element text": ({"arena.size_m": [3.0, "2"]}, "arena.size_m[1]"),
    "physics as list": ({"physics": [240, 48]}, "physics"),
    "crash kind unknown": ({"physics.crash_on": ["ground", "wall"]}, "physics.crash_on"),
    "obstacle kind unknown": (
        {"arena.obstacles": {"count": 2, "kinds": ["sphere"]}},
        "arena.obstacles.kinds",
    ),
    # out of range
    "physics rate too high": ({"physics.rate_hz": 5000}, "physics.rate_hz"),
    "policy above physics": ({"physics.policy_rate_hz": 480}, "physics.policy_rate_hz"),
    "no drones": ({"swarm.drones": 0}, "swarm.drones"),
    "negative seed": ({"seed": -1}, "seed"),
    "zero episode": ({"episode_s": 0.0}, "episode_s"),
    "thin wall": ({"arena.wall_thickness_m": 0.0}, "arena.wall_thickness_m"),
    "no rays": ({"sensors.ray_count": 0}, "sensors.ray_count"),
    "infinite height": ({"arena.height_m": float("inf")}, "arena.height_m"),
    "obstacle sizes reversed": (
        {"arena.obstacles": {"count": 2, "size_m": [0.3, 0.1]}},
        "arena.obstacles.size_m",
    ),
    # cross-field rules
    "zones not increasing": ({"swarm.zones": {"good_inner_m": 0.7, "good_outer_m": 0.6}}, "swarm.zones"),
    "zones equal": ({"swarm.zones": {"good_inner_m": 0.6, "good_outer_m": 0.6}}, "swarm.zones"),
    "rate not a multiple": ({"physics.policy_rate_hz": 50}, "physics.policy_rate_hz"),
    "spawn outside arena": (
        {"swarm.spawn.center_m": [1.4, 0.0], "swarm.spawn.size_m": [0.4, 0.0]},
        "swarm.spawn",
    ),
    "spawn above ceiling": ({"swarm.spawn.altitude_m": 2.5}, "swarm.spawn.altitude_m"),
    "waypoint outside": (
        {"mission.waypoints_m": [[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]]},
        "mission.waypoints_m[1]",
    ),
    "alley too long": ({"arena.alleys": [{"gap_m": 0.5, "length_m": 3.5}]}, "arena.alleys[0].length_m"),
    "alley too wide": ({"arena.alleys": [{"gap_m": 2.5, "length_m": 1.0}]}, "arena.alleys[0].gap_m"),
}


@pytest.mark.parametrize(("changes", "key"), BAD_SCENARIOS.values(), ids=BAD_SCENARIOS.keys())
def test_a_bad_scenario_names_its_file_and_key(
    write_scenario: Callable[..., str], changes: dict[str, Any], key: str
) -> None:
    removed = tuple(k for k, v in changes.items() if v is REMOVE)
    path = write_scenario(remove=removed, **{k: v for k, v in changes.items() if v is not REMOVE})
    with pytest.raises(ConfigError) as raised:
        load_scenario(path)
    assert raised.value.source == path
    assert str(raised.value).startswith(f"{path}: ")
    assert key in raised.value.key
    assert f": {raised.value.key}: " in str(raised.value)


def test_the_base_scenario_itself_is_valid(write_scenario: Callable[..., str]) -> None:
    """So that each bad scenario above fails for its own change only."""
    scenario = load_scenario(write_scenario())
    assert scenario.swarm.drones == 1 and scenario.physics.crash_on == ()


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("name: [unclosed\nseed: 0\n", "line"),
        ("arena:\n  size_m: [3.0, 2.0\n", "line"),
        ("- a\n- b\n", "mapping"),
    ],
    ids=["unclosed list", "unclosed nested list", "top level is a list"],
)
def test_malformed_yaml_names_the_file(tmp_path: Path, text: str, where: str) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as raised:
        load_scenario(str(path))
    assert raised.value.source == str(path)
    assert str(raised.value).startswith(f"{path}: <top level>: ")
    assert where in raised.value.reason


def test_a_missing_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.yaml"
    with pytest.raises(ConfigError) as raised:
        load_scenario(str(path))
    assert str(path) in str(raised.value)


def test_yaml_round_trip_of_a_shipped_scenario(write_scenario: Callable[..., str]) -> None:
    """A shipped file copied verbatim elsewhere loads to the same scenario, apart from its source."""
    data = yaml.safe_load(Path(scenario_path("obstacles")).read_text())
    copied = load_scenario(write_scenario(data))
    original = load_scenario("obstacles")
    assert copied.source != original.source
    assert {k: v for k, v in vars(copied).items() if k != "source"} == {
        k: v for k, v in vars(original).items() if k != "source"
    }
