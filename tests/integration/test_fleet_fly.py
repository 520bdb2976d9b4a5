"""`flightstack fleet fly` against SITL vehicles standing in for real ones, over real MAVLink and Zenoh.

The fleet file names six vehicles. The SITL (a process of its own, on the wall clock) serves five, each with
two links as a real vehicle has: its onboard link and its own ground-station link (a telemetry radio each).
Vehicle 3 has a nearly empty battery, vehicle 5's link never answers, vehicle 4 is `remote`: its onboard
process is started apart from the launcher from the config `fleet configs` wrote, as a companion computer
would run it. Under `abort_all` nobody takes off and the remote drone stands down; under `exclude` the four
others fly the mission with a staged take-off, and land.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flightstack.cli import main
from flightstack.ground.processes import Child
from flightstack.ports import free_ports, free_udp_range
from sim_bullet.sitl.server import read_journal
from tests.support import wait_for_sitl

STARTS = [(-3.0, -0.5), (-3.0, 0.5), (-3.8, 0.0), (-3.8, 1.0), (-3.8, -1.0), (-2.2, 1.2)]
LOW_BATTERY, REMOTE, NO_LINK = 3, 4, 5
WAYPOINTS = [[-2.0, 0.0, 1.0], [-1.0, 0.2, 1.0]]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The fleet file and the SITL serving its vehicles 0..4 (5 has no vehicle behind its link)."""
    folder = tmp_path_factory.mktemp("fleet")
    onboard_base = free_udp_range(12)  # 6 onboard links, then 6 ground-station links
    gcs_base = onboard_base + 6
    *mesh, control = free_ports(7)
    vehicles = []
    for k, start in enumerate(STARTS):
        vehicles.append({
            "id": 20 + k, "sysid": k + 1, "start_m": [*start, 0.0],
            "link": f"udpin://127.0.0.1:{gcs_base + k}", "onboard_link": f"udpin://127.0.0.1:{onboard_base + k}",
            "onboard": "remote" if k == REMOTE else "local",
            "zenoh": {"listen": [f"tcp/127.0.0.1:{mesh[k]}"], "connect": [f"tcp/127.0.0.1:{p}" for p in mesh[:k]]},
        })  # fmt: skip
    data = {
        "fleet": 1,
        "swarm": "flyers",
        "origin": {"latitude_deg": 47.397742, "longitude_deg": 8.545594, "altitude_m": 488.0},
        "mission": {"scenario": "demo", "waypoints_m": WAYPOINTS},
        "types": {"all": {"policy": "baseline", "px4_params": {"COM_OF_LOSS_T": 0.8}}},
        "vehicles": vehicles,
        "preflight": {"timeout_s": 2.0},
        "min_vehicles": 3,
        "ground_station": {"listen": [f"tcp/127.0.0.1:{control}"], "address": f"tcp/127.0.0.1:{control}"},
        "takeoff": {"stage_size": 2, "stage_interval_s": 2.0},
    }
    command = [sys.executable, "-m", "sim_bullet.cli", "sitl", "--vehicles", "5", "--scenario", "demo",
               "--offboard-port", str(onboard_base), "--gcs-port-base", str(gcs_base), "--battery-soc", "1,1,1,0.1,1",
               *[f"--spawn={e!r},{n!r}" for e, n in STARTS[:5]], "--out", str(folder / "sitl")]  # fmt: skip
    sitl = Child("sitl", command, folder / "sitl.log")
    try:
        wait_for_sitl(folder / "sitl" / "flight.jsonl", sitl)
        yield folder, data, sitl
    finally:
        sitl.end(signal.SIGTERM, grace_s=30.0)


def _write(folder: Path, data: dict, name: str) -> Path:
    path = folder / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _start_remote(folder: Path, path: Path, tag: str) -> Child:
    """The remote vehicle's onboard process, from the config `fleet configs` writes, started apart."""
    configs = folder / f"configs-{tag}"
    assert main(["fleet", "configs", str(path), "--out", str(configs), "--log-dir", str(folder / f"remote-{tag}")]) == 0
    (folder / f"remote-{tag}").mkdir(exist_ok=True)
    config = configs / f"drone_{REMOTE}.json"
    assert json.loads(config.read_text())["await_launch"] is True
    return Child("remote", [sys.executable, "-m", "flightstack.onboard", "--config", str(config)],
                 folder / f"remote-{tag}.log")  # fmt: skip


def test_under_abort_all_nobody_takes_off_and_the_remote_drone_stands_down(fleet, capsys):
    folder, data, sitl = fleet
    path = _write(folder, {**data, "on_vehicle_failure": "abort_all"}, "strict.yaml")
    remote = _start_remote(folder, path, "strict")
    capsys.readouterr()  # what `fleet configs` printed
    try:
        out = folder / "strict-run"
        code = main(["fleet", "fly", str(path), "--out", str(out), "--no-rehearsal", "--yes", "--set-params",
                     "--normal-priority", "--json"])  # fmt: skip
        printed = capsys.readouterr()
        assert code == 1 and "nobody takes off" in printed.err  # the progress on stderr, the report on stdout
        assert json.loads(printed.out) == json.loads((out / "fleet_report.json").read_text())
        assert remote.wait(15.0) and remote.returncode == 0
    finally:
        remote.end()
    summary = json.loads((folder / "remote-strict" / f"drone_{REMOTE}.summary.json").read_text())
    assert summary["phase"] == "stood_down" and summary["airborne_at_s"] is None
    report = json.loads((out / "fleet_report.json").read_text())
    assert not report["success"] and report["flew"] == {} and report["launch"] is None
    assert set(report["excluded"]) == {str(20 + LOW_BATTERY), str(20 + NO_LINK)}
    assert sitl.running


def test_four_vehicles_fly_the_mission_with_a_staged_takeoff_and_land(fleet, capsys):
    folder, data, _ = fleet
    path = _write(folder, data, "fleet.yaml")
    assert main(["fleet", "fly", str(path), "--out", str(folder / "refused")]) == 1  # never rehearsed
    assert "no passed rehearsal" in capsys.readouterr().err
    remote = _start_remote(folder, path, "fly")
    out = folder / "run"
    try:
        started = time.monotonic()
        code = main(["fleet", "fly", str(path), "--out", str(out), "--no-rehearsal", "--yes", "--set-params",
                     "--normal-priority"])  # fmt: skip
        wall_s = time.monotonic() - started
        printed = capsys.readouterr().out
        assert remote.wait(30.0), "the remote onboard process did not end after the landing"
    finally:
        remote.end()
    report = json.loads((out / "fleet_report.json").read_text())
    assert code == 0, (report, printed[-3000:])
    assert report["success"] and report["outcome"] == "mission finished"
    assert report["flew"] == {"0": 20, "1": 21, "2": 22, "4": 24}  # drone k: the k-th enabled vehicle
    assert set(report["excluded"]) == {"23", "25"}
    assert "battery" in report["excluded"]["23"] and "link" in report["excluded"]["25"]
    assert report["landed_by_ground_station"] == {}
    timeline = report["timeline_s"]  # after the first take-off: the second stage, climb and mesh, then the go
    assert 2.0 < timeline["go"] < timeline["mission_finished"]
    assert report["launch"] == {"members": [0, 1, 2, 4], "leader": 0, "stage_size": 2, "stage_interval_s": 2.0}
    assert all(d["phase"] == "landed" for d in report["drones"].values())
    assert report["drones"]["4"]["onboard"] == "remote"
    # at the launch every drone's clock was known within the file's bound and each heard the three others
    standby = report["standby"]
    assert set(standby) == {"0", "1", "2", "4"}
    for k, row in standby.items():
        assert 0.0 <= row["clock_bound_ms"] <= 20.0
        assert {0, 1, 2, 4} - {int(k)} <= set(row["hears"])
    # the staged take-off: drones 2 and 4 left the ground the interval after 0 and 1 (the SITL's own record)
    journal = read_journal(folder / "sitl" / "flight.jsonl")
    up = journal["pos_m"][:, :, 2] > 0.2
    lifted = [float(journal["t_s"][np.argmax(up[:, i])]) if up[:, i].any() else None for i in range(5)]
    assert lifted[LOW_BATTERY] is None  # excluded: never left the ground
    assert min(lifted[2], lifted[4]) - max(lifted[0], lifted[1]) > 1.5, lifted
    # every flown vehicle reached the last waypoint's neighbourhood and is back on the ground
    pos = journal["pos_m"]
    assert pos[-1, [0, 1, 2, 4], 2].max() < 0.1
    assert pos[:, 0, 0].max() > WAYPOINTS[-1][0] - 0.3  # the leader flew the route to its end
    print(f"\nfleet fly: 4 of 6 vehicles, preflight {report['preflight_s']} s, whole flight {wall_s:.1f} s")
