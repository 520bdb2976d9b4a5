"""Unmodified MAVSDK 4 flies PX4 missions on a SITL vehicle: upload, fly with MissionProgress to the last item,
pause and resume, download back equal; a geofence uploaded and a breach answered with GF_ACTION; goto_location
(DO_REPOSITION) flown to its target at its altitude; MAVLink FTP lists and reads the component metadata, and
MAVSDK's component-metadata plugin fetches the parameter metadata through it. One lockstep SITL world driven
at 3x simulated time on a background thread, on a free UDP port chosen at run time."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.component_metadata import ComponentMetadataAsync, ComponentMetadataError, MetadataType  # noqa: E402
from mavsdk.asyncio.plugins.ftp import FilesystemEntry, FtpAsync  # noqa: E402
from mavsdk.asyncio.plugins.geofence import Circle, FenceType, GeofenceAsync, GeofenceData, Point, Polygon  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

from sim_bullet.sitl import SitlConfig, SitlServer  # noqa: E402
from tests.support import free_udp_ports, wait_until  # noqa: E402

NO_OBSTACLES = {"arena.obstacles": None, "sensors.noise": False}
SPEED_UP = 3  # simulated seconds per wall second


def _item(origin, enu, altitude_m, **fields) -> MissionItem:
    lat, lon, _ = origin.to_global(np.array([enu[0], enu[1], 0.0]))
    defaults = {"speed_m_s": 0.8, "is_fly_through": False, "acceptance_radius_m": 0.1}
    return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=altitude_m, **{**defaults, **fields})


async def _mission_flight(port: int, server: SitlServer) -> dict:
    origin = server.config.origin
    vehicle = server.vehicles[0]
    start = vehicle.view.position_m.copy()
    out: dict = {"start": start}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(10.0)
        assert system is not None, "no autopilot discovered"
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        mission, geofence, param = MissionAsync(system), GeofenceAsync(system), ParamAsync(system)
        await wait_until(telemetry.health_all_ok, bool, 5.0, "health all ok")

        legs = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]  # east, north of the start
        items = [_item(origin, start[:2] + leg, 1.0) for leg in legs[:-1]]
        items[0].vehicle_action = MissionItem.VehicleAction.TAKEOFF
        items[2].loiter_time_s = 1.0
        items.append(_item(origin, start[:2] + legs[-1], 0.0, vehicle_action=MissionItem.VehicleAction.LAND))
        plan = MissionPlan(items)
        await mission.upload_mission(plan)
        out["uploaded"] = list(vehicle.missions.plans[0])
        downloaded = await mission.download_mission()
        out["plan"], out["downloaded"] = plan, downloaded

        await action.arm()
        await mission.start_mission()
        await wait_until(mission.mission_progress, lambda p: p.current >= 2, 20.0, "second waypoint")
        await mission.pause_mission()
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 3.0, "paused: hold")
        # it brakes (overshooting the point where it was paused, then back to it) and settles: two seconds of
        # simulated time, then it stays where it is for one more (a busy host steps the world slower than the
        # wall, so both are measured on the simulation's clock)
        held_s = server.sim_time_s
        await wait_until(lambda: asyncio.sleep(0, server.sim_time_s), lambda t: t >= held_s + 2.0, 20.0, "settled")
        paused_at, paused_s = vehicle.view.position_m.copy(), server.sim_time_s
        await wait_until(lambda: asyncio.sleep(0, server.sim_time_s), lambda t: t >= paused_s + 1.0, 10.0, "1 s held")
        out["paused_drift_m"] = float(np.linalg.norm(vehicle.view.position_m - paused_at))
        out["paused_progress"] = await mission.mission_progress()
        await mission.start_mission()
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.MISSION, 3.0, "resumed: mission")
        await wait_until(mission.is_mission_finished, bool, 30.0, "mission finished")
        out["final_progress"] = await mission.mission_progress()
        await wait_until(telemetry.armed, lambda armed: not armed, 15.0, "landed and disarmed")
        out["landed_at"] = vehicle.view.position_m.copy()
        out["last_item_enu"] = start[:2] + legs[-1]

        # the geofence: an inclusion square of 2 m around the mission, an exclusion circle off its corner
        corners = [(-0.5, -0.5), (1.5, -0.5), (1.5, 1.5), (-0.5, 1.5)]
        square = [Point(*origin.to_global(np.array([*(start[:2] + c), 0.0]))[:2]) for c in corners]
        centre = Point(*origin.to_global(np.array([*(start[:2] + (1.3, 1.3)), 0.0]))[:2])
        fence = GeofenceData([Polygon(square, FenceType.INCLUSION)], [Circle(centre, 0.15, FenceType.EXCLUSION)])
        await geofence.upload_geofence(fence)
        out["fence_items"] = len(vehicle.missions.plans[1])
        await param.set_param_int("GF_ACTION", 3)  # return
        await action.set_takeoff_altitude(1.0)
        await action.arm()
        await action.takeoff()
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 10.0, "hold after takeoff")

        # DO_REPOSITION inside the fence: flown to the target at the given altitude
        target_enu = np.array([start[0] + 0.5, start[1] + 1.0])
        lat, lon, _ = origin.to_global(np.array([*target_enu, 0.0]))
        amsl = origin.altitude_m + start[2] + 1.3
        await action.goto_location(lat, lon, amsl, 0.0)
        await wait_until(
            lambda: asyncio.sleep(0, vehicle.view.position_m.copy()),
            lambda p: np.linalg.norm(p - [*target_enu, start[2] + 1.3]) < 0.08,
            10.0,
            "reposition target",
        )
        out["reposition_mode"] = await telemetry.flight_mode()
        out["breaches_before"] = vehicle.commander.fence_breaches

        # then out of the fence: the breach is reported and GF_ACTION (return) taken
        lat, lon, _ = origin.to_global(np.array([start[0] + 2.0, start[1] + 0.5, 0.0]))
        await action.goto_location(lat, lon, amsl, 0.0)
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, 15.0, "geofence return")
        out["breach_at"] = vehicle.view.position_m.copy()
        health = vehicle._sys_status(vehicle.links[0])
        out["fence_healthy_in_breach"] = bool(health.onboard_control_sensors_health & (1 << 20))
        await wait_until(telemetry.armed, lambda armed: not armed, 25.0, "returned, landed and disarmed")
        out["returned_to"] = vehicle.view.position_m.copy()
        out["breaches"] = vehicle.commander.fence_breaches
    return out


async def _files(port: int, server: SitlServer, local_dir: str) -> dict:
    out: dict = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(10.0)
        assert system is not None, "no autopilot discovered"
        ftp = FtpAsync(system)
        t0 = time.monotonic()
        out["root"] = {e.name: e.entry_type for e in (await ftp.list_directory("/")).entries}
        out["extras"] = {e.name: e.size_bytes for e in (await ftp.list_directory("/etc/extras")).entries}
        async for _ in ftp.download("/etc/extras/component_general.json", local_dir, True):
            pass
        out["ftp_s"] = time.monotonic() - t0
        metadata = ComponentMetadataAsync(system)
        await metadata.request_autopilot_component()
        # polled, not subscribed: MAVSDK fetches the metadata on discovery too, and a subscription made after
        # that fetch completed never fires
        while "parameters" not in out:
            try:
                found = await metadata.get_metadata(1, MetadataType.PARAMETER)
            except ComponentMetadataError:
                await asyncio.sleep(0.1)
                continue
            out["parameters"] = json.loads(found.json_metadata)
    return out


def _fly_in_lockstep(coroutine_of, timeout_s: float, *args) -> dict:
    port = free_udp_ports(1)[0]
    config = SitlConfig(lockstep=True, offboard_ports=(port,), gcs_port=None, scenario_overrides=NO_OBSTACLES)
    with SitlServer(config) as server:
        server.start()
        stop = threading.Event()

        def drive() -> None:
            while not stop.is_set():
                server.step_world(SPEED_UP)
                time.sleep(server.tick_s)

        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        try:
            result = asyncio.run(asyncio.wait_for(coroutine_of(port, server, *args), timeout_s))
        finally:
            stop.set()
            driver.join(timeout=5.0)
        assert sum(server.vehicle_errors) == 0
        assert sum(link.stats.dropped for link in server.vehicles[0].links) == 0
        return result


def test_mavsdk_flies_pauses_resumes_and_downloads_a_mission_then_a_geofence_breach_returns():
    t0 = time.monotonic()
    flight = _fly_in_lockstep(_mission_flight, 120.0)
    start = flight["start"]
    # uploaded as PX4 stores it: the takeoff, two waypoints (with a speed change each), a loiter, a landing
    commands = [item.command for item in flight["uploaded"]]
    assert commands[0] == 22 and commands[-1] == 21 and commands.count(16) >= 2, commands
    # downloaded back equal
    plan, downloaded = flight["plan"].mission_items, flight["downloaded"].mission_items
    assert len(downloaded) == len(plan)
    for sent, got in zip(plan, downloaded, strict=True):
        assert got.latitude_deg == pytest.approx(sent.latitude_deg, abs=2e-7)
        assert got.longitude_deg == pytest.approx(sent.longitude_deg, abs=2e-7)
        assert got.relative_altitude_m == pytest.approx(sent.relative_altitude_m, abs=1e-3)
        assert got.vehicle_action == sent.vehicle_action and got.is_fly_through == sent.is_fly_through
        assert got.speed_m_s == pytest.approx(sent.speed_m_s, abs=1e-3)
    # paused in HOLD without drifting or losing its place; finished with progress at the last item
    assert flight["paused_drift_m"] < 0.05
    assert flight["paused_progress"].current >= 2
    final = flight["final_progress"]
    assert final.current == final.total == len(plan)
    # landed on the last item, within its acceptance radius
    landed = flight["landed_at"]
    assert np.hypot(*(landed[:2] - flight["last_item_enu"])) < 0.1
    # reposition: flown there in HOLD, no breach inside the fence
    assert flight["reposition_mode"] == FlightMode.HOLD
    assert flight["breaches_before"] == 0
    # the fence (4 vertices and a circle) breached once, east of the square, answered by a return home
    assert flight["fence_items"] == 5
    assert flight["breaches"] == 1
    assert flight["breach_at"][0] - start[0] > 1.5
    assert not flight["fence_healthy_in_breach"]
    assert np.hypot(*(flight["returned_to"][:2] - landed[:2])) < 0.15  # home: where it armed the second time
    print(f"\nMAVSDK mission, pause/resume, download, reposition and geofence return: {time.monotonic() - t0:.1f} s "
          f"(paused: {flight['paused_drift_m'] * 1000:.1f} mm in 1 s)")  # fmt: skip


def test_mavsdk_lists_and_reads_the_component_metadata_over_ftp(tmp_path):
    got = _fly_in_lockstep(_files, 60.0, str(tmp_path))
    assert got["root"]["etc"] == FilesystemEntry.EntryType.DIRECTORY
    assert {"component_general.json", "parameters.json"} <= set(got["extras"])
    downloaded = (tmp_path / "component_general.json").read_bytes()
    assert len(downloaded) == got["extras"]["component_general.json"]
    general = json.loads(downloaded)
    assert any(entry["type"] == 1 for entry in general["metadataTypes"])  # the parameter metadata
    listed = {p["name"] for p in got["parameters"]["parameters"]}
    assert {"GF_ACTION", "NAV_ACC_RAD", "MPC_XY_CRUISE", "COM_OF_LOSS_T"} <= listed
    assert got["ftp_s"] < 10.0  # answered, never left to a client's timeouts
