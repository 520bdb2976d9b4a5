"""A fleet in flight loses a companion computer, then its ground station, then an operator e-stops it: SITL
vehicles over real MAVLink and Zenoh, the launcher and the e-stop as the separate processes they are on a
real ground station.

Four vehicles (two `local`, two `remote`, started apart as companion computers would) fly a fleet file whose
`ground_station_lost` says `finish`. Once the mission is under way, one remote onboard process is killed
(SIGKILL): the ground station sees its control session go and lands its vehicle through its own link. Then
`flightstack fleet fly` itself is killed: the local drones see their parent gone, the remote one its clock
exchanges unanswered, and the three fly on. Past the route's second waypoint, `flightstack fleet estop`, run
from another process over the vehicles' own links, lands them: every vehicle confirms within half a second,
and every onboard process ends its flight with the landing PX4 flies (exit 0), without taking the vehicle
back into offboard.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from flightstack.cli import main
from flightstack.ground.processes import Child
from flightstack.ports import free_ports, free_udp_range
from sim_bullet.sitl.server import read_journal
from tests.support import wait_for_sitl

STARTS = [(-3.0, -0.5), (-3.0, 0.5), (-3.8, 0.0), (-3.8, 1.0)]
REMOTE, CRASHED = 2, 3  # both remote; the second one's companion computer dies in flight
WAYPOINTS = [[-2.2, 0.0, 1.0], [-1.4, 0.0, 1.0], [1.6, 0.0, 1.0]]


def _fleet(folder: Path, onboard_base: int, gcs_base: int) -> Path:
    *mesh, control = free_ports(len(STARTS) + 1)
    vehicles = [
        {
            "id": k, "sysid": k + 1, "start_m": [*start, 0.0],
            "link": f"udpin://127.0.0.1:{gcs_base + k}", "onboard_link": f"udpin://127.0.0.1:{onboard_base + k}",
            "onboard": "remote" if k in (REMOTE, CRASHED) else "local",
            "zenoh": {"listen": [f"tcp/127.0.0.1:{mesh[k]}"], "connect": [f"tcp/127.0.0.1:{p}" for p in mesh[:k]]},
        }
        for k, start in enumerate(STARTS)
    ]  # fmt: skip
    data = {
        "fleet": 1,
        "swarm": "orphans",
        "origin": {"latitude_deg": 47.397742, "longitude_deg": 8.545594, "altitude_m": 488.0},
        "mission": {"scenario": "demo", "waypoints_m": WAYPOINTS},
        "types": {"all": {"policy": "baseline"}},
        "vehicles": vehicles,
        "preflight": {"timeout_s": 2.0},
        "ground_station": {"listen": [f"tcp/127.0.0.1:{control}"], "address": f"tcp/127.0.0.1:{control}"},
        "ground_station_lost": {"action": "finish", "timeout_s": 1.0},
    }
    path = folder / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _journal(folder: Path):
    try:
        return read_journal(folder / "sitl" / "flight.jsonl")
    except (OSError, ValueError):
        return None


def _wait_for(folder: Path, what: str, check, timeout_s: float, *children: Child):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        journal = _journal(folder)
        if journal is not None and len(journal["t_s"]) and check(journal["pos_m"][-1]):
            return journal
        for child in children:
            assert child.running, f"{child.name} ended ({child.returncode}) before {what}:\n{child.tail(20)}"
        time.sleep(0.2)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def test_a_fleet_that_loses_its_ground_station_flies_on_and_an_estop_lands_it(tmp_path):
    onboard_base = free_udp_range(8)
    gcs_base = onboard_base + 4
    path = _fleet(tmp_path, onboard_base, gcs_base)
    command = [sys.executable, "-m", "sim_bullet.cli", "sitl", "--vehicles", "4", "--scenario", "demo",
               "--offboard-port", str(onboard_base), "--gcs-port-base", str(gcs_base),
               *[f"--spawn={e!r},{n!r}" for e, n in STARTS], "--out", str(tmp_path / "sitl")]  # fmt: skip
    sitl = Child("sitl", command, tmp_path / "sitl.log")
    children = [sitl]
    try:
        wait_for_sitl(tmp_path / "sitl" / "flight.jsonl", sitl)
        assert main(["fleet", "configs", str(path), "--out", str(tmp_path / "configs"),
                     "--log-dir", str(tmp_path / "remote")]) == 0  # fmt: skip
        (tmp_path / "remote").mkdir()
        remote, crashing = (
            Child(f"remote onboard {k}", [sys.executable, "-m", "flightstack.onboard", "--config",
                                          str(tmp_path / "configs" / f"drone_{k}.json")], tmp_path / f"remote_{k}.log")
            for k in (REMOTE, CRASHED)
        )  # fmt: skip
        children += [remote, crashing]
        run = tmp_path / "run"
        fly = Child("fleet fly", [sys.executable, "-m", "flightstack.cli", "fleet", "fly", str(path), "--out", str(run),
                                  "--no-rehearsal", "--yes", "--set-params", "--normal-priority"],
                    tmp_path / "fly.log")  # fmt: skip
        children.append(fly)

        # the mission under way: everyone up, the leader half a metre east of its start; then one companion
        # computer dies, and the ground station lands its vehicle through its own link
        under_way = lambda p: p[:, 2].min() > 0.8 and p[0, 0] > STARTS[0][0] + 0.5  # noqa: E731
        journal = _wait_for(tmp_path, "the mission under way", under_way, 90.0, sitl, remote, crashing, fly)
        crashing.process.kill()
        crashed_at, crashed_z = time.monotonic(), journal["pos_m"][-1, CRASHED, 2]
        _wait_for(tmp_path, "the orphan's landing", lambda p: p[CRASHED, 2] < crashed_z - 0.05, 10.0, sitl, remote, fly)
        orphan_descending_s = time.monotonic() - crashed_at
        _wait_for(tmp_path, "the orphan on the ground", lambda p: p[CRASHED, 2] < 0.1, 15.0, sitl, remote, fly)
        assert f"drone {CRASHED} (vehicle {CRASHED}): its remote onboard process is gone" in fly.tail(40)
        # then the ground station dies without a word
        fly.process.kill()
        fly.wait(5.0)
        killed_at = time.monotonic()
        # they fly on without it, past the route's second waypoint
        journal = _wait_for(tmp_path, "the second waypoint without the ground station",
                            lambda p: p[:, 0].max() > WAYPOINTS[1][0], 60.0, sitl, remote)  # fmt: skip
        assert journal["pos_m"][-1, :CRASHED, 2].min() > 0.5, "a drone came down without the ground station"
        flew_on_s = time.monotonic() - killed_at

        # the operator's e-stop, from another process over the vehicles' own links
        estop = subprocess.run([sys.executable, "-m", "flightstack.cli", "fleet", "estop", str(path), "--json"],
                               capture_output=True, text=True, timeout=60)  # fmt: skip
        assert estop.returncode == 0, estop.stderr
        statuses = json.loads(estop.stdout)
        assert all(s["confirmed"] for s in statuses) and len(statuses) == 4
        assert max(s["confirmed_after_s"] for s in statuses) < 0.5
        assert remote.wait(30.0), "the remote onboard process did not end after the e-stop"
        summaries = [run / "drone_0.summary.json", run / "drone_1.summary.json",
                     tmp_path / "remote" / f"drone_{REMOTE}.summary.json"]  # fmt: skip
        deadline = time.monotonic() + 30.0  # the local ones, orphaned, end by themselves
        while not all(p.exists() for p in summaries) and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        for child in reversed(children):
            child.end(signal.SIGTERM, grace_s=30.0)
    for k, summary_path in enumerate(summaries):
        assert summary_path.exists(), f"drone {k} wrote no summary"
        summary = json.loads(summary_path.read_text())
        assert summary["exit_code"] == 0 and summary["phase"] == "landed", (k, summary["error"])
        assert "LAND" in summary["landed_by"]  # PX4's landing, on the operator's word, seen to the ground
    assert remote.returncode == 0
    logs = [run / "drone_0.jsonl", run / "drone_1.jsonl", tmp_path / "remote" / f"drone_{REMOTE}.jsonl"]
    for k, log in enumerate(logs):
        events = [json.loads(line) for line in log.read_text().splitlines() if '"ground_station_lost"' in line]
        assert events and events[0]["action"] == "finish", k
        # a local drone sees its parent gone at once; the remote one its clock exchanges unanswered
        assert ("answer from the ground station" if k == REMOTE else "started this one is gone") in events[0]["why"]
    final = read_journal(tmp_path / "sitl" / "flight.jsonl")["pos_m"][-1]
    assert final[:, 2].max() < 0.1  # all four on the ground
    assert np.isfinite(final).all()
    assert orphan_descending_s < 2.5  # detected, the landing accepted and begun
    print(f"\nfleet failsafes: the orphan descending {orphan_descending_s:.2f} s after its process died; flew on "
          f"{flew_on_s:.1f} s without the ground station to the second waypoint; e-stop confirmed after "
          f"{max(s['confirmed_after_s'] for s in statuses):.3f} s")  # fmt: skip
