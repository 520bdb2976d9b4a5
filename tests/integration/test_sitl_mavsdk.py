"""Unmodified MAVSDK 4.x (native, asyncio) flies a SITL vehicle: connect, health, parameters, arm, take off,
offboard velocity (NED and body) and position flights that move the simulated vehicle as commanded, land,
disarm. One realtime SITL server on a background thread, on a free UDP port chosen at run time."""

from __future__ import annotations

import asyncio
import math
import threading
import time

import pytest

mavsdk = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    OffboardAsync,
    PositionNedYaw,
    VelocityBodyYawspeed,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

from sim_bullet.sitl import SitlConfig, SitlServer  # noqa: E402
from tests.support import free_udp_ports, wait_until  # noqa: E402

NO_OBSTACLES = {"arena.obstacles": None}


async def _fly(port: int, timings: dict) -> dict:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        t0 = time.monotonic()
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(10.0)
        assert system is not None, "no autopilot discovered"
        timings["connect_s"] = time.monotonic() - t0
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        offboard, param = OffboardAsync(system), ParamAsync(system)
        await wait_until(telemetry.health_all_ok, bool, 5.0, "health all ok")
        health = await telemetry.health()
        assert health.is_armable and health.is_local_position_ok and health.is_home_position_ok
        timings["healthy_s"] = time.monotonic() - t0

        # parameter protocol, as MAVSDK uses it
        await action.set_takeoff_altitude(1.2)
        assert await action.get_takeoff_altitude() == pytest.approx(1.2)
        assert await param.get_param_int("COM_OBL_RC_ACT") == 0
        await param.set_param_float("COM_DISARM_LAND", -1.0)  # we disarm ourselves below
        assert await param.get_param_float("COM_DISARM_LAND") == pytest.approx(-1.0)
        everything = await param.get_all_params()
        assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "MPC_XY_VEL_MAX"} <= {p.name for p in everything.float_params}
        assert {"COM_OBL_RC_ACT", "NAV_RCL_ACT", "COM_RCL_EXCEPT"} <= {p.name for p in everything.int_params}
        await telemetry.set_rate_position_velocity_ned(50.0)  # SET_MESSAGE_INTERVAL, acknowledged

        t_arm = time.monotonic()
        await action.arm()
        await wait_until(telemetry.armed, bool, 3.0, "armed")
        timings["arm_s"] = time.monotonic() - t_arm

        t_takeoff = time.monotonic()
        await action.takeoff()
        await wait_until(telemetry.position_velocity_ned, lambda p: -p.position.down_m > 1.15, 10.0, "takeoff altitude")
        timings["takeoff_s"] = time.monotonic() - t_takeoff
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 3.0, "hold after takeoff")
        assert await telemetry.in_air()
        with pytest.raises(ActionError):
            await action.disarm()  # refused in the air

        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))  # a setpoint before start()
        await offboard.start()
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 3.0, "offboard mode")
        await asyncio.sleep(1.0)  # turn to face north
        start = (await telemetry.position_velocity_ned()).position
        t1 = time.monotonic()
        await offboard.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0))  # north, facing north
        await asyncio.sleep(1.5)
        cruise_ned = (await telemetry.position_velocity_ned()).velocity
        await asyncio.sleep(0.5)
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        ned_s = time.monotonic() - t1
        await asyncio.sleep(1.5)
        after_ned = (await telemetry.position_velocity_ned()).position
        heading = (await telemetry.heading()).heading_deg

        t1 = time.monotonic()
        await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.5, 0.0, 0.0))  # right = east when facing north
        await asyncio.sleep(1.5)
        cruise_body = (await telemetry.position_velocity_ned()).velocity
        await asyncio.sleep(0.5)
        await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        body_s = time.monotonic() - t1
        await asyncio.sleep(1.5)
        after_body = (await telemetry.position_velocity_ned()).position

        target = (start.north_m - 0.5, start.east_m - 0.5, -1.4)
        await offboard.set_position_ned(PositionNedYaw(*target, 90.0))
        await asyncio.sleep(5.0)
        held = (await telemetry.position_velocity_ned()).position
        attitude = await telemetry.attitude_euler()
        await offboard.stop()
        await wait_until(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 3.0, "hold after offboard")
        await action.hold()

        t_land = time.monotonic()
        await action.land()
        await wait_until(telemetry.landed_state, lambda s: s == LandedState.ON_GROUND, 15.0, "landed")
        timings["land_s"] = time.monotonic() - t_land
        await action.disarm()
        await wait_until(telemetry.armed, lambda a: not a, 3.0, "disarmed")
        battery = await telemetry.battery()
        distance = await telemetry.distance_sensor()
        return {
            "start": start,
            "after_ned": after_ned,
            "cruise_ned": cruise_ned,
            "ned_s": ned_s,
            "cruise_body": cruise_body,
            "body_s": body_s,
            "after_body": after_body,
            "heading": heading,
            "target": target,
            "held": held,
            "yaw_deg": attitude.yaw_deg,
            "battery": battery,
            "distance": distance,
        }


def test_mavsdk_flies_a_sitl_vehicle():
    port = free_udp_ports(1)[0]
    timings: dict = {}
    t0 = time.monotonic()
    with SitlServer(SitlConfig(offboard_ports=(port,), gcs_port=None, scenario_overrides=NO_OBSTACLES)) as server:
        server.start()
        flight = asyncio.run(asyncio.wait_for(_fly(port, timings), 55.0))
        vehicle = server.vehicles[0]
        assert sum(link.stats.dropped for link in vehicle.links) == 0
        assert not vehicle.commander.armed and vehicle.commander.landed
    start, ned, body, held = flight["start"], flight["after_ned"], flight["after_body"], flight["held"]
    # 0.5 m/s north for ~2 s: tracked in flight, about 1 m north in all, nothing east
    cruise = flight["cruise_ned"]
    assert (cruise.north_m_s, cruise.east_m_s, cruise.down_m_s) == pytest.approx((0.5, 0.0, 0.0), abs=0.05)
    assert ned.north_m - start.north_m == pytest.approx(0.5 * flight["ned_s"], abs=0.15)
    assert abs(ned.east_m - start.east_m) < 0.1
    assert abs(flight["heading"]) < 5 or abs(flight["heading"] - 360) < 5  # facing north (yaw 0 NED)
    # 0.5 m/s to the right, facing north: east
    cruise = flight["cruise_body"]
    assert (cruise.north_m_s, cruise.east_m_s, cruise.down_m_s) == pytest.approx((0.0, 0.5, 0.0), abs=0.05)
    assert body.east_m - ned.east_m == pytest.approx(0.5 * flight["body_s"], abs=0.15)
    assert abs(body.north_m - ned.north_m) < 0.1
    error = math.dist((held.north_m, held.east_m, held.down_m), flight["target"])
    assert error < 0.05, f"position hold error {error:.3f} m"
    assert flight["yaw_deg"] == pytest.approx(90.0, abs=3.0)
    assert 3.8 < flight["battery"].voltage_v <= 4.2 and flight["battery"].remaining_percent < 100
    assert flight["distance"].current_distance_m < 0.1  # on the floor
    print(
        f"\nSITL+MAVSDK: connect {timings['connect_s']:.2f} s, healthy {timings['healthy_s']:.2f} s, "
        f"arm {timings['arm_s']:.2f} s, takeoff to 1.2 m {timings['takeoff_s']:.2f} s, land {timings['land_s']:.2f} s, "
        f"offboard 0.5 m/s for {flight['ned_s']:.2f} s moved {ned.north_m - start.north_m:.3f} m, "
        f"position error {error * 1000:.1f} mm, total {time.monotonic() - t0:.1f} s"
    )


async def _takeoff_and_land(port: int) -> tuple[float, float]:
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(10.0)
        assert system is not None
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        await wait_until(telemetry.health_all_ok, bool, 5.0, "health all ok")
        t0 = time.monotonic()
        await action.arm()
        await action.takeoff()
        await wait_until(telemetry.position_velocity_ned, lambda p: -p.position.down_m > 0.95, 10.0, "takeoff")
        takeoff_s = time.monotonic() - t0
        await action.land()
        await wait_until(telemetry.armed, lambda armed: not armed, 10.0, "landed and disarmed")
        return takeoff_s, time.monotonic() - t0


def test_lockstep_world_driven_faster_than_real_time():
    """An external driver steps a lockstep world at 3x; MAVSDK still sees wall-clock heartbeats and flies."""
    port = free_udp_ports(1)[0]
    config = SitlConfig(lockstep=True, offboard_ports=(port,), gcs_port=None, scenario_overrides=NO_OBSTACLES)
    with SitlServer(config) as server:
        server.start()
        stop = False

        def drive() -> None:
            while not stop:
                server.step_world(3)
                time.sleep(server.tick_s)

        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        try:
            takeoff_s, total_s = asyncio.run(asyncio.wait_for(_takeoff_and_land(port), 40.0))
        finally:
            stop = True
            driver.join(timeout=5.0)
        sim_s = server.sim_time_s
    assert takeoff_s < 2.5  # about 3 s of simulated climb, in a third of the wall time
    assert sim_s > 2.0 * total_s
