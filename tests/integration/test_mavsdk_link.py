"""`flightstack.mavsdk_link.MavsdkLink` (real MAVSDK 4.x) flying a SITL vehicle on free UDP ports: connect and
health, typed refusals (takeoff while disarmed, arming with a failing pre-arm check), arm, take off, offboard
velocity moving the vehicle the commanded ENU way, yaw rate sign, offboard re-entry after an operator's Hold,
position hold, an operator's land never taken back, land and disarm, telemetry in ENU against the simulator's
own state, timeouts, and a clean, idempotent close. The operator's ground station is a raw pymavlink socket on
the SITL's GCS link."""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.frames import wrap_pi
from flightstack.mavsdk_link import MavsdkLink, missing_health, rays_from_obstacle_distance
from flightstack.vehicle import HOVER, LAND, CommandDenied, Setpoint, VehicleError, VehicleLanding, VehicleTimeout
from sim_bullet.sitl import SitlConfig, SitlServer
from tests.support import free_udp_ports

QUIET_ARENA = {"arena.obstacles": None, "sensors.noise": False}
OFFBOARD, HOLD = 7.0, 3.0  # mavsdk FlightMode values, as Telemetry.extra["flight_mode"] carries them
AUTO, LOITER, LAND_SUB = 4, 3, 6  # PX4 main mode and sub modes (px4_custom_mode.h)
TICK_S = 0.05


class Operator:
    """A ground station on the vehicle's GCS link (raw MAVLink, as QGroundControl would send it)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(3.0)
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.vehicle: tuple[str, int] | None = None

    def find_vehicle(self) -> None:
        _, self.vehicle = self.sock.recvfrom(65535)  # the vehicle streams to us: its address

    def set_mode(self, main: int, sub: int) -> None:
        assert self.vehicle is not None
        flags = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        message = self.mav.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, flags, main, sub, 0, 0, 0, 0)
        self.sock.sendto(message.pack(self.mav), self.vehicle)

    def close(self) -> None:
        self.sock.close()


async def fly_for(link: MavsdkLink, setpoint: Setpoint, seconds: float, record=None) -> None:
    """Send `setpoint` every tick for `seconds`, as the onboard loop would; record(t, telemetry) each tick."""
    start = time.monotonic()
    while (t := time.monotonic() - start) < seconds:
        await link.send(setpoint)
        if record is not None:
            record(t, link.telemetry())
        await asyncio.sleep(TICK_S)


async def until(check, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        await asyncio.sleep(0.02)


def sim_yaw(server: SitlServer) -> float:
    x, y, z, w = server.vehicles[0].view.quat_xyzw
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


async def _flight(server: SitlServer, link: MavsdkLink, operator: Operator, out: dict) -> None:
    t0 = time.monotonic()
    await link.connect(timeout_s=10.0)
    out["connect_s"] = time.monotonic() - t0
    await link.connect()  # connected already: returns at once
    await asyncio.sleep(0.5)  # every stream has reported
    out["ground"] = link.telemetry()
    out["ground_truth"] = (server.vehicles[0].view.position_m.copy(), server.vehicles[0].view.rays_m.copy())
    out["ground_yaw_truth"] = sim_yaw(server)

    with pytest.raises(CommandDenied) as denied:
        await link.takeoff(1.0)  # not armed
    out["takeoff_denied"] = str(denied.value)
    operator.find_vehicle()
    operator.set_mode(AUTO, LAND_SUB)  # PX4 refuses to arm in AUTO.LAND: the pre-arm check fails
    await until(lambda: link.telemetry().extra["flight_mode"] == 6.0, 3.0, "operator's LAND mode")
    with pytest.raises(CommandDenied) as denied:
        await link.arm()
    out["arm_denied"] = str(denied.value)
    operator.set_mode(AUTO, LOITER)
    await until(lambda: link.telemetry().extra["flight_mode"] == HOLD, 3.0, "operator's HOLD mode")

    t0 = time.monotonic()
    await link.arm()
    out["arm_s"] = time.monotonic() - t0
    t0 = time.monotonic()
    await link.takeoff(1.0, timeout_s=10.0)
    out["takeoff_s"] = time.monotonic() - t0
    out["airborne"] = link.telemetry()

    # 0.5 m/s east (+x ENU) for 2 s, then stop: about 1 m east, nothing north, altitude kept
    start = link.telemetry().position_m
    cruise_errors: list[float] = []

    def cruise(t, telemetry) -> None:
        if t > 0.6:
            cruise_errors.append(float(np.linalg.norm(telemetry.velocity_m_s - [0.5, 0.0, 0.0])))

    await fly_for(link, Setpoint.velocity((0.5, 0.0, 0.0)), 2.0, cruise)
    out["entered_offboard"] = link.telemetry().extra["flight_mode"]
    await fly_for(link, HOVER, 1.5)
    out["east"] = (start, link.telemetry().position_m, float(np.mean(cruise_errors)), float(np.max(cruise_errors)))

    # yaw rate +0.5 rad/s (counter-clockwise from above) for 2 s
    yaw0 = link.telemetry().yaw_rad
    await fly_for(link, Setpoint.velocity((0.0, 0.0, 0.0), yaw_rate_rad_s=0.5), 2.0)
    await fly_for(link, HOVER, 0.5)
    out["yaw_turn"] = wrap_pi(link.telemetry().yaw_rad - yaw0)

    # the operator switches to HOLD; the next setpoints take the vehicle back into offboard
    operator.set_mode(AUTO, LOITER)
    await until(lambda: link.telemetry().extra["flight_mode"] == HOLD, 3.0, "operator's HOLD during offboard")
    t0 = time.monotonic()
    await link.send(HOVER)  # the setpoint, then offboard.start() again
    out["reentry_s"] = time.monotonic() - t0
    await until(lambda: link.telemetry().extra["flight_mode"] == OFFBOARD, 1.0, "offboard re-entry")
    await fly_for(link, HOVER, 0.5)

    # position hold 0.3 m west, 0.3 m north, 1.2 m up of where it is
    here = link.telemetry().position_m
    target = (here[0] - 0.3, here[1] + 0.3, 1.2)
    await fly_for(link, Setpoint.hold(target), 4.0)
    out["hold"] = (np.array(target), link.telemetry().position_m, server.vehicles[0].view.position_m.copy())
    out["yaw_vs_truth"] = wrap_pi(link.telemetry().yaw_rad - sim_yaw(server))  # steady now

    # the operator lands it (an e-stop through the ground station's link): the link does not take it back
    operator.set_mode(AUTO, LAND_SUB)
    await until(lambda: link.telemetry().extra["flight_mode"] == 6.0, 3.0, "operator's LAND in offboard")
    with pytest.raises(VehicleLanding, match="LAND"):
        await link.send(HOVER)
    with pytest.raises(CommandDenied):
        await link.send(HOVER)  # and the ticks after it are refused, never a re-entry
    await asyncio.sleep(0.5)
    out["mode_after_operators_land"] = link.telemetry().extra["flight_mode"]
    t0 = time.monotonic()
    await link.land(timeout_s=15.0)  # PX4's landing, seen to the ground
    out["land_s"] = time.monotonic() - t0
    out["landed"] = link.telemetry()
    with pytest.raises(CommandDenied):
        await link.send(HOVER)  # after LAND only a new takeoff accepts setpoints
    await link.send(LAND)  # LAND again: nothing more to do
    await link.land()  # on the ground, disarmed: returns at once


def test_a_flight_through_the_link():
    port, gcs_port = free_udp_ports(2)
    operator = Operator(gcs_port)
    out: dict = {}
    config = SitlConfig(offboard_ports=(port,), gcs_port=gcs_port, scenario_overrides=QUIET_ARENA)
    try:
        with SitlServer(config) as server:
            server.start()
            link = MavsdkLink(0, f"udpin://127.0.0.1:{port}")

            async def run() -> None:
                try:
                    await asyncio.wait_for(_flight(server, link, operator, out), 50.0)
                finally:
                    await link.close()
                    await link.close()  # idempotent

            asyncio.run(run())
            vehicle = server.vehicles[0]
            assert sum(each.stats.dropped for each in vehicle.links) == 0
            assert not vehicle.commander.armed and vehicle.commander.landed
    finally:
        operator.close()

    # telemetry on the ground, in ENU, against the simulator's own state
    ground, (truth_position, truth_rays) = out["ground"], out["ground_truth"]
    assert ground.position_m == pytest.approx(truth_position, abs=0.01)
    assert np.linalg.norm(ground.velocity_m_s) < 0.05
    assert np.linalg.norm(ground.accel_world_m_s2) < 0.2  # at rest, gravity removed
    assert ground.tilt_cos == pytest.approx(1.0, abs=0.01)
    assert wrap_pi(ground.yaw_rad - out["ground_yaw_truth"]) == pytest.approx(0.0, abs=0.01)
    assert ground.rays_m.shape == truth_rays.shape and ground.rays_m == pytest.approx(truth_rays, abs=0.011)
    assert ground.range_down_m is not None and ground.range_down_m < 0.1
    assert not ground.armed and not ground.in_air and ground.battery_fraction > 0.9
    assert ground.position_stamp_s <= ground.stamp_s

    assert "not armed" in out["takeoff_denied"] and "vehicle 0" in out["takeoff_denied"]
    assert "AUTO_LAND" in out["arm_denied"], out["arm_denied"]  # the vehicle's own reason is in the error

    airborne = out["airborne"]
    assert airborne.position_m[2] == pytest.approx(1.0, abs=0.1)  # z up positive
    assert airborne.armed and airborne.in_air
    assert out["entered_offboard"] == OFFBOARD

    start, end, mean_error, max_error = out["east"]
    moved = end - start
    assert moved[0] == pytest.approx(1.0, abs=0.2), moved  # east: +x
    assert abs(moved[1]) < 0.1 and abs(moved[2]) < 0.1, moved
    assert mean_error < 0.05, mean_error
    assert out["yaw_turn"] == pytest.approx(1.0, abs=0.3)  # counter-clockwise: yaw grows
    assert out["yaw_vs_truth"] == pytest.approx(0.0, abs=0.02)

    target, held, truth = out["hold"]
    assert np.linalg.norm(held - target) < 0.05, held - target
    assert held == pytest.approx(truth, abs=0.02)

    assert out["mode_after_operators_land"] == 6.0  # still PX4's LAND: offboard was not entered again
    landed = out["landed"]
    assert not landed.armed and not landed.in_air and landed.position_m[2] < 0.1
    print(
        f"\nMavsdkLink on SITL: connect+health {out['connect_s']:.2f} s, arm {out['arm_s']:.3f} s, "
        f"takeoff to 1 m {out['takeoff_s']:.2f} s (z {airborne.position_m[2]:.3f} m), "
        f"offboard 0.5 m/s east for 2 s moved {moved[0]:.3f} m "
        f"(speed error mean {mean_error * 1000:.1f} mm/s, max {max_error * 1000:.1f} mm/s), "
        f"yaw +0.5 rad/s x 2 s turned {out['yaw_turn']:.2f} rad, re-entry send {out['reentry_s'] * 1000:.0f} ms, "
        f"hold error {np.linalg.norm(held - target) * 1000:.1f} mm, land {out['land_s']:.2f} s"
    )


def test_velocity_with_altitude_hold_then_a_close_in_offboard_leaves_the_vehicle_holding():
    # One flight for both: the link is closed in offboard, right after the altitude-holding velocity setpoints.
    (port,) = free_udp_ports(1)
    out: dict = {}

    async def run(link: MavsdkLink) -> None:
        try:
            await link.connect(timeout_s=10.0)
            await link.arm()
            await link.takeoff(0.6, timeout_s=10.0)
            start = link.telemetry().position_m
            await fly_for(link, Setpoint.velocity((0.0, 0.4, -0.3), altitude_m=1.0), 2.5)  # z ignored: hold 1 m
            out["moved"] = link.telemetry().position_m - start
            out["z"] = link.telemetry().position_m[2]
        finally:
            await link.close()
        await link.close()
        with pytest.raises(VehicleError, match="not connected"):
            await link.send(HOVER)

    with SitlServer(SitlConfig(offboard_ports=(port,), gcs_port=None, scenario_overrides=QUIET_ARENA)) as server:
        server.start()
        asyncio.run(asyncio.wait_for(run(MavsdkLink(0, f"udpin://127.0.0.1:{port}")), 30.0))
        time.sleep(1.5)  # longer than COM_OF_LOSS_T: no offboard-loss failsafe, the vehicle was told to hold
        commander = server.vehicles[0].commander
        assert commander.mode.name == "AUTO_LOITER" and commander.armed and not commander.landed
        assert commander.failsafe is None
    assert out["z"] == pytest.approx(1.0, abs=0.1)
    assert out["moved"][1] == pytest.approx(1.0, abs=0.25)  # north: +y


def test_two_vehicles_two_links():
    ports = free_udp_ports(2)
    config = SitlConfig(vehicles=2, offboard_ports=tuple(ports), gcs_port=None, scenario_overrides=QUIET_ARENA)
    links = [MavsdkLink(i, f"udpin://127.0.0.1:{port}") for i, port in enumerate(ports)]

    async def run() -> list:
        try:
            await asyncio.gather(*(link.connect(timeout_s=10.0) for link in links))
            await asyncio.sleep(0.3)
            return [link.telemetry() for link in links]
        finally:
            await asyncio.gather(*(link.close() for link in links))

    with SitlServer(config) as server:
        server.start()
        telemetry = asyncio.run(asyncio.wait_for(run(), 20.0))
        truth = [vehicle.view.position_m.copy() for vehicle in server.vehicles]
        intervals = [vehicle.links[0].interval_s for vehicle in server.vehicles]
    assert [link.system_id for link in links] == [1, 2]  # vehicle i is sysid i + 1
    # the loop steers by the rays and the down range: both asked for at the telemetry rate (50 Hz), not
    # left at the vehicle's default 10 Hz
    for interval in intervals:
        assert interval[330] == pytest.approx(0.02)  # OBSTACLE_DISTANCE
        assert interval[132] == pytest.approx(0.02)  # DISTANCE_SENSOR
    for each, position in zip(telemetry, truth, strict=True):
        assert each.position_m == pytest.approx(position, abs=0.01)


def test_connect_times_out_where_nobody_sends():
    (port,) = free_udp_ports(1)

    async def run() -> None:
        link = MavsdkLink(3, f"udpin://127.0.0.1:{port}")
        with pytest.raises(VehicleError):
            await link.send(HOVER)  # not connected
        t0 = time.monotonic()
        with pytest.raises(VehicleTimeout, match=r"vehicle 3 .*no autopilot heartbeat within 1 s"):
            await link.connect(timeout_s=1.0)
        assert time.monotonic() - t0 < 3.0
        await link.close()
        await link.close()
        with pytest.raises(VehicleError, match="closed"):
            await link.connect(timeout_s=1.0)

    asyncio.run(run())


def test_missing_health_names_what_is_missing():
    from mavsdk.asyncio.plugins.telemetry import Health

    ready = Health(True, True, True, True, True, True, True)
    assert missing_health(ready, require_global_position=True) == []
    no_gps = Health(True, True, True, True, False, True, True)
    assert missing_health(no_gps, require_global_position=True) == ["global position"]
    assert missing_health(no_gps, require_global_position=False) == []
    assert missing_health(Health(True, True, True, False, True, True, False), False) == [
        "local position",
        "armable (pre-arm checks)",
    ]
    assert missing_health(Health(True, True, True, True, True, True, False), False, armed=True) == []  # flying
    assert missing_health(None, False) == ["no health report (SYS_STATUS)"]


def test_rays_from_obstacle_distance():
    # four rays, clockwise from forward on the wire: forward 1 m, right 2 m, back unknown, left nothing in range
    fields = {"distances": [100, 200, 65535, 301] + [65535] * 68, "increment_f": 90.0, "max_distance": 300}
    rays = rays_from_obstacle_distance({**fields, "frame": 12})
    # counter-clockwise from forward: forward, left, back, right
    np.testing.assert_array_equal(rays, [1.0, 3.0, np.nan, 2.0])
    # the first ray one increment clockwise of forward: everything turns one ray
    turned = rays_from_obstacle_distance({**fields, "angle_offset": 90.0})
    np.testing.assert_array_equal(turned, [3.0, np.nan, 2.0, 1.0])
    assert rays_from_obstacle_distance({**fields, "frame": 0}) is None  # north-aligned: not body rays
    assert rays_from_obstacle_distance({**fields, "increment_f": 0.0, "increment": 0}) is None


def test_a_command_to_a_vehicle_gone_silent_says_the_link_is_lost():
    """A vehicle (or its radio) that goes silent is not a command timeout: the error says the link is lost."""
    from flightstack.vehicle import VehicleLinkLost

    (port,) = free_udp_ports(1)
    server = SitlServer(SitlConfig(offboard_ports=(port,), gcs_port=None, scenario_overrides=QUIET_ARENA))
    server.start()

    async def run() -> None:
        link = MavsdkLink(0, f"udpin://127.0.0.1:{port}", command_timeout_s=2.0)
        try:
            await link.connect(timeout_s=10.0)
            await link.arm()
            await link.takeoff(0.5, timeout_s=15.0)
            server.close()  # the vehicle goes silent in the air
            await asyncio.sleep(1.5)
            with pytest.raises(VehicleLinkLost, match=r"vehicle link lost \(silent for [0-9.]+ s\): land"):
                await link.land(timeout_s=3.0)
        finally:
            await link.close()

    try:
        asyncio.run(run())
    finally:
        server.close()
