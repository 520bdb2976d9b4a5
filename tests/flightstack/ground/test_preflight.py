"""Preflight of a six-vehicle fleet against SITL vehicles over real MAVLink (unmodified MAVSDK, one instance per
vehicle): five SITL vehicles spawned at their declared starts, one with a nearly empty battery, and a sixth
whose link never answers. Unchecked, every connected vehicle fails on the PX4 parameters and the geofence the
file wants; with `--set-params --upload-geofence` the four healthy ones pass, and the file's failure policy
decides who flies."""

from __future__ import annotations

import asyncio
import dataclasses
import json
from pathlib import Path

import pytest
import yaml

from flightstack.cli import main
from flightstack.ground.fleet import parse_fleet
from flightstack.ground.preflight import decide, preflight
from sim_bullet.sitl import SitlConfig, SitlServer
from tests.support import free_udp_ports

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]
STARTS = [(-4.2, -0.9), (-4.2, 0.0), (-4.2, 0.9), (-3.0, -0.9), (-3.0, 0.0), (-3.0, 0.9)]
LOW_BATTERY, NO_LINK = 3, 5


@pytest.fixture(scope="module")
def fleet_and_vehicles(tmp_path_factory):
    ports = free_udp_ports(6)
    data = yaml.safe_load((ROOT / "docs" / "fleet-example.yaml").read_text())
    data["types"]["all"]["policy"] = str(ROOT / "policies" / "swarm-v3" / "swarm-v3.onnx")
    data["vehicles"] = [
        {"id": k, "link": f"udpin://127.0.0.1:{ports[k]}", "sysid": k + 1, "start_m": [*STARTS[k], 0.0]}
        for k in range(6)
    ]
    data["preflight"]["timeout_s"] = 2.0
    path = tmp_path_factory.mktemp("fleet") / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    soc = tuple(0.1 if k == LOW_BATTERY else 1.0 for k in range(5))
    config = SitlConfig(
        vehicles=5, scenario="demo", gcs_port=None, offboard_ports=tuple(ports[:5]), spawn_m=tuple(STARTS[:5]),
        battery_soc=soc,
    )  # fmt: skip
    with SitlServer(config) as server:
        server.start()
        yield path, server


def test_an_unprepared_fleet_fails_on_its_parameters_and_geofence(fleet_and_vehicles):
    path, _ = fleet_and_vehicles
    fleet = parse_fleet(yaml.safe_load(path.read_text()), path)
    lines: list[str] = []
    report = asyncio.run(preflight(fleet, progress=lines.append))
    assert not report.go and report.flying == []
    assert len(lines) == 6 and all(line.startswith("vehicle ") for line in lines)  # one progress line each
    for vehicle in report.vehicles:
        checks = {c.name: c for c in vehicle.checks}
        if vehicle.id == NO_LINK:
            assert checks["link"].verdict == "fail" and checks["parameters"].verdict == "skip"
            continue
        assert checks["link"].verdict == checks["heartbeat"].verdict == "pass"
        assert checks["pose"].verdict == "pass" and checks["estimator"].verdict == "pass"
        assert checks["parameters"].verdict == "fail" and "COM_OBL_RC_ACT=0" in checks["parameters"].value
        assert checks["geofence"].verdict == "fail"  # nothing uploaded yet
        assert checks["clock offset"].verdict == "skip"


def test_a_dead_link_and_a_low_battery_are_excluded_and_four_fly(fleet_and_vehicles, capsys):
    path, server = fleet_and_vehicles
    out = path.parent / "preflight.json"
    code = main(["fleet", "check", str(path), "--set-params", "--upload-geofence", "--json", "--out", str(out)])
    shown = json.loads(capsys.readouterr().out)
    assert code == 0 and shown == json.loads(out.read_text())
    assert shown["go"] and shown["flying"] == [0, 1, 2, 4]
    assert set(shown["excluded"]) == {str(LOW_BATTERY), str(NO_LINK)}
    assert "battery" in shown["excluded"][str(LOW_BATTERY)] and "link" in shown["excluded"][str(NO_LINK)]
    for row in shown["vehicles"]:
        checks = {c["name"]: c for c in row["checks"]}
        if row["id"] in (LOW_BATTERY, NO_LINK):
            assert not row["passed"]
            continue
        assert row["passed"] and checks["parameters"]["value"] == "all match"
        assert checks["geofence"]["value"] == "equal to the file's"
    assert [c["verdict"] for c in shown["fleet_checks"]] == ["pass"]  # the policy fits the swarm
    for vehicle in server.vehicles:  # what the vehicles now hold: PX4's fence and the file's parameters
        assert len(vehicle.missions.plans[1]) == 4 and vehicle.params.get("COM_OBL_RC_ACT") == 4
        assert vehicle.params.get("GF_ACTION") == 5  # land, as the file says

    # the same checks under the other failure policies
    fleet = parse_fleet(yaml.safe_load(path.read_text()), path)
    reports = asyncio.run(preflight(fleet, progress=lambda _: None)).vehicles
    strict = decide(dataclasses.replace(fleet, on_vehicle_failure="abort_all"), reports)
    assert not strict.go and strict.flying == [] and "abort_all" in strict.reason
    too_few = decide(dataclasses.replace(fleet, min_vehicles=5), reports)
    assert not too_few.go and "min_vehicles is 5" in too_few.reason
