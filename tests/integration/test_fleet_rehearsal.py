"""A fleet file rehearsed in SITL end to end: `flightstack fleet rehearse` flies three vehicles from the file's
declared starts with its PX4 parameters, mission and policy (one onboard process per vehicle, as the demo),
and records the pass against the file's SHA-256; editing the file leaves the new bytes unrehearsed."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from flightstack.cli import main
from flightstack.config import ConfigError
from flightstack.ground.fleet import load_fleet
from flightstack.ground.rehearsal import passed_rehearsal, rehearsal_options

STARTS = [(-3.0, -0.5), (-3.0, 0.5), (-3.8, 0.0)]
FLEET = {
    "fleet": 1,
    "swarm": "rehearsal",
    "origin": {"latitude_deg": 47.397742, "longitude_deg": 8.545594, "altitude_m": 488.0},
    "mission": {"scenario": "demo", "waypoints_m": [[-1.6, 0.0, 1.0], [1.6, 0.0, 1.0], [3.4, 0.0, 1.0]]},
    "types": {"all": {"policy": "baseline", "px4_params": {"COM_OF_LOSS_T": 0.8}}},
    "vehicles": [
        {"id": 10 + k, "link": f"udpin://0.0.0.0:{24540 + k}", "sysid": k + 1, "start_m": [*start, 0.0]}
        for k, start in enumerate(STARTS)
    ],
}


def test_a_fleet_file_is_rehearsed_from_its_declared_starts_and_recorded_against_its_hash(tmp_path):
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(FLEET))
    fleet = load_fleet(path)
    assert passed_rehearsal(fleet) is None
    out = tmp_path / "run"
    assert main(["fleet", "rehearse", str(path), "--out", str(out)]) == 0
    record = passed_rehearsal(fleet)
    assert record is not None and record["run"] == str(out.resolve())
    assert record["drones"] == {"0": 10, "1": 11, "2": 12}
    report = json.loads((out / "report.json").read_text())
    assert report["success"]
    flight = np.load(out / "sitl" / "flight.npz")
    assert flight["pos_m"][0, :, :2] == pytest.approx(np.array(STARTS), abs=0.02)  # spawned where declared
    assert json.loads((out / "drone_0.json").read_text())["policy"] == "baseline"
    path.write_text(yaml.safe_dump({**FLEET, "min_vehicles": 2}))  # other bytes: not rehearsed
    assert passed_rehearsal(load_fleet(path)) is None


def test_a_rehearsal_flies_one_policy(tmp_path):
    data = {**FLEET, "types": {"all": {"policy": "baseline"}, "other": {"policy": "chain"}}}
    data["vehicles"] = [dict(v) for v in FLEET["vehicles"]]
    data["vehicles"][2]["type"] = "other"
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="one policy"):
        rehearsal_options(load_fleet(path), tmp_path / "run", 60.0)
