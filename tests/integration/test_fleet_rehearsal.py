"""A fleet file rehearsed in SITL end to end: `flightstack fleet rehearse` flies three vehicles from the file's
declared starts with its PX4 parameters, mission and policy (one onboard process per vehicle, as the demo).
Mid-mission one onboard process is killed (SIGKILL): the ground station lands its vehicle through its own
link at once, and the rehearsal is recorded as failed against the file's SHA-256 (a follower was lost)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import yaml

from flightstack.cli import main
from flightstack.config import ConfigError
from flightstack.ground.fleet import load_fleet
from flightstack.ground.rehearsal import passed_rehearsal, read_records, rehearsal_options
from sim_bullet.sitl.server import read_journal

STARTS = [(-3.0, -0.5), (-3.0, 0.5), (-3.8, 0.0)]
FLEET = {
    "fleet": 1,
    "swarm": "rehearsal",
    "origin": {"latitude_deg": 47.397742, "longitude_deg": 8.545594, "altitude_m": 488.0},
    "mission": {"scenario": "demo", "waypoints_m": [[-2.0, 0.0, 1.0], [-1.0, 0.0, 1.0]]},
    "types": {"all": {"policy": "baseline", "px4_params": {"COM_OF_LOSS_T": 0.8}}},
    "vehicles": [
        {"id": 10 + k, "link": f"udpin://0.0.0.0:{24540 + k}", "sysid": k + 1, "start_m": [*start, 0.0]}
        for k, start in enumerate(STARTS)
    ],
}


def kill_drone_in_the_mission(out, drone: int, killed: dict) -> None:
    """SIGKILL drone `drone`'s onboard process once its vehicle is flying the mission (airborne and on its
    way east of its start), as a crashed companion computer would end it."""
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        journal = out / "sitl" / "flight.jsonl"
        if journal.is_file():
            with contextlib.suppress(ValueError, KeyError, OSError):
                pos = read_journal(journal)["pos_m"]
                if len(pos) and pos[-1, drone, 2] > 0.8 and pos[-1, drone, 0] - STARTS[drone][0] > 0.4:
                    found = subprocess.run(["pgrep", "-f", f"flightstack.onboard --config {out}/drone_{drone}.json"],
                                           capture_output=True, text=True).stdout.split()  # fmt: skip
                    if found:
                        os.kill(int(found[0]), signal.SIGKILL)
                        killed["tick"] = len(pos)
                        return
        time.sleep(0.2)


def test_a_rehearsal_from_the_declared_starts_lands_an_orphaned_vehicle_and_records_the_failure(tmp_path, capsys):
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(FLEET))
    fleet = load_fleet(path)
    assert passed_rehearsal(fleet) is None
    out = tmp_path / "run"
    killed: dict = {}
    killer = threading.Thread(target=kill_drone_in_the_mission, args=(out, 1, killed), daemon=True)
    killer.start()
    assert main(["fleet", "rehearse", str(path), "--out", str(out), "--json"]) == 1  # a follower lost: no pass
    shown = json.loads(capsys.readouterr().out)
    assert shown["sha256"] == fleet.sha256 and shown["passed"] is False and shown["report"]["success"] is False
    killer.join(timeout=5.0)
    assert "tick" in killed, "drone 1 was never seen flying the mission"
    record = read_records(fleet)[fleet.sha256]
    assert record["passed"] is False and record["run"] == str(out.resolve())
    assert record["drones"] == {"0": 10, "1": 11, "2": 12}
    assert passed_rehearsal(fleet) is None
    report = json.loads((out / "report.json").read_text())
    assert report["failures"] == ["followers lost: [1]"]
    orphan = report["orphans"]["1"]
    assert orphan["exit_code"] == -signal.SIGKILL and orphan["result"] == "accepted"
    assert orphan["land_accepted_after_s"] < 2.0  # the landing begins at once, not after a failsafe
    flight = np.load(out / "sitl" / "flight.npz")
    assert flight["pos_m"][0, :, :2] == pytest.approx(np.array(STARTS), abs=0.02)  # spawned where declared
    after = flight["pos_m"][killed["tick"] :, 1, 2]
    on_ground = int(np.argmax(after < 0.05))
    assert on_ground > 0 and flight["alive"][-1, 1]  # landed, not crashed
    assert flight["t_s"][killed["tick"] + on_ground] - flight["t_s"][killed["tick"]] < 6.0  # 1 m at the land speed
    assert json.loads((out / "drone_0.json").read_text())["policy"] == "baseline"


def test_only_a_passed_rehearsal_of_the_same_bytes_counts(tmp_path):
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(FLEET))
    fleet = load_fleet(path)
    (tmp_path / "rehearsals.json").write_text(json.dumps({fleet.sha256: {"passed": True, "run": "r"}}))
    assert passed_rehearsal(fleet) == {"passed": True, "run": "r"}
    path.write_text(yaml.safe_dump({**FLEET, "min_vehicles": 2}))  # other bytes: not rehearsed
    assert passed_rehearsal(load_fleet(path)) is None
    (tmp_path / "rehearsals.json").write_text("[1, 2]")
    with pytest.raises(ConfigError, match="rehearsal record"):
        passed_rehearsal(fleet)


def test_a_rehearsal_flies_one_policy(tmp_path):
    data = {**FLEET, "types": {"all": {"policy": "baseline"}, "other": {"policy": "chain"}}}
    data["vehicles"] = [dict(v) for v in FLEET["vehicles"]]
    data["vehicles"][2]["type"] = "other"
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="one policy"):
        rehearsal_options(load_fleet(path), tmp_path / "run", 60.0)
