"""Three SITL vehicles at once, each flown by its own MAVSDK instance on its own offboard port, watched (and
commanded) by a fourth MAVSDK instance on the shared GCS port; the companion of vehicle 3 dies mid-offboard
and the vehicle fails safe to hold; vehicle 2 returns to launch, lands and disarms on its own."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from sim_bullet.sitl import SitlConfig, SitlServer
from tests.support import free_udp_ports, wait_until


async def _connect(port: int):
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await sdk.first_autopilot(10.0)
    assert system is not None, f"no autopilot on port {port}"
    return sdk, system


async def _take_off(system) -> None:
    telemetry, action = TelemetryAsync(system), ActionAsync(system)
    await wait_until(telemetry.health_all_ok, bool, 5.0, "healthy")
    await action.arm()
    await action.takeoff()
    await wait_until(telemetry.position_velocity_ned, lambda p: -p.position.down_m > 0.95, 10.0, "takeoff")


async def _mission(ports: list[int], gcs_port: int, server: SitlServer) -> dict:
    sdks = []
    try:
        gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        sdks.append(gcs)
        await gcs.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
        systems = []
        for port in ports:
            sdk, system = await _connect(port)
            sdks.append(sdk)
            systems.append(system)
        ids = [await s.get_system_id() for s in systems]
        deadline = time.monotonic() + 5.0
        while await gcs.system_count() < 3 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        watched = {await s.get_system_id(): s for s in await gcs.get_systems()}
        # plugins made once, up front: a fresh Telemetry reports defaults until its first messages arrive
        watched_telemetry = {sysid: TelemetryAsync(system) for sysid, system in watched.items()}

        await asyncio.gather(*(_take_off(s) for s in systems))

        # vehicle 2 flies east in offboard, then returns to launch
        home_2 = server.vehicles[1].commander.home_m.copy()
        off_2 = OffboardAsync(systems[1])
        await off_2.set_velocity_ned(VelocityNedYaw(0.0, 0.4, 0.0, 0.0))
        await off_2.start()
        # vehicle 3 hovers in offboard, then its companion (MAVSDK instance) dies
        off_3 = OffboardAsync(systems[2])
        await off_3.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off_3.start()
        await asyncio.sleep(1.5)
        away_2 = server.vehicles[1].view.position_m.copy()
        await ActionAsync(systems[1]).return_to_launch()
        sdks.remove(sdk_3 := sdks[3])
        t_lost = time.monotonic()  # the stream ends as destroy() begins; destroy() itself takes a while
        sdk_3.destroy()
        telemetry_3 = watched_telemetry[3]
        assert await telemetry_3.flight_mode() == FlightMode.OFFBOARD
        await wait_until(telemetry_3.flight_mode, lambda m: m == FlightMode.HOLD, 4.0, "failsafe hold")
        failsafe_s = time.monotonic() - t_lost

        # land vehicle 1 from its own link and vehicle 3 from the GCS link
        await ActionAsync(systems[0]).land()
        await ActionAsync(watched[3]).land()
        for sysid, telemetry in watched_telemetry.items():
            await wait_until(telemetry.armed, lambda armed: not armed, 20.0, f"vehicle {sysid} disarmed")
            assert not await telemetry.in_air()
        return {"ids": ids, "gcs_ids": sorted(watched), "failsafe_s": failsafe_s, "home_2": home_2, "away_2": away_2}
    finally:
        for sdk in sdks:
            sdk.destroy()


def test_three_vehicles_at_once_with_failsafe_and_return():
    *ports, gcs_port = free_udp_ports(4)
    t0 = time.monotonic()
    config = SitlConfig(
        vehicles=3,
        offboard_ports=tuple(ports),
        gcs_port=gcs_port,
        params={"COM_DISARM_LAND": 0.5},
        scenario_overrides={"arena.obstacles": None},
    )
    with SitlServer(config) as server:
        server.start()
        result = asyncio.run(asyncio.wait_for(_mission(ports, gcs_port, server), 55.0))
        vehicles = server.vehicles
        assert [v.commander.failsafe for v in vehicles] == [None, None, "offboard lost"]
        final_2 = vehicles[1].view.position_m.copy()
        assert all(v.commander.landed and not v.commander.armed for v in vehicles)
    assert result["ids"] == [1, 2, 3] and result["gcs_ids"] == [1, 2, 3]
    assert 0.8 < result["failsafe_s"] < 2.5  # COM_OF_LOSS_T 1 s, then the heartbeat announcing hold
    assert math.dist(result["away_2"][:2], result["home_2"][:2]) > 0.4  # it had left ...
    assert math.dist(final_2[:2], result["home_2"][:2]) < 0.15  # ... and came back
    print(f"\n3 vehicles: failsafe seen after {result['failsafe_s']:.2f} s, total {time.monotonic() - t0:.1f} s")
