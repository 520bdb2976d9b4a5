"""PX4's external simulator interface: the test plays PX4's side over real TCP with pymavlink.

What PX4 would see is checked against physics worked out here, independently of the server's code: an
accelerometer at rest reads the specific force, +g upward, i.e. (0, 0, -g) in body FRD; the gyro reads
zero; the magnetometer reads the configured Earth field turned into the body by the heading; the barometer
reads the standard atmosphere at the home altitude; the HIL clock moves 4000 us per step, and in lockstep
only when an actuator message came back. Motor commands are sent in PX4's numbering (1 front-right, 2
rear-left, 3 front-left, 4 rear-right; 1 and 2 counter-clockwise) and must turn the body about the right FRD
axis with the right sign, which a wrong motor mapping cannot do.
"""

from __future__ import annotations

import dataclasses
import json
import math
import socket
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.profile import VehicleProfile
from sim_bullet.dynamics import MOTOR_LAG, DynamicsModel
from sim_bullet.sitl.px4_sim import (
    GeoReference,
    Px4SimConfig,
    Px4SimulatorServer,
    hover_command,
    px4_motor_order,
    serve_px4,
)

PERIOD_US = 4000
GEO = GeoReference(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0, declination_deg=3.0, inclination_deg=63.5)
HEADING_DEG = 30.0


class Px4Side:
    """PX4's end of the simulator link: a TCP client that parses what comes and sends actuator outputs."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.pending: list = []
        self.last: dict = {}  # the latest message of each type, whether `next` waited for it or not

    def _fill(self, timeout_s: float) -> bool:
        self.sock.settimeout(timeout_s)
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return False
        assert data, "the simulator closed the connection"
        messages = self.mav.parse_buffer(data) or []
        self.pending.extend(messages)
        self.last.update((m.get_type(), m) for m in messages)
        return True

    def next(self, kind: str = "HIL_SENSOR", timeout_s: float = 5.0):
        deadline = time.monotonic() + timeout_s
        while True:
            for k, msg in enumerate(self.pending):
                if msg.get_type() == kind:
                    del self.pending[: k + 1]
                    return msg
            self.pending.clear()
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no {kind} within {timeout_s} s"
            self._fill(remaining)

    def drain(self, quiet_s: float = 0.3) -> list:
        """The HIL_SENSOR messages that arrive until nothing has for `quiet_s`."""
        while self._fill(quiet_s):
            pass
        out, self.pending = self.pending, []
        return [m for m in out if m.get_type() == "HIL_SENSOR"]

    def actuators(self, commands, armed: bool = True, lockstep: bool = True) -> None:
        """HIL_ACTUATOR_CONTROLS as PX4's simulator_mavlink sends it: mode CUSTOM (| ARMED), flags LOCKSTEP."""
        controls = [float(c) for c in commands] + [0.0] * (16 - len(commands))
        mode = 1 | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.send(self.mav.hil_actuator_controls_encode(0, controls, mode, 1 if lockstep else 0).pack(self.mav))

    def send(self, payload: bytes) -> None:
        self.sock.sendall(payload)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def make_server(write_scenario: Callable[..., str]) -> Iterator[Callable[..., Px4SimulatorServer]]:
    servers: list[Px4SimulatorServer] = []

    def make(drones: int = 1, **config) -> Px4SimulatorServer:
        path = write_scenario(
            **{
                "sensors.noise": True,
                "swarm.drones": drones,
                "swarm.spawn.size_m": [0.0, 0.0] if drones == 1 else [1.0, 1.0],
            }
        )
        fields = {"port_base": 0, "real_time_factor": None, "geo": GEO, "heading_deg": HEADING_DEG} | config
        server = Px4SimulatorServer(path, Px4SimConfig(**fields))
        servers.append(server)
        return server.start()

    yield make
    for server in servers:
        server.close()


def enter_lockstep(px4: Px4Side, commands=(0.0, 0.0, 0.0, 0.0), armed: bool = False) -> int:
    """The first actuator message ends the free run; returns the time of the last HIL_SENSOR before the wait."""
    px4.actuators(commands, armed=armed)
    sensors = px4.drain()
    assert sensors, "no HIL_SENSOR after the first actuator message"
    return sensors[-1].time_usec


def lockstep_steps(px4: Px4Side, commands, steps: int, last_us: int, armed: bool = True) -> tuple[list, int]:
    """Answer `steps` sensor messages with `commands`; each answer must bring exactly the next step."""
    out = []
    for _ in range(steps):
        px4.actuators(commands, armed=armed)
        msg = px4.next()
        assert msg.time_usec - last_us == PERIOD_US
        last_us = msg.time_usec
        out.append(msg)
    return out, last_us


def vec(msg, names: str) -> np.ndarray:
    return np.array([getattr(msg, name) for name in names.split()])


def isa_pressure_pa(alt_m: float) -> float:
    """Standard atmosphere (troposphere): p0 (T / T0)^(g0 M / (R L)) with T = T0 - L h."""
    return 101325.0 * ((288.15 - 0.0065 * alt_m) / 288.15) ** 5.25588


# -- pure pieces ---------------------------------------------------------------------------------
def test_px4_motor_numbering_maps_onto_the_profile_by_geometry_and_spin(profile: VehicleProfile) -> None:
    # Bitcraze order M1 front-right, M2 back-right, M3 back-left, M4 front-left:
    # PX4 1 front-right -> M1, 2 rear-left -> M3, 3 front-left -> M4, 4 rear-right -> M2.
    assert px4_motor_order(profile).tolist() == [0, 2, 3, 1]
    reversed_props = dataclasses.replace(profile.motors, spin=tuple(-s for s in profile.motors.spin))
    with pytest.raises(ValueError, match="quadrotor X"):
        px4_motor_order(dataclasses.replace(profile, motors=reversed_props))
    # Rotor speed linear in the command, thrust quadratic: hover at sqrt(weight / max thrust).
    assert hover_command(profile) == pytest.approx(1 / math.sqrt(profile.motors.thrust_to_weight))


def test_direct_rotor_commands_bypass_the_controller_for_their_drone_only(profile: VehicleProfile) -> None:
    """`DynamicsModel.rpm_command`: a finite row is flown through the motor lag; NaN rows keep the controller,
    bit for bit as a model without direct commands flies them."""
    rate_hz, substeps = 1000.0, 10
    direct, reference = (DynamicsModel(profile, 2, 2, rate_hz) for _ in range(2))
    command = np.array([10000.0, 12000.0, 14000.0, 16000.0])
    direct.rpm_command[0] = command
    positions = np.array([[0.0, 0.0, 1.0], [10.0, 0.0, 1.0]])
    runs = []
    for model in (direct, reference):
        state, control = model.hover_state(positions)
        velocity_sp = np.array([[0.3, 0.0, 0.0], [0.3, -0.2, 0.1]])
        on = np.ones(2, dtype=bool)
        model.step(state, control, substeps, velocity_sp, np.zeros(2), np.full(2, np.nan), on, on)
        runs.append(state)
    keep = (1.0 - direct.params[0, MOTOR_LAG]) ** substeps
    np.testing.assert_allclose(runs[0].rpm[0], command + (profile.hover_rpm - command) * keep, rtol=1e-12)
    for name in ("pos", "vel", "quat", "omega", "rpm"):
        np.testing.assert_array_equal(getattr(runs[0], name)[1], getattr(runs[1], name)[1])


# -- over TCP ------------------------------------------------------------------------------------
def test_at_rest_then_lockstep_then_climb(make_server, profile: VehicleProfile) -> None:
    server = make_server()
    px4 = Px4Side(server.ports[0])
    g = profile.gravity_m_s2
    imu = profile.sensors.imu
    # Free run before PX4's first actuator message: sensors at real time, 4000 us apart.
    px4.send(
        px4.mav.command_long_encode(
            1, 200, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20000,
            0, 0, 0, 0, 0,
        ).pack(px4.mav)
    )  # fmt: skip
    sensors = [px4.next() for _ in range(60)]
    times = np.array([m.time_usec for m in sensors])
    assert np.all(np.diff(times) == PERIOD_US)
    rest = sensors[10:]
    n = len(rest)
    accel = np.array([vec(m, "xacc yacc zacc") for m in rest])
    gyro = np.array([vec(m, "xgyro ygyro zgyro") for m in rest])
    accel_sigma = imu.accel_noise_density * math.sqrt(imu.rate_hz)
    gyro_sigma = imu.gyro_noise_density * math.sqrt(imu.rate_hz)
    # At rest the accelerometer measures +g upward: -9.81 on FRD z.
    assert g == pytest.approx(9.81)
    np.testing.assert_allclose(accel.mean(axis=0), [0.0, 0.0, -g], atol=5 * accel_sigma / math.sqrt(n))
    assert np.abs(accel - [0.0, 0.0, -g]).max() < 6 * accel_sigma
    assert 0.3 * accel_sigma < accel.std(axis=0).mean() < 2 * accel_sigma  # the profile's noise, not none
    np.testing.assert_allclose(gyro.mean(axis=0), 0.0, atol=5 * gyro_sigma / math.sqrt(n))
    # Magnetometer: the field (north, east, down) = F (cos I cos D, cos I sin D, sin I), seen from a body
    # whose forward axis points HEADING_DEG east of north.
    f, i, d, h = GEO.field_gauss, *np.radians([GEO.inclination_deg, GEO.declination_deg, HEADING_DEG])
    north, east, down = f * math.cos(i) * math.cos(d), f * math.cos(i) * math.sin(d), f * math.sin(i)
    expected_mag = [north * math.cos(h) + east * math.sin(h), -north * math.sin(h) + east * math.cos(h), down]
    mag = np.array([vec(m, "xmag ymag zmag") for m in rest]).mean(axis=0)
    np.testing.assert_allclose(mag, expected_mag, atol=0.003)
    heading_from_mag = math.degrees(math.atan2(-mag[1], mag[0])) + GEO.declination_deg
    assert heading_from_mag == pytest.approx(HEADING_DEG, abs=1.0)
    # Barometer at the floor: home altitude plus the body's resting height.
    alt = GEO.alt_m + profile.airframe.rest_height_m
    pressure_pa = np.array([m.abs_pressure for m in rest]) * 100.0
    assert pressure_pa.mean() == pytest.approx(isa_pressure_pa(alt), abs=1.0)
    assert np.mean([m.pressure_alt for m in rest]) == pytest.approx(alt, abs=0.1)
    assert rest[0].temperature == pytest.approx(15.0 - 6.5 * alt / 1000, abs=0.01)
    # accel, gyro, mag, baro (abs pressure, pressure altitude, temperature); no differential pressure.
    assert all(m.fields_updated == 0b1101111111111 for m in rest)
    gps = px4.last["HIL_GPS"]
    assert (gps.fix_type, gps.lat, gps.lon, gps.alt) == (3, 473977420, 85455940, round(alt * 1000))
    assert (gps.vn, gps.ve, gps.vd, gps.vel, gps.cog) == (0, 0, 0, 0, 65535)
    truth = px4.last["HIL_STATE_QUATERNION"]
    q = np.array(truth.attitude_quaternion)
    np.testing.assert_allclose(q, [math.cos(h / 2), 0.0, 0.0, math.sin(h / 2)], atol=1e-6)

    # Lockstep: after the first actuator message the world moves one step per answer, never without one.
    last_us = enter_lockstep(px4)
    assert px4.drain(0.3) == []
    started = time.perf_counter()
    _, last_us = lockstep_steps(px4, [0.0] * 4, 250, last_us, armed=False)
    rate = 250 / (time.perf_counter() - started)
    print(f"lockstep: {rate:.0f} steps/s with the PX4 side in the same process")
    assert px4.drain(0.3) == []
    summary = server.summary()
    assert summary["lockstep"] == [True] and summary["steps"] * PERIOD_US + PERIOD_US == last_us

    # Above hover throttle the vehicle climbs: pressure falls, GPS altitude rises; the accelerometer reads
    # the rotors' thrust per unit mass (less the body drag of the climb).
    u = 0.8
    assert u > hover_command(profile) + 0.1
    climb, last_us = lockstep_steps(px4, [u] * 4, 250, last_us)
    late = climb[-25:]
    assert np.mean([m.abs_pressure for m in late]) * 100 < isa_pressure_pa(alt) - 12.0  # > 1 m higher
    assert np.mean([m.pressure_alt for m in late]) > alt + 1.0
    gps = px4.last["HIL_GPS"]
    assert last_us - gps.time_usec < 25 * PERIOD_US  # 10 Hz
    assert gps.alt > round(alt * 1000) + 1000 and gps.vd < -100  # > 1 m up, climbing > 1 m/s (down negative)
    thrust_per_mass = 4 * profile.motors.kf_n_per_rpm2 * (u * profile.max_rpm) ** 2 / profile.airframe.mass_kg
    zacc = np.mean([m.zacc for m in late])
    assert -thrust_per_mass < zacc < -0.85 * thrust_per_mass
    np.testing.assert_allclose(np.mean([vec(m, "xacc yacc") for m in late], axis=0), 0.0, atol=0.05)
    px4.close()


@pytest.mark.parametrize(
    ("axis", "pattern", "sign"),
    [
        # PX4 outputs 1..4 = front-right, rear-left, front-left, rear-right.
        ("roll", [1, -1, -1, 1], -1),  # right side pushes up: the right wing rises, negative FRD roll rate
        ("pitch", [1, -1, 1, -1], 1),  # front pushes up: nose up, positive FRD pitch rate
        ("yaw", [1, 1, -1, -1], 1),  # counter-clockwise props faster: the body turns clockwise, positive FRD yaw
    ],
)
def test_asymmetric_commands_turn_the_body_about_the_right_frd_axis(
    make_server, profile: VehicleProfile, axis: str, pattern: list[int], sign: int
) -> None:
    server = make_server(start_on_ground=False)  # hovering at the spawn altitude, rotors at hover speed
    px4 = Px4Side(server.ports[0])
    hover = hover_command(profile)
    last_us = enter_lockstep(px4, [hover] * 4, armed=True)
    level, last_us = lockstep_steps(px4, [hover] * 4, 5, last_us)
    # Hovering at the hover command: the same at-rest readings as on the floor.
    np.testing.assert_allclose(vec(level[-1], "xacc yacc zacc"), [0, 0, -profile.gravity_m_s2], atol=0.25)
    np.testing.assert_allclose(vec(level[-1], "xgyro ygyro zgyro"), 0.0, atol=0.03)
    turned, _ = lockstep_steps(px4, hover + 0.03 * np.array(pattern), 10, last_us)
    rates = vec(turned[-1], "xgyro ygyro zgyro")
    main = "roll pitch yaw".split().index(axis)
    assert np.sign(rates[main]) == sign and abs(rates[main]) > 0.2
    others = np.delete(np.abs(rates), main)
    assert others.max() < 0.1 * abs(rates[main]), f"{axis} command moved other axes: {rates}"
    px4.close()


def test_malformed_bytes_and_reconnects_never_stop_the_world(make_server) -> None:
    server = make_server()
    rng = np.random.default_rng(0)
    intruder = Px4Side(server.ports[0])
    intruder.next()
    intruder.send(rng.integers(0, 256, 20000, dtype=np.uint8).tobytes())
    intruder.send(bytes([0xFD, 0xFF, 0, 0, 0, 1, 1, 93, 0, 0]) + bytes([0xFE, 200, 1, 2, 3]))  # v2/v1 starts
    bad_payload = intruder.mav.hil_actuator_controls_encode(0, [math.nan] * 4 + [0.0] * 12, 129, 1).pack(intruder.mav)
    intruder.send(bad_payload[:-2] + b"\x00\x00")  # wrong checksum
    intruder.send(bad_payload)  # NaN commands: motors stay off
    for value in (math.nan, math.inf, -1e30):  # hostile values in a well-formed message
        intruder.send(
            intruder.mav.command_long_encode(1, 200, 511, 0, value, value, 0, 0, 0, 0, 0).pack(intruder.mav)
            + intruder.mav.command_long_encode(1, 200, 511, 0, 115, value, 0, 0, 0, 0, 0).pack(intruder.mav)
        )
    intruder.drain(0.2)
    assert server._thread.is_alive()
    intruder.sock.close()  # abruptly
    px4 = Px4Side(server.ports[0])  # PX4 restarted: a new connection replaces the old one
    last_us = enter_lockstep(px4)
    _, last_us = lockstep_steps(px4, [0.0] * 4, 20, last_us)
    px4.send(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    _, last_us = lockstep_steps(px4, [0.0] * 4, 5, last_us)
    summary = server.summary()
    assert summary["bad_packets"][0] > 0 and summary["connections"] == [2]
    assert server.sim.state.pos[0, 2] == pytest.approx(server.profile.airframe.rest_height_m)
    px4.close()


@pytest.mark.parametrize("how", ["server without lockstep", "PX4 without lockstep"])
def test_without_lockstep_the_world_runs_on(make_server, how: str) -> None:
    server = make_server(lockstep=how != "server without lockstep", real_time_factor=4.0)
    px4 = Px4Side(server.ports[0])
    px4.actuators([0.0] * 4, armed=False, lockstep=how != "PX4 without lockstep")
    times = [px4.next().time_usec for _ in range(40)]  # no further actuator message
    assert np.all(np.diff(times) == PERIOD_US)
    assert server.summary()["lockstep"] == [False]
    px4.close()


def test_lockstep_waits_for_every_vehicle_of_the_swarm(make_server) -> None:
    server = make_server(drones=2)
    assert len(set(server.ports)) == 2
    px4 = [Px4Side(server.ports[0])]
    last = enter_lockstep(px4[0])  # the world now waits for vehicle 0's answer
    px4.append(Px4Side(server.ports[1]))
    px4[1].actuators([0.0] * 4, armed=False)  # vehicle 1 joins the lockstep while the world stands still
    deadline = time.monotonic() + 5.0
    while server.summary()["lockstep"] != [True, True]:
        assert time.monotonic() < deadline, f"vehicle 1 never entered lockstep: {server.summary()['lockstep']}"
        time.sleep(0.01)
    assert px4[1].drain(0.2) == []  # nothing was sent while the world waited
    px4[0].actuators([0.0] * 4, armed=False)
    assert [side.next().time_usec for side in px4] == [last + PERIOD_US] * 2  # one step, sent to both
    px4[0].actuators([0.0] * 4, armed=False)
    assert px4[0].drain(0.3) == [] and px4[1].drain(0.01) == []  # vehicle 1 has not answered: nobody moves
    px4[1].actuators([0.0] * 4, armed=False)
    assert [side.next().time_usec for side in px4] == [last + 2 * PERIOD_US] * 2
    for side in px4:
        side.close()


def test_serve_px4_headless_short_form_waits_for_px4(write_scenario: Callable[..., str]) -> None:
    seen: list[list[int]] = []
    summary = serve_px4(write_scenario(), port_base=0, max_wall_s=0.3, on_listening=seen.append)
    assert seen == [summary["ports"]] and summary["vehicles"] == 1
    assert summary["steps"] == 0 and summary["connections"] == [0]  # no PX4: the world's time stands still


def test_the_sitl_command_serves_px4_in_its_short_form(capsys) -> None:
    from sim_bullet import cli

    args = ["sitl", "--px4-sim", "--px4-port", "0", "--vehicles", "2", "--duration", "0.3", "--json"]
    assert cli.main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["actuator_messages"] == [0, 0]  # no PX4 connected: lockstep never stepped
    assert summary["steps_per_s"] == 0.0
