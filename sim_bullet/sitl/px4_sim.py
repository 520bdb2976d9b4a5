"""PX4's external simulator interface, served from the swarm world.

PX4 SITL built for an external simulator (as jMAVSim and Gazebo classic are) runs its own estimator,
controllers and mixer; the simulator owns physics and sensors. Vehicle i's PX4 connects as a TCP client to
the simulator, which listens on port 4560 + i (PX4: `simulator_mavlink start -c <port>`). Then, in MAVLink:
- simulator -> PX4, every sensor period (250 Hz): HIL_SENSOR with the accelerometer (specific force, m/s^2)
  and gyro (rad/s) in body FRD, the magnetometer (gauss, body FRD), absolute pressure (hPa), pressure
  altitude (m) and temperature (degC); `fields_updated` in PX4's SensorSource bits (accel 0-2, gyro 3-5, mag
  6-8, baro 9, 11 and 12; bit 10, differential pressure, stays clear: no airspeed sensor). HIL_GPS at 10 Hz
  (lat/lon degE7, alt mm above mean sea level, eph/epv cm, velocities cm/s NED, course over ground cdeg).
  HIL_STATE_QUATERNION (ground truth) at the interval PX4 asks for with SET_MESSAGE_INTERVAL on connecting.
- PX4 -> simulator, after each HIL_SENSOR it processed: HIL_ACTUATOR_CONTROLS, controls[0..3] in [0, 1] for
  the four motors (all zero unless `mode` has MAV_MODE_FLAG_SAFETY_ARMED), flags bit 0 when PX4 runs its
  lockstep scheduler.
Lockstep, as Gazebo classic's mavlink interface does it: until a vehicle's first HIL_ACTUATOR_CONTROLS the
world runs at real time (PX4's modules come up only while sensor time moves); from then on every step waits
for the answer of each lockstepped vehicle to the last HIL_SENSOR, so PX4's clock (set from time_usec) and
the world advance together however slow either side is. A PX4 without the lockstep flag, or `lockstep=False`,
is never waited for: the world runs at `real_time_factor` and flies the latest commands.

Physics: the world is `SwarmSim` (same arena, obstacles, aerodynamics and IMU noise model from the profile)
stepped at the sensor period with every drone's rotors driven directly (`DynamicsModel.rpm_command`), so
the project's own velocity controller is out of the loop. A PX4 motor command u maps linearly to rotor speed,
min_rpm + u (max_rpm - min_rpm), as Gazebo's motor model does; thrust then grows as u^2 (set PX4's
THR_MDL_FAC to 1, and MPC_THR_HOVER to `hover_command`). Motor numbering is translated in one place,
`px4_motor_order`, from the geometry, and rotor directions are checked there. Vehicle i flies drone i
(flat over the scenario's areas); the world origin is the configured home position on the ground.
Frames and units are converted by `sim_bullet.sitl.frames`.
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.profile import VehicleProfile
from flightstack.scenario import Scenario, load_scenario, with_overrides

from ..dynamics import ControllerState
from ..sim import SwarmSim, yaw_of
from .frames import _matrix_from_xyzw, enu_to_ned, flu_to_frd, quat_enu_flu_to_ned_frd

log = logging.getLogger(__name__)

DEFAULT_PORT_BASE = 4560
# PX4's SensorSource bits (simulator_mavlink): which HIL_SENSOR fields a message carries.
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111 << 3
FIELDS_MAG = 0b111 << 6
FIELDS_BARO = (1 << 9) | (1 << 11) | (1 << 12)  # abs_pressure, pressure_alt, temperature
FIELDS_ALL = FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELDS_BARO
LOCKSTEP_FLAG = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED

# PX4's generic quadrotor X (airframes 4001 and 10015 gazebo-classic_iris, CA_ROTORi_PX/PY/KM): rotor i's
# direction in body FRD (front-right, rear-left, front-left, rear-right) and its spin, +1 counter-clockwise
# seen from above (PX4: "use a positive KM for a rotor with CCW rotation"), the profile's convention too.
PX4_QUAD_X_FRD_XY = np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]])
PX4_QUAD_X_SPIN = np.array([1.0, 1.0, -1.0, -1.0])

EARTH_RADIUS_M = 6_371_000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH, used by its map projection
# International Standard Atmosphere, troposphere: sea-level pressure and temperature, lapse rate, and the
# exponent g0 M / (R L) of p = p0 (1 - L h / T0)^exponent.
ISA_P0_PA = 101_325.0
ISA_T0_K = 288.15
ISA_LAPSE_K_M = 0.0065
ISA_EXPONENT = 9.80665 * 0.0289644 / (8.3144598 * 0.0065)


@dataclass(frozen=True)
class GeoReference:
    """Where the world's origin (the floor under the arena's centre) is on Earth, and its magnetic field.

    Defaults: PX4 SITL's default home (Zurich, PX4_HOME_LAT/LON/ALT) and approximately the World Magnetic
    Model's field there. PX4 compares the measured field with its own WMM table (strength and inclination
    checks, tolerances of tenths of a gauss and tens of degrees), so set these to the home's values."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0  # above mean sea level
    declination_deg: float = 3.0  # east of true north positive
    inclination_deg: float = 63.5  # below the horizontal positive
    field_gauss: float = 0.48

    def field_ned_gauss(self) -> np.ndarray:
        d, i = math.radians(self.declination_deg), math.radians(self.inclination_deg)
        return self.field_gauss * np.array([math.cos(i) * math.cos(d), math.cos(i) * math.sin(d), math.sin(i)])


@dataclass(frozen=True)
class Px4SimConfig:
    port_base: int = DEFAULT_PORT_BASE  # vehicle i listens on port_base + i; 0: an ephemeral port each (tests)
    host: str = "127.0.0.1"  # "0.0.0.0" when PX4 runs elsewhere (a container)
    sensor_rate_hz: float = 250.0  # HIL_SENSOR rate = lockstep step rate
    physics_rate_hz: float = 1000.0  # an integer multiple of sensor_rate_hz
    gps_rate_hz: float = 10.0
    lockstep: bool = True
    real_time_factor: float | None = 1.0  # pace of the world; None: lockstep as fast as PX4 answers
    lockstep_timeout_s: float | None = None  # step anyway after this long without an answer (None: wait)
    geo: GeoReference = field(default_factory=GeoReference)
    start_on_ground: bool = True  # resting on the floor, rotors stopped (else hovering at the spawn altitude)
    heading_deg: float | None = None  # initial compass heading of every vehicle (None: the scenario's spawn yaw)
    # The profile has no barometer, magnetometer or GPS entry yet (the CF2.1 carries neither a
    # magnetometer nor a GPS; PX4 needs them for its default configuration). Assumptions:
    baro_sigma_pa: float = 1.2  # assumption: ~0.1 m of altitude noise, MEMS barometer order of magnitude
    mag_sigma_gauss: float = 0.005  # assumption: MEMS magnetometer order of magnitude
    gps_eph_m: float = 0.3  # reported accuracy only; the fix itself is the true position
    gps_epv_m: float = 0.4
    gps_satellites: int = 10
    send_timeout_s: float = 2.0  # a PX4 that does not read for this long is dropped

    def __post_init__(self) -> None:
        ratio = self.physics_rate_hz / self.sensor_rate_hz
        checks = [
            ("port_base", 0 <= self.port_base <= 65535, "must be in [0, 65535]"),
            ("sensor_rate_hz", 50 <= self.sensor_rate_hz <= 1000, "must be in [50, 1000] Hz"),
            (
                "physics_rate_hz",
                abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1 and self.physics_rate_hz <= 2000,
                f"must be an integer multiple of sensor_rate_hz ({self.sensor_rate_hz:g}) and <= 2000 Hz",
            ),
            ("gps_rate_hz", 0 < self.gps_rate_hz <= self.sensor_rate_hz, "must be in (0, sensor_rate_hz]"),
            (
                "real_time_factor",
                self.real_time_factor is None or self.real_time_factor > 0,
                "must be positive, or None",
            ),
            (
                "lockstep_timeout_s",
                self.lockstep_timeout_s is None or self.lockstep_timeout_s > 0,
                "must be positive, or None",
            ),
            ("baro_sigma_pa", self.baro_sigma_pa >= 0, "must be >= 0"),
            ("mag_sigma_gauss", self.mag_sigma_gauss >= 0, "must be >= 0"),
            ("geo.lat_deg", -90 < self.geo.lat_deg < 90, "must be in (-90, 90) degrees"),
            ("geo.lon_deg", -180 <= self.geo.lon_deg <= 180, "must be in [-180, 180] degrees"),
        ]
        for key, ok, allowed in checks:
            if not ok:
                raise ValueError(f"Px4SimConfig.{key} {allowed}, got {getattr(self, key.split('.')[0])!r}")

    @property
    def period_us(self) -> int:
        return round(1e6 / self.sensor_rate_hz)


# -- the pieces that carry physics and conventions (pure functions, tested on their own) --------------
def px4_motor_order(profile: VehicleProfile) -> np.ndarray:
    """(4,) the profile's motor index driven by PX4 output j: `rpm[:, order] = command[:, :4]`.

    Matched by rotor direction in the body (nearest azimuth), then checked: a permutation, and each pair
    spinning the same way, or the airframe is not PX4's quad X and PX4's mixer would fly it wrongly."""
    xy_frd = profile.motor_positions_m[:, :2] * np.array([1.0, -1.0])
    xy_frd /= np.linalg.norm(xy_frd, axis=1, keepdims=True)
    px4 = PX4_QUAD_X_FRD_XY / np.linalg.norm(PX4_QUAD_X_FRD_XY, axis=1, keepdims=True)
    order = np.argmax(px4 @ xy_frd.T, axis=1)
    spin = np.asarray(profile.motors.spin, dtype=float)
    if sorted(order.tolist()) != [0, 1, 2, 3] or not np.array_equal(spin[order], PX4_QUAD_X_SPIN):
        raise ValueError(
            f"profile {profile.source}: motors.angles/spin {list(profile.motors.angles_rad)}/{list(spin)} do not "
            "form PX4's quadrotor X (front-right and rear-left counter-clockwise, front-left and rear-right clockwise)"
        )
    return order


def hover_command(profile: VehicleProfile) -> float:
    """The PX4 motor command (all four equal) that carries the weight in free air: MPC_THR_HOVER's value."""
    lo = profile.motors.min_rpm
    return (profile.hover_rpm - lo) / (profile.max_rpm - lo)


def rpm_from_commands(
    commands: np.ndarray, armed: np.ndarray, order: np.ndarray, profile: VehicleProfile
) -> np.ndarray:
    """(V, 4) rotor speed commands in the profile's motor order from PX4's (V, 4) outputs in [0, 1].

    Non-finite commands count as 0 and everything is clipped to [0, 1]; a disarmed vehicle's rotors stop."""
    u = np.clip(np.nan_to_num(np.asarray(commands, dtype=float), nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    u = np.where(np.asarray(armed, dtype=bool)[:, None], u, 0.0)
    lo = profile.motors.min_rpm
    rpm = np.empty_like(u)
    rpm[:, order] = lo + u * (profile.max_rpm - lo)
    return rpm


def isa_pressure_pa(alt_m: np.ndarray) -> np.ndarray:
    """Static pressure of the International Standard Atmosphere at `alt_m` above mean sea level."""
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * np.asarray(alt_m) / ISA_T0_K) ** ISA_EXPONENT


def isa_altitude_m(pressure_pa: np.ndarray) -> np.ndarray:
    """Pressure altitude: the inverse of `isa_pressure_pa`."""
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (np.asarray(pressure_pa) / ISA_P0_PA) ** (1.0 / ISA_EXPONENT))


def isa_temperature_c(alt_m: np.ndarray) -> np.ndarray:
    return ISA_T0_K - ISA_LAPSE_K_M * np.asarray(alt_m) - 273.15


def geodetic_from_enu(pos_enu: np.ndarray, geo: GeoReference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, alt_m above mean sea level) of world positions, on the tangent plane at the origin
    (metres to degrees as PX4's map projection does; the arena is metres wide)."""
    pos = np.asarray(pos_enu, dtype=float)
    lat = geo.lat_deg + np.degrees(pos[..., 1] / EARTH_RADIUS_M)
    lon = geo.lon_deg + np.degrees(pos[..., 0] / (EARTH_RADIUS_M * math.cos(math.radians(geo.lat_deg))))
    return lat, lon, geo.alt_m + pos[..., 2]


def magnetometer_frd(quat_xyzw: np.ndarray, geo: GeoReference) -> np.ndarray:
    """(V, 3) the Earth's field in body FRD, gauss, for attitudes [x, y, z, w] (body FLU to world ENU)."""
    world_from_body = _matrix_from_xyzw(np.asarray(quat_xyzw, dtype=float))  # body FLU -> world ENU
    field_enu = enu_to_ned(geo.field_ned_gauss())  # the map is its own inverse
    return flu_to_frd(np.einsum("vij,i->vj", world_from_body, field_enu))  # R^T b


# -- one PX4 connection ------------------------------------------------------------------------------
class _MavlinkStream:
    """pymavlink's parser with resynchronisation. On a frame whose checksum fails, or whose message id it
    does not know (it cannot check those), pymavlink drops the whole frame it believed in, and a garbled
    length can thereby swallow the good frames after it; a start byte at the end of garbage waits for bytes
    that never come, while in lockstep PX4 sends nothing more. Here such a frame gives back everything after
    its first byte, and `unstick` does the same for a frame that has waited too long, so an actuator message
    is never lost to the bytes before it."""

    def __init__(self) -> None:
        # Sender ids 1/200 as Gazebo classic's interface uses; PX4 does not check them.
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)
        self.mav.robust_parsing = True  # bad bytes become BAD_DATA messages instead of exceptions
        self.bad = 0

    @property
    def buffered(self) -> int:
        return len(self.mav.buf) - self.mav.buf_index

    def feed(self, data: bytes) -> list[Any]:
        out = []
        msg = self.mav.parse_char(data)
        while msg is not None:
            if isinstance(msg, mavlink2.MAVLink_unknown) or msg.get_type() == "BAD_DATA":
                self.bad += 1
                if getattr(msg, "reason", "") != "Bad prefix" and len(msg.data) > 1:
                    self._put_back(bytes(msg.data[1:]))
            else:
                out.append(msg)
            msg = self.mav.parse_char(b"")
        return out

    def unstick(self) -> list[Any]:
        """Everything buffered is stale: drop start bytes until what follows them parses (<= 280 bytes)."""
        out = []
        while self.buffered:
            self.bad += 1
            rest = bytes(self.mav.buf[self.mav.buf_index + 1 :])
            self.mav.buf, self.mav.buf_index = bytearray(), 0
            out += self.feed(rest)
        return out

    def _put_back(self, data: bytes) -> None:
        self.mav.buf = bytearray(data) + self.mav.buf[self.mav.buf_index :]
        self.mav.buf_index = 0


class _Link:
    """Vehicle i's end: its listening socket, its PX4 connection and what that PX4 last commanded."""

    def __init__(self, index: int, listener: socket.socket) -> None:
        self.index = index
        self.listener = listener
        self.port = listener.getsockname()[1]
        self.conn: socket.socket | None = None
        self.last_receive = 0.0  # time.monotonic() of the last bytes from PX4
        self.connections = 0
        self.bad_packets = 0  # of earlier connections; `bad` adds the current one's
        self.actuator_messages = 0
        self.stream = _MavlinkStream()
        self._reset()

    @property
    def bad(self) -> int:
        return self.bad_packets + self.stream.bad

    def _reset(self) -> None:
        self.bad_packets += self.stream.bad
        self.stream = _MavlinkStream()
        self.commands = np.zeros(4)
        self.armed = False
        self.lockstep = False  # PX4 answered with its lockstep flag: the world waits for it
        self.awaiting = False  # a HIL_SENSOR went out and its HIL_ACTUATOR_CONTROLS is not back yet
        self.state_every = 0  # HIL_STATE_QUATERNION every this many steps; 0: not asked for

    def attach(self, conn: socket.socket) -> None:
        self._reset()
        self.conn = conn
        self.connections += 1

    def detach(self) -> socket.socket | None:
        conn, self.conn = self.conn, None
        self._reset()
        return conn


class Px4SimulatorServer:
    """The swarm world serving PX4's simulator interface, one TCP port per vehicle.

    `serve()` runs the loop in the calling thread until `stop()`, a sim-time or wall-time limit; `start()`
    runs it in a background thread. Use as a context manager so that sockets and PyBullet are closed."""

    def __init__(
        self,
        scenario: Scenario | str | Path = "formation",
        config: Px4SimConfig | None = None,
        profile: VehicleProfile | None = None,
        seed: int | None = None,
        **overrides: Any,
    ) -> None:
        self.config = config or Px4SimConfig()
        cfg = self.config
        base = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        base = with_overrides(base, **overrides)
        hil = {
            "physics.rate_hz": cfg.physics_rate_hz,
            "physics.policy_rate_hz": cfg.sensor_rate_hz,
            # A vehicle resting on the floor is where PX4 starts and lands, not a crash.
            "physics.crash_on": [kind for kind in base.physics.crash_on if kind != "ground"],
            # PX4 reads none of these; ray casting at 250 Hz would cost more than the physics.
            "sensors.rays": False,
            "sensors.range_down": False,
            "sensors.uwb": False,
        }
        self.sim = SwarmSim(with_overrides(base, **hil), profile, seed)
        self.profile = self.sim.profile
        self.count = self.sim.count
        self.motor_order = px4_motor_order(self.profile)
        self.period_s = 1.0 / cfg.sensor_rate_hz
        self.gps_every = max(1, round(cfg.sensor_rate_hz / cfg.gps_rate_hz))
        scale = 1.0 if self.sim.scenario.sensors.noise else 0.0
        self._baro_sigma_pa = scale * cfg.baro_sigma_pa
        self._mag_sigma = scale * cfg.mag_sigma_gauss
        self._rng = np.random.default_rng([self.sim.episode_seed[0], 4560])  # own stream: mag and baro noise
        self._zero_velocity = np.zeros((self.count, 3))
        self._place_vehicles()
        self._load_kernel()
        self.steps = 0
        self.crashes: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._selector = selectors.DefaultSelector()
        self._closed = False
        self._links: list[_Link] = []
        for i in range(self.count):
            self._links.append(self._listen(i))
        self._pace_origin: tuple[float, int, float] | None = None  # (wall time, step, rate factor)

    # -- set-up ----------------------------------------------------------------------------------
    def _place_vehicles(self) -> None:
        state, dyn, cfg = self.sim.state, self.sim.dynamics, self.config
        if cfg.heading_deg is not None:
            yaw = math.pi / 2 - math.radians(cfg.heading_deg)
            state.quat[:] = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        if cfg.start_on_ground:
            state.pos[:, 2] = self.profile.airframe.rest_height_m
            state.vel[:] = 0.0
            state.omega[:] = 0.0
            state.rpm[:] = self.profile.motors.min_rpm
        dyn.rpm_command[:] = state.rpm
        # At rest, level, on the floor or hovering: the accelerometer's truth is +g up before the first step.
        dyn.specific_force[:] = [0.0, 0.0, self.profile.gravity_m_s2]
        self.sim.sensors_frame = self.sim.sense()

    def _load_kernel(self) -> None:
        """Load (or compile) the physics kernel now, with zero substeps on a copy, rather than on PX4's first
        step, which would otherwise wait for the compilation."""
        n = self.count
        self.sim.dynamics.step(
            self.sim.state.copy(), ControllerState.zeros(n), 0, self._zero_velocity, np.zeros(n), np.full(n, np.nan),
            np.ones(n, dtype=bool), np.ones(n, dtype=bool),
        )  # fmt: skip

    def _listen(self, index: int) -> _Link:
        port = 0 if self.config.port_base == 0 else self.config.port_base + index
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.config.host, port))
        except OSError:
            listener.close()
            self.close()
            raise
        listener.listen(1)
        listener.setblocking(False)
        link = _Link(index, listener)
        self._selector.register(listener, selectors.EVENT_READ, (self._accept, link))
        log.info("vehicle %d: waiting for PX4 on tcp %s:%d", index, self.config.host, link.port)
        return link

    @property
    def ports(self) -> list[int]:
        return [link.port for link in self._links]

    @property
    def time_us(self) -> int:
        """HIL time of the current state; it starts at one period, since PX4 reads a zero timestamp as 'never'."""
        return (self.steps + 1) * self.config.period_us

    @property
    def sim_time_s(self) -> float:
        return self.steps * self.period_s

    # -- the loop --------------------------------------------------------------------------------
    def serve(self, max_sim_s: float | None = None, max_wall_s: float | None = None) -> dict[str, Any]:
        """Run until `stop()`, until `max_sim_s` of world time or `max_wall_s` of wall time; returns a summary.

        While no PX4 is connected the world waits (its time does not move)."""
        started = time.monotonic()
        start_steps = self.steps
        while not self._stop.is_set():
            if max_wall_s is not None and time.monotonic() - started >= max_wall_s:
                break
            if max_sim_s is not None and self.sim_time_s >= max_sim_s - 1e-9:
                break
            self._poll(0.0)
            self._unstick()
            if not any(link.conn for link in self._links):
                self._pace_origin = None
                self._poll(0.05)
                continue
            self._send_sensors()
            if not self._wait_for_answers():
                break
            self._pace()
            self._advance()
        wall = time.monotonic() - started
        return self.summary(self.steps - start_steps, wall)

    def summary(self, steps: int | None = None, wall_s: float | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "vehicles": self.count,
            "ports": self.ports,
            "steps": self.steps,
            "sim_time_s": self.sim_time_s,
            "connections": [link.connections for link in self._links],
            "connected": [link.conn is not None for link in self._links],
            "lockstep": [link.lockstep for link in self._links],
            "actuator_messages": [link.actuator_messages for link in self._links],
            "bad_packets": [link.bad for link in self._links],
            "crashes": [{"t_s": t, "vehicle": v} for t, v in self.crashes],
        }
        if steps is not None and wall_s is not None:
            out["wall_s"] = wall_s
            out["steps_per_s"] = steps / wall_s if wall_s > 0 else 0.0
        return out

    def start(self) -> Px4SimulatorServer:
        """Serve in a background thread (until `stop()`)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, name="px4-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop()
        for link in self._links:
            self._drop(link, "server closed")
            self._selector.unregister(link.listener)
            link.listener.close()
        self._links = []
        self._selector.close()
        self.sim.close()

    def __enter__(self) -> Px4SimulatorServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sockets ---------------------------------------------------------------------------------
    def _poll(self, timeout_s: float) -> None:
        for key, _ in self._selector.select(max(timeout_s, 0.0)):
            handler, link = key.data
            handler(link)

    def _accept(self, link: _Link) -> None:
        try:
            conn, addr = link.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if link.conn is not None:
            self._drop(link, "replaced by a new connection")
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(self.config.send_timeout_s)
        link.attach(conn)
        self._selector.register(conn, selectors.EVENT_READ, (self._read, link))
        self._pace_origin = None
        log.info("vehicle %d: PX4 connected from %s:%d", link.index, *addr[:2])

    def _drop(self, link: _Link, why: str) -> None:
        conn = link.detach()
        if conn is None:
            return
        self._selector.unregister(conn)
        conn.close()
        log.info("vehicle %d: PX4 connection closed (%s)", link.index, why)

    def _read(self, link: _Link) -> None:
        try:
            data = link.conn.recv(65536)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return
        except OSError as exc:
            self._drop(link, f"receive failed: {exc}")
            return
        if not data:
            self._drop(link, "PX4 closed it")
            return
        link.last_receive = time.monotonic()
        self._handle_all(link, link.stream.feed, data)

    def _handle_all(self, link: _Link, parse: Callable[..., list[Any]], *data: bytes) -> None:
        try:
            messages = parse(*data)
        except Exception as exc:  # untrusted bytes: no parser failure may stop the world
            link.bad_packets += link.stream.bad + 1
            link.stream = _MavlinkStream()
            log.debug("vehicle %d: unparsable bytes (%s), parser reset", link.index, exc)
            return
        for msg in messages:
            self._handle(link, msg)

    def _handle(self, link: _Link, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HIL_ACTUATOR_CONTROLS":
            link.commands = np.asarray(msg.controls[:4], dtype=float)
            link.armed = bool(msg.mode & ARMED_FLAG)
            link.actuator_messages += 1
            if self.config.lockstep and msg.flags & LOCKSTEP_FLAG and not link.lockstep:
                link.lockstep = True
                log.info("vehicle %d: lockstep from t = %.3f s", link.index, self.sim_time_s)
            link.awaiting = False
        elif kind == "COMMAND_LONG" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg.param1 == mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION and math.isfinite(msg.param2):
                interval_us = msg.param2
                link.state_every = 0 if interval_us < 0 else max(1, round(interval_us / self.config.period_us))

    def _unstick(self) -> None:
        """A frame begun 0.1 s ago and never finished is garbage (PX4 sends each frame at once): re-read what
        it holds, or a lockstep answer inside it would be lost and the world would wait forever."""
        now = time.monotonic()
        for link in self._links:
            if link.conn is not None and link.stream.buffered and now - link.last_receive > 0.1:
                self._handle_all(link, link.stream.unstick)

    def _send(self, link: _Link, payload: bytes) -> None:
        try:
            link.conn.sendall(payload)
        except OSError as exc:  # a timeout included: a PX4 that stopped reading
            self._drop(link, f"send failed: {exc}")

    # -- one step --------------------------------------------------------------------------------
    def _send_sensors(self) -> None:
        """The current state's HIL_SENSOR (and HIL_GPS, HIL_STATE_QUATERNION when due) to every PX4."""
        sim, cfg, state = self.sim, self.config, self.sim.state
        frame = sim.sensors_frame
        n = self.count
        accel = flu_to_frd(frame.accel_m_s2)
        gyro = flu_to_frd(frame.gyro_rad_s)
        mag = magnetometer_frd(state.quat, cfg.geo) + self._rng.normal(0.0, 1.0, (n, 3)) * self._mag_sigma
        lat, lon, alt = geodetic_from_enu(state.pos, cfg.geo)
        pressure = isa_pressure_pa(alt) + self._rng.normal(0.0, 1.0, n) * self._baro_sigma_pa
        pressure_alt = isa_altitude_m(pressure)
        temperature = isa_temperature_c(alt)
        gps_due = self.steps % self.gps_every == 0
        vel_ned = enu_to_ned(state.vel)
        t_us = self.time_us
        for link in self._links:
            if link.conn is None:
                continue
            i, mav = link.index, link.stream.mav
            parts = [
                mav.hil_sensor_encode(
                    t_us, *accel[i].tolist(), *gyro[i].tolist(), *mag[i].tolist(),
                    float(pressure[i]) * 0.01, 0.0, float(pressure_alt[i]), float(temperature[i]), FIELDS_ALL,
                ).pack(mav)
            ]  # fmt: skip
            if gps_due:
                parts.append(self._gps_message(mav, t_us, lat[i], lon[i], alt[i], vel_ned[i]))
            if link.state_every and self.steps % link.state_every == 0:
                parts.append(self._state_message(mav, t_us, i, lat[i], lon[i], alt[i], vel_ned[i]))
            link.awaiting = link.lockstep
            self._send(link, b"".join(parts))

    def _gps_message(self, mav: Any, t_us: int, lat: float, lon: float, alt: float, vel_ned: np.ndarray) -> bytes:
        cfg = self.config
        ground_speed = math.hypot(vel_ned[0], vel_ned[1])
        cog = round(math.degrees(math.atan2(vel_ned[1], vel_ned[0])) % 360.0 * 100) % 36000
        return mav.hil_gps_encode(
            t_us, 3, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            round(cfg.gps_eph_m * 100), round(cfg.gps_epv_m * 100), min(round(ground_speed * 100), 65534),
            *(int(np.clip(round(v * 100), -32767, 32767)) for v in vel_ned),
            cog if ground_speed >= 0.01 else 65535, cfg.gps_satellites,
        ).pack(mav)  # fmt: skip

    def _state_message(
        self, mav: Any, t_us: int, i: int, lat: float, lon: float, alt: float, vel_ned: np.ndarray
    ) -> bytes:
        state = self.sim.state
        q_wxyz = quat_enu_flu_to_ned_frd(state.quat[i])
        rates = flu_to_frd(state.omega[i])
        accel_mg = flu_to_frd(self.sim.dynamics.specific_force[i]) / self.profile.gravity_m_s2 * 1000.0
        speed_cm_s = min(round(float(np.linalg.norm(vel_ned)) * 100), 65535)
        return mav.hil_state_quaternion_encode(
            t_us, q_wxyz.tolist(), *rates.tolist(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            *(int(np.clip(round(v * 100), -32767, 32767)) for v in vel_ned), speed_cm_s, speed_cm_s,
            *(int(np.clip(round(a), -32767, 32767)) for a in accel_mg),
        ).pack(mav)  # fmt: skip

    def _wait_for_answers(self) -> bool:
        """Block until every lockstepped PX4 answered the last HIL_SENSOR (or left); False on stop()."""
        since = time.monotonic()
        warn_at = since + 5.0
        timeout = self.config.lockstep_timeout_s
        while any(link.awaiting for link in self._links):
            if self._stop.is_set():
                return False
            self._poll(0.1)
            self._unstick()
            now = time.monotonic()
            if timeout is not None and now - since > timeout:
                late = [link.index for link in self._links if link.awaiting]
                log.warning("vehicles %s: no HIL_ACTUATOR_CONTROLS for %.1f s, stepping anyway", late, timeout)
                for link in self._links:
                    link.awaiting = False
            elif now > warn_at:
                late = [link.index for link in self._links if link.awaiting]
                log.warning("vehicles %s: lockstep waiting for HIL_ACTUATOR_CONTROLS since %.0f s", late, now - since)
                warn_at = now + 5.0
        return True

    def _pace(self) -> None:
        """Hold the world to `real_time_factor` (real time while no vehicle is in lockstep yet)."""
        in_lockstep = any(link.lockstep and link.conn for link in self._links)
        factor = self.config.real_time_factor
        if factor is None:
            if in_lockstep:
                self._pace_origin = None
                return
            factor = 1.0
        now = time.monotonic()
        if self._pace_origin is None or self._pace_origin[2] != factor:
            self._pace_origin = (now, self.steps, factor)
        origin_wall, origin_step, _ = self._pace_origin
        target = origin_wall + (self.steps + 1 - origin_step) * self.period_s / factor
        if target < now - 0.1:  # far behind (a slow PX4, a debugger): start a new origin rather than rush
            self._pace_origin = (now, self.steps, factor)
            return
        while (remaining := target - time.monotonic()) > 0 and not self._stop.is_set():
            self._poll(remaining)

    def _advance(self) -> None:
        """Fly every drone one sensor period on its PX4's latest motor commands."""
        commands = np.stack([link.commands for link in self._links])
        armed = np.array([link.armed and link.conn is not None for link in self._links])
        self.sim.dynamics.rpm_command[:] = rpm_from_commands(commands, armed, self.motor_order, self.profile)
        result = self.sim.step(self._zero_velocity)
        self.steps += 1
        for drone in np.flatnonzero(result.crashed).tolist():
            self._lay_down(drone)

    def _lay_down(self, drone: int) -> None:
        """A crashed drone lies level on the floor at rest (the simulator stops moving it), so that its PX4
        reads a vehicle that is down rather than one frozen in mid-air."""
        state = self.sim.state
        yaw = float(yaw_of(state.quat[drone : drone + 1])[0])
        state.pos[drone, 2] = self.profile.airframe.rest_height_m
        state.vel[drone] = 0.0
        state.omega[drone] = 0.0
        state.rpm[drone] = 0.0
        state.quat[drone] = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        self.sim.dynamics.specific_force[drone] = [0.0, 0.0, self.profile.gravity_m_s2]
        self.crashes.append((self.sim_time_s, drone))
        log.warning("vehicle %d crashed at t = %.2f s; it lies on the floor", drone, self.sim_time_s)


def serve_px4(
    scenario: Scenario | str | Path = "formation",
    *,
    drones: int | None = None,
    port_base: int = DEFAULT_PORT_BASE,
    host: str = "127.0.0.1",
    lockstep: bool = True,
    real_time_factor: float | None = 1.0,
    geo: GeoReference | None = None,
    seed: int | None = None,
    max_sim_s: float | None = None,
    max_wall_s: float | None = None,
    on_listening: Callable[[list[int]], None] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """`sim-bullet sitl --px4-sim`: serve PX4's simulator interface for every drone of `scenario`.

    Blocks until Ctrl-C or a limit; the headless short form is `serve_px4(..., port_base=0, max_wall_s=1)`.
    `on_listening(ports)` is called once every port listens (it must not block). Returns the summary."""
    if drones is not None:
        overrides["swarm.drones"] = drones
    config = Px4SimConfig(
        port_base=port_base, host=host, lockstep=lockstep, real_time_factor=real_time_factor, geo=geo or GeoReference()
    )
    with Px4SimulatorServer(scenario, config, seed=seed, **overrides) as server:
        if on_listening is not None:
            on_listening(server.ports)
        try:
            return server.serve(max_sim_s=max_sim_s, max_wall_s=max_wall_s)
        except KeyboardInterrupt:
            return server.summary()


__all__ = [
    "GeoReference",
    "Px4SimConfig",
    "Px4SimulatorServer",
    "geodetic_from_enu",
    "hover_command",
    "isa_altitude_m",
    "isa_pressure_pa",
    "magnetometer_frd",
    "px4_motor_order",
    "rpm_from_commands",
    "serve_px4",
]
