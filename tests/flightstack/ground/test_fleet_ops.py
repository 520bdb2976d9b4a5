"""Whole-fleet status, land and e-stop over every vehicle's own MAVLink link (unmodified MAVSDK), against SITL
vehicles in flight: the e-stop is confirmed by every vehicle and they land; a vehicle whose link never answers
is reported unreached (exit 1); `--kill` cuts the motors, and without a terminal it needs `--yes`."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest
import yaml

from flightstack.cli import main
from flightstack.ground.fleet import parse_fleet
from flightstack.ground.fleet_ops import connected
from sim_bullet.sitl import SitlConfig, SitlServer
from tests.support import free_udp_ports, wait_until

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]
STARTS = [(-4.2, -0.9), (-4.2, 0.0), (-4.2, 0.9), (-3.0, 0.0)]


def fleet_file(tmp_path: Path, ports: list[int], vehicles: int) -> Path:
    data = yaml.safe_load((ROOT / "docs" / "fleet-example.yaml").read_text())
    data["types"] = {"all": {"policy": "baseline"}}
    data["vehicles"] = [
        {"id": k, "link": f"udpin://127.0.0.1:{ports[k]}", "sysid": k + 1, "start_m": [*STARTS[k], 0.0]}
        for k in range(vehicles)
    ]
    data["min_vehicles"] = 1
    data["preflight"]["timeout_s"] = 3.0
    path = tmp_path / f"fleet-{vehicles}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


async def take_off(path: Path) -> None:
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    fleet = parse_fleet(yaml.safe_load(path.read_text()), path)

    async def fly(system):  # plugins must not outlive the connection's Mavsdk instance
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        await wait_until(telemetry.health_all_ok, bool, 5.0, "health")
        await action.arm()
        await action.takeoff()
        await wait_until(telemetry.in_air, bool, 10.0, "in the air")

    async def one(vehicle):
        async with connected(vehicle, 5.0) as system:
            await fly(system)

    await asyncio.gather(*(one(v) for v in fleet.enabled))


def test_estop_lands_every_vehicle_in_flight_and_kill_needs_a_confirmation(tmp_path, capsys, monkeypatch):
    ports = free_udp_ports(4)
    config = SitlConfig(
        vehicles=3, scenario="demo", gcs_port=None, offboard_ports=tuple(ports[:3]), spawn_m=tuple(STARTS[:3])
    )
    with SitlServer(config) as server:
        server.start()
        three = fleet_file(tmp_path, ports, 3)
        asyncio.run(take_off(three))
        assert all(not v.commander.landed for v in server.vehicles)

        assert main(["fleet", "estop", str(three), "--json"]) == 0
        stopped = json.loads(capsys.readouterr().out)
        assert [s["confirmed"] for s in stopped] == [True, True, True]
        assert all(s["mode"] == "LAND" for s in stopped)
        assert all(v.commander.mode.name == "AUTO_LAND" for v in server.vehicles)

        assert main(["fleet", "status", str(three), "--json"]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert [s["id"] for s in shown] == [0, 1, 2] and all(s["reached"] for s in shown)
        for s, vehicle in zip(shown, server.vehicles, strict=True):
            assert s["position_m"][:2] == pytest.approx(list(vehicle.view.position_m[:2]), abs=0.05)

        # a fourth vehicle whose link never answers: reported, exit 1, the others still answered
        four = fleet_file(tmp_path, ports, 4)
        assert main(["fleet", "land", str(four), "--json", "--timeout", "2"]) == 1
        landed = json.loads(capsys.readouterr().out)
        assert [s["reached"] for s in landed] == [True, True, True, False]
        assert all(s["confirmed"] for s in landed[:3]) and "no autopilot" in landed[3]["error"]

        # --kill: refused without a terminal unless confirmed, then motors off
        monkeypatch.setattr("sys.stdin.isatty", lambda: False)
        assert main(["fleet", "estop", "--kill", str(three)]) == 2
        assert "--yes" in capsys.readouterr().err
        deadline = time.monotonic() + 15.0
        while not all(v.commander.landed and not v.commander.armed for v in server.vehicles):
            assert time.monotonic() < deadline, "the vehicles did not land and disarm"
            time.sleep(0.1)
        asyncio.run(take_off(three))  # in the air again, to be killed
        assert main(["fleet", "estop", "--kill", "--yes", str(three), "--json"]) == 0
        killed = json.loads(capsys.readouterr().out)
        assert all(s["confirmed"] and not s["armed"] for s in killed)
        assert all(not v.commander.armed for v in server.vehicles)
