"""The MAVSDK vehicle link: one PX4-style vehicle over MAVLink, through MAVSDK 4.x (native binding, asyncio).

`MavsdkLink` implements `flightstack.vehicle.VehicleLink`. It owns one `Mavsdk` instance (ground-station
component) with one connection, found by its first autopilot. The order of a flight is the MAVSDK examples':

    link = MavsdkLink(0, "udpin://0.0.0.0:14540")
    await link.connect(timeout_s=10)      # heartbeat, then health: position estimates ok, armable
    await link.arm()
    await link.takeoff(1.0)               # world z (ENU, metres); returns there, climb settled
    await link.send(Setpoint.velocity((0.5, 0, 0), altitude_m=1.0))  # the setpoint, then offboard.start()
    ...                                   # one send per tick; telemetry() is the newest snapshot
    await link.land()                     # returns on the ground, disarmed
    await link.close()

Telemetry arrives in callbacks, one per stream (position and velocity, attitude, IMU, downward range, armed,
in air, landed state, flight mode, battery, health, status text) plus the horizontal range rays, which MAVSDK
has no plugin for: they come as OBSTACLE_DISTANCE through the mavlink_direct plugin. Each handler runs on the
event loop and only stores what arrives; `telemetry()` assembles the newest values, never blocking.
Conversions NED/FRD -> ENU/FLU happen in `flightstack.frames` only.

Errors: a command the vehicle refuses raises `CommandDenied` (MAVSDK's result name plus the vehicle's own
reason when it sent one as STATUSTEXT), no answer or a condition not reached in time raises `VehicleTimeout`;
every await is bounded, so a silent vehicle cannot hang the loop. Offboard: the first VELOCITY / POSITION /
HOVER setpoint is set before `offboard.start()`, as PX4 requires; MAVSDK then repeats the newest one at
20 Hz. When the vehicle leaves offboard for Hold (PX4's offboard-loss failsafe, an operator's pause), the
next setpoint enters it again; when it leaves for Land or Return (an operator's land or e-stop, a failsafe
that lands), the next setpoint raises `VehicleLanding` instead: nobody's landing is taken back. LAND commands
PX4's land mode once; after that only a new `takeoff()` accepts setpoints again.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import threading
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionError, ActionResult
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage
from mavsdk.asyncio.plugins.offboard import OffboardError, OffboardResult, PositionNedYaw, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, Health, LandedState, TelemetryError
from mavsdk.plugins.action import Action
from mavsdk.plugins.mavlink_direct import MavlinkDirect
from mavsdk.plugins.offboard import Offboard
from mavsdk.plugins.telemetry import Telemetry as TelemetryPlugin

from . import frames
from .profile import load_profile
from .vehicle import (
    Clock,
    CommandDenied,
    Setpoint,
    SetpointKind,
    Telemetry,
    VehicleError,
    VehicleLanding,
    VehicleLinkLost,
    VehicleTimeout,
    WallClock,
)

DEFAULT_ADDRESS = "udpin://0.0.0.0:14540"  # PX4 SITL vehicle 0's offboard/API link
COMMAND_TIMEOUT_S = 5.0  # one command and its ack (MAVSDK retries three times at 0.5 s before it gives up)
TELEMETRY_RATE_HZ = 50.0  # position, attitude and IMU streams; the onboard loop runs at up to ~50 Hz
TAKEOFF_TOLERANCE_M = 0.1
TAKEOFF_SETTLED_M_S = 0.05  # takeoff returns with the climb settled, so the first setpoint starts from a hover
MIN_TAKEOFF_HEIGHT_M = 0.1  # PX4's MIS_TAKEOFF_ALT lower bound
LINK_SILENT_S = 1.0  # no telemetry at all for this long: an unanswered command means the link is lost
OFFBOARD_ENTRY_GRACE_S = 1.5  # after start(), a heartbeat from before the switch may still say "not offboard"
YAW_LEAD_MAX_RAD = 0.5  # an integrated yaw-rate target runs at most this far ahead of the measured yaw
YAW_STEP_MAX_S = 0.5  # a longer gap between setpoints integrates the yaw rate over this long only
STATUS_TEXT_WAIT_S = 0.3  # how long a refusal waits for the vehicle's reason (STATUSTEXT follows the ack)
POLL_S = 0.02  # condition waits look at the telemetry snapshot this often
SHUTDOWN_TIMEOUT_S = 3.0
SET_MESSAGE_INTERVAL = 511  # MAV_CMD_SET_MESSAGE_INTERVAL
OBSTACLE_DISTANCE_ID, DISTANCE_SENSOR_ID = 330, 132  # MAVLink message ids
UNKNOWN_DISTANCE_CM = 65535  # OBSTACLE_DISTANCE: no reading for this ray
BODY_FRD = 12  # MAV_FRAME_BODY_FRD: OBSTACLE_DISTANCE angles relative to the vehicle's heading

_NO_ANSWER_ACTION = (ActionResult.TIMEOUT, ActionResult.NO_SYSTEM, ActionResult.CONNECTION_ERROR)
_NO_ANSWER_OFFBOARD = (OffboardResult.TIMEOUT, OffboardResult.NO_SYSTEM, OffboardResult.CONNECTION_ERROR)
_LANDING_MODES = (FlightMode.LAND, FlightMode.RETURN_TO_LAUNCH)  # someone else lands it: not taken back
_log = logging.getLogger(__name__)


def missing_health(health: Health | None, require_global_position: bool, armed: bool = False) -> list[str]:
    """What keeps a vehicle from being ready to fly, in words (empty: ready). An armed vehicle (one that was
    flying when this link connected) need not pass the pre-arm checks again."""
    if health is None:
        return ["no health report (SYS_STATUS)"]
    checks = [("local position", health.is_local_position_ok)]
    if require_global_position:
        checks.insert(0, ("global position", health.is_global_position_ok))
    if not armed:
        checks.append(("armable (pre-arm checks)", health.is_armable))
    return [name for name, ok in checks if not ok]


def rays_from_obstacle_distance(fields: dict[str, Any]) -> np.ndarray | None:
    """OBSTACLE_DISTANCE fields (as mavlink_direct's JSON) -> rays in metres, counter-clockwise from forward.

    The ray count is 360 / increment; a ray beyond max_distance (nothing in range) reads max_distance, as the
    simulator's ray sensor does; an unknown ray (65535) reads NaN. None for a message this link cannot place:
    no increment, or angles not relative to the body (frame other than BODY_FRD)."""
    increment = float(fields.get("increment_f") or fields.get("increment") or 0.0)
    if increment <= 0.0 or fields.get("frame", BODY_FRD) != BODY_FRD:
        return None
    distances = np.asarray(fields["distances"], dtype=float)
    count = min(len(distances), round(360.0 / increment))
    distances = distances[:count]
    max_cm = float(fields["max_distance"])
    metres = np.where(distances == UNKNOWN_DISTANCE_CM, np.nan, np.minimum(distances, max_cm) / 100.0)
    steps = float(fields.get("angle_offset", 0.0)) / increment  # the first ray's clockwise angle, in rays
    if abs(steps - round(steps)) > 1e-3:
        return None
    return frames.rays_cw_to_ccw(np.roll(metres, round(steps)))


def in_thread(call: Callable[[], Any]) -> Awaitable[Any]:
    """A blocking MAVSDK call (one that waits for the vehicle's answer) in a daemon thread of its own.

    Not in the event loop's executor: a call whose vehicle has gone silent can block past its caller's
    timeout, and for good once its Mavsdk instance is released under it (MAVSDK 4 never answers it then),
    and `asyncio.run` joins every executor thread on its way out, so one such call would hang the process
    at its exit. A daemon thread is left behind instead; its answer, if it ever comes, is dropped."""
    loop = asyncio.get_running_loop()
    future: asyncio.Future[Any] = loop.create_future()

    def settle(result: Any, error: BaseException | None) -> None:
        if not future.done():
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)

    def run() -> None:
        try:
            result, error = call(), None
        except BaseException as exc:  # handed to the awaiting coroutine
            result, error = None, exc
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits any more
            loop.call_soon_threadsafe(settle, result, error)

    threading.Thread(target=run, name="mavsdk call", daemon=True).start()
    return future


def _copy(array: np.ndarray | None) -> np.ndarray | None:
    return None if array is None else array.copy()


class MavsdkLink:
    """`VehicleLink` over MAVSDK for drone `drone_id` (see the module docstring).

    address: the MAVSDK connection URL (PX4 SITL vehicle i: udpin://0.0.0.0:{14540 + i}). clock: the loop's
    clock, which stamps telemetry (default: the wall clock). command_timeout_s: bound of one command and its
    ack. telemetry_rate_hz: the rate asked for the position, attitude and IMU streams.
    require_global_position: connect() also waits for a global position estimate (indoor vehicles with
    motion capture have only a local one). gravity_m_s2: removed from the accelerometer (default: the
    default vehicle profile's).
    """

    def __init__(
        self,
        drone_id: int,
        address: str = DEFAULT_ADDRESS,
        *,
        clock: Clock | None = None,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
        telemetry_rate_hz: float = TELEMETRY_RATE_HZ,
        require_global_position: bool = True,
        gravity_m_s2: float | None = None,
    ) -> None:
        if gravity_m_s2 is None:
            gravity_m_s2 = load_profile().gravity_m_s2
        self.drone_id = drone_id
        self.address = address
        self.clock = clock or WallClock()
        self.command_timeout_s = command_timeout_s
        self.telemetry_rate_hz = telemetry_rate_hz
        self.require_global_position = require_global_position
        self.gravity_m_s2 = gravity_m_s2
        self.system_id: int | None = None
        self._sdk: Mavsdk | None = None
        self._telemetry: TelemetryPlugin | None = None
        self._action: Action | None = None
        self._offboard: Offboard | None = None
        self._direct: MavlinkDirect | None = None
        self._connected = False
        self._closed = False
        # offboard state
        self._offboard_started_s: float | None = None  # when offboard.start() last succeeded; None: not ours
        self._landing = False
        self._yaw_target_enu: float | None = None
        self._last_send_s = -math.inf
        # newest telemetry, as the background tasks store it (world ENU)
        self._stamp_s = -math.inf
        self._position: np.ndarray | None = None
        self._position_stamp_s = -math.inf
        self._velocity: np.ndarray | None = None
        self._rotation: np.ndarray | None = None
        self._yaw = 0.0
        self._accel: np.ndarray | None = None
        self._range_down: float | None = None
        self._rays: np.ndarray | None = None
        self._armed = False
        self._in_air = False
        self._landed_state = LandedState.UNKNOWN
        self._flight_mode = FlightMode.UNKNOWN
        self._battery_fraction = 1.0
        self._battery_voltage_v = math.nan
        self._health: Health | None = None
        self._status_texts: list[tuple[float, str]] = []

    @property
    def name(self) -> str:
        return f"vehicle {self.drone_id} ({self.address})"

    # -- connection --------------------------------------------------------------------------------
    async def connect(self, timeout_s: float = 10.0) -> None:
        """Open the connection, wait for the first autopilot, start the telemetry, wait until ready to arm."""
        if self._closed:
            raise VehicleError(f"{self.name}: connect on a closed link")
        if self._connected:
            return
        deadline = self.clock.now() + timeout_s
        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            try:
                await asyncio.wait_for(self._sdk.add_any_connection(self.address), self.command_timeout_s)
            except MavsdkConnectionError as exc:
                raise VehicleError(f"{self.name}: cannot open the connection: {exc}") from exc
            system = await asyncio.wait_for(self._sdk.first_autopilot(max(self._left(deadline), 0.0)), timeout_s + 1)
            if system is None:
                raise VehicleTimeout(f"{self.name}: no autopilot heartbeat within {timeout_s:g} s")
            self.system_id = await system.get_system_id()
            self._action = Action(system._system)  # its blocking calls run in `in_thread`
            # Offboard through MAVSDK's synchronous plugin: setting a setpoint only stores it and queues one
            # message (nothing is awaited), so `send` calls it directly, where the asynchronous wrapper would
            # hand every setpoint to a thread pool and back, two thread switches inside each tick; start and
            # stop, which wait for the vehicle's answer, run in a thread of their own (`in_thread`).
            # One plugin instance for both: MAVSDK refuses to start offboard on an instance that has no
            # setpoint of its own. `_system` is the binding's synchronous system (its version is pinned).
            self._offboard = Offboard(system._system)
            self._telemetry = TelemetryPlugin(system._system)
            self._direct = MavlinkDirect(system._system)
            self._start_telemetry()
            await self._set_rates(deadline)
            await self._wait(lambda: not self._missing(), deadline, lambda: "not ready: " + ", ".join(self._missing()))
        except BaseException:
            await self._release()
            raise
        self._connected = True

    def _start_telemetry(self) -> None:
        """Subscribe every stream through MAVSDK's synchronous plugins: their callbacks run on MAVSDK's own
        thread and only hand the message to the event loop, where its handler stores it. The work done
        under the GIL on that thread stays as short as it can be, so it seldom holds up the control loop's
        tick, and the handler needs no queue and no task switch per message (the asynchronous binding
        queues every message for an async generator: several task switches each, at hundreds a second)."""
        telemetry, direct = self._telemetry, self._direct
        assert telemetry is not None and direct is not None  # set by connect
        for name, subscribe, handle in (
            ("position_velocity_ned", telemetry.subscribe_position_velocity_ned, self._on_position_velocity),
            ("attitude_quaternion", telemetry.subscribe_attitude_quaternion, self._on_attitude),
            ("imu", telemetry.subscribe_imu, self._on_imu),
            ("distance_sensor", telemetry.subscribe_distance_sensor, self._on_distance),
            ("armed", telemetry.subscribe_armed, self._on_armed),
            ("in_air", telemetry.subscribe_in_air, self._on_in_air),
            ("landed_state", telemetry.subscribe_landed_state, self._on_landed_state),
            ("flight_mode", telemetry.subscribe_flight_mode, self._on_flight_mode),
            ("battery", telemetry.subscribe_battery, self._on_battery),
            ("health", telemetry.subscribe_health, self._on_health),
            ("status_text", telemetry.subscribe_status_text, self._on_status_text),
        ):
            subscribe(self._callback(name, handle))
        direct.subscribe_message("OBSTACLE_DISTANCE", self._callback("obstacle_distance", self._on_obstacle_distance))

    def _callback(self, name: str, handle: Callable[[Any], None]) -> Callable[[Any, Any], None]:
        """A MAVSDK-thread callback that runs `handle` on the event loop."""
        loop = asyncio.get_running_loop()

        def on_loop(item: Any) -> None:
            if self._closed:
                return
            try:
                handle(item)
            except Exception:  # one malformed message must not end the stream
                _log.exception("%s: %s message not understood", self.name, name)

        def callback(item: Any, _user_data: Any) -> None:
            with contextlib.suppress(RuntimeError):  # the event loop is closed: the link is going away
                loop.call_soon_threadsafe(on_loop, item)

        return callback

    async def _set_rates(self, deadline: float) -> None:
        """Ask for the loop-rate streams; a vehicle that refuses keeps its default rates (logged)."""
        t = self._telemetry
        assert t is not None
        for name, setter in (
            ("position_velocity_ned", t.set_rate_position_velocity_ned),
            ("attitude_quaternion", t.set_rate_attitude_quaternion),
            ("imu", t.set_rate_imu),
        ):
            try:
                timeout_s = max(min(self.command_timeout_s, self._left(deadline)), POLL_S)
                await asyncio.wait_for(in_thread(functools.partial(setter, self.telemetry_rate_hz)), timeout_s)
            except (TelemetryError, TimeoutError) as exc:
                _log.warning("%s: %s rate not set (%s), the default rate applies", self.name, name, exc)
        # The range sensors have no telemetry setter: at a vehicle's default rates (PX4: 10 Hz) the rays a
        # loop steers by are up to 100 ms old, which is enough to make wall avoidance in an alley oscillate.
        for name, message_id in (("OBSTACLE_DISTANCE", OBSTACLE_DISTANCE_ID), ("DISTANCE_SENSOR", DISTANCE_SENSOR_ID)):
            try:
                timeout_s = max(min(self.command_timeout_s, self._left(deadline)), POLL_S)
                await asyncio.wait_for(self._request_interval(message_id, self.telemetry_rate_hz), timeout_s)
            except (MavlinkDirectError, TimeoutError) as exc:
                _log.warning("%s: %s rate not set (%s), the default rate applies", self.name, name, exc)

    async def _request_interval(self, message_id: int, rate_hz: float) -> None:
        """SET_MESSAGE_INTERVAL (MAV_CMD 511) for one message, through mavlink_direct."""
        fields = {"target_system": self.system_id, "target_component": 1, "command": SET_MESSAGE_INTERVAL,
                  "confirmation": 0, "param1": message_id, "param2": 1e6 / rate_hz, "param3": 0, "param4": 0,
                  "param5": 0, "param6": 0, "param7": 0}  # fmt: skip
        command = MavlinkMessage("COMMAND_LONG", 0, 0, self.system_id, 1, json.dumps(fields))
        direct = self._direct
        assert direct is not None  # set by connect before it asks for the rates
        await in_thread(functools.partial(direct.send_command, command))

    # -- telemetry handlers (called on the event loop, never block) ----------------------------------------
    def _touch(self) -> float:
        self._stamp_s = now = self.clock.now()
        return now

    def _on_position_velocity(self, pv) -> None:
        p, v = pv.position, pv.velocity
        self._position = frames.ned_to_enu(np.array([p.north_m, p.east_m, p.down_m]))
        self._velocity = frames.ned_to_enu(np.array([v.north_m_s, v.east_m_s, v.down_m_s]))
        self._position_stamp_s = self._touch()

    def _on_attitude(self, q) -> None:
        wxyz = np.array([q.w, q.x, q.y, q.z])
        if not np.all(np.isfinite(wxyz)) or np.linalg.norm(wxyz) < 0.5:
            return
        self._rotation = frames.rotation_enu_flu(wxyz)
        self._yaw = frames.yaw_enu_of(self._rotation)
        self._touch()

    def _on_imu(self, imu) -> None:
        if self._rotation is None:
            return
        a = imu.acceleration_frd
        force = np.array([a.forward_m_s2, a.right_m_s2, a.down_m_s2])
        if np.all(np.isfinite(force)):
            self._accel = frames.world_accel_enu(force, self._rotation, self.gravity_m_s2)
            self._touch()

    def _on_distance(self, d) -> None:
        # only a downward sensor (MAV_SENSOR_ROTATION_PITCH_270) is the range to the floor
        if abs(d.orientation.pitch_deg - 270.0) < 1.0 or abs(d.orientation.pitch_deg + 90.0) < 1.0:
            self._range_down = float(d.current_distance_m)
            self._touch()

    def _on_armed(self, armed: bool) -> None:
        self._armed = bool(armed)
        self._touch()

    def _on_in_air(self, in_air: bool) -> None:
        self._in_air = bool(in_air)
        self._touch()

    def _on_landed_state(self, state) -> None:
        self._landed_state = state
        self._touch()

    def _on_flight_mode(self, mode) -> None:
        self._flight_mode = mode
        self._touch()

    def _on_battery(self, battery) -> None:
        if math.isfinite(battery.remaining_percent):
            self._battery_fraction = float(battery.remaining_percent) / 100.0
        self._battery_voltage_v = float(battery.voltage_v)
        self._touch()

    def _on_health(self, health) -> None:
        self._health = health
        self._touch()

    def _on_status_text(self, status) -> None:
        self._status_texts = [*self._status_texts[-19:], (self.clock.now(), status.text)]

    def _on_obstacle_distance(self, message) -> None:
        if self.system_id is not None and message.system_id != self.system_id:
            return
        rays = rays_from_obstacle_distance(json.loads(message.fields_json))
        if rays is not None:
            self._rays = rays
            self._touch()

    def telemetry(self) -> Telemetry:
        """The newest of every stream (world ENU); fields stay None until their stream first reports."""
        tilt_cos = 1.0 if self._rotation is None else float(self._rotation[2, 2])
        return Telemetry(
            stamp_s=self._stamp_s,
            position_m=_copy(self._position),
            position_stamp_s=self._position_stamp_s,
            velocity_m_s=_copy(self._velocity),
            yaw_rad=self._yaw,
            accel_world_m_s2=_copy(self._accel),
            range_down_m=self._range_down,
            tilt_cos=tilt_cos,
            rays_m=_copy(self._rays),
            armed=self._armed,
            in_air=self._in_air,
            battery_fraction=self._battery_fraction,
            extra={
                "battery_voltage_v": self._battery_voltage_v,
                "flight_mode": float(self._flight_mode),
                "landed_state": float(self._landed_state),
            },
        )

    # -- commands ----------------------------------------------------------------------------------
    async def arm(self) -> None:
        action = self._require("arm")
        await self._command("arm", lambda: in_thread(action.arm))
        await self._wait(lambda: self._armed, self.clock.now() + self.command_timeout_s, lambda: "not armed")

    async def takeoff(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        """PX4 takeoff to altitude_m (world z, metres): MIS_TAKEOFF_ALT is set relative to the vehicle's
        height on the ground, then NAV_TAKEOFF; returns once within TAKEOFF_TOLERANCE_M of altitude_m with the
        climb rate below TAKEOFF_SETTLED_M_S."""
        action = self._require("takeoff")
        deadline = self.clock.now() + timeout_s
        if self._in_air:
            raise CommandDenied(f"{self.name}: takeoff refused, already in the air")
        if self._position is None:
            raise VehicleError(f"{self.name}: takeoff needs a position estimate, none received")
        height = altitude_m - float(self._position[2])
        if height < MIN_TAKEOFF_HEIGHT_M:
            raise ValueError(f"takeoff altitude {altitude_m} m is not {MIN_TAKEOFF_HEIGHT_M} m above the vehicle")
        await self._command("set takeoff altitude", lambda: in_thread(lambda: action.set_takeoff_altitude(height)))
        await self._command("takeoff", lambda: in_thread(action.takeoff))
        self._landing = False
        self._offboard_started_s = None
        self._yaw_target_enu = None
        await self._wait(
            lambda: self._at_altitude(altitude_m),
            deadline,
            lambda: f"not settled within {TAKEOFF_TOLERANCE_M} m of {altitude_m} m (z {self._z_text()})",
        )

    async def send(self, setpoint: Setpoint) -> None:
        """This tick's setpoint (see the module docstring for offboard entry and LAND)."""
        self._require(f"send {setpoint.kind.value}")
        if setpoint.kind is SetpointKind.LAND:
            if not self._landing and (self._armed or self._in_air):
                await self._start_landing()
            return
        if self._landing:
            raise CommandDenied(f"{self.name}: {setpoint.kind.value} setpoint refused, landing was commanded")
        if self._offboard_started_s is not None and self._flight_mode in _LANDING_MODES:
            self._landing = True  # PX4 lands it now: offboard is not taken back
            self._offboard_started_s = None
            raise VehicleLanding(f"{self.name}: PX4 switched to {self._flight_mode.name} (an operator's land or "
                                 "e-stop, or a failsafe); offboard control not taken back")  # fmt: skip
        setpoints = self._offboard
        assert setpoints is not None
        now = self.clock.now()
        entering = self._offboard_started_s is None or (
            self._flight_mode != FlightMode.OFFBOARD and now - self._offboard_started_s > OFFBOARD_ENTRY_GRACE_S
        )
        if entering:
            self._yaw_target_enu = None
        yaw_deg = math.degrees(frames.yaw_enu_to_ned(self._yaw_target(setpoint, now)))
        if setpoint.kind is SetpointKind.VELOCITY:
            north, east, down = frames.enu_to_ned(np.asarray(setpoint.velocity_m_s)).tolist()
            args: tuple[Any, ...]
            if setpoint.altitude_m is None:
                method, args = setpoints.set_velocity_ned, (VelocityNedYaw(north, east, down, yaw_deg),)
            else:  # NaN north/east: PX4 controls those axes by velocity only
                position = PositionNedYaw(math.nan, math.nan, -setpoint.altitude_m, yaw_deg)
                method = setpoints.set_position_velocity_ned
                args = (position, VelocityNedYaw(north, east, 0.0, yaw_deg))
        elif setpoint.kind is SetpointKind.POSITION:
            assert setpoint.position_m is not None
            north, east, down = frames.enu_to_ned(np.asarray(setpoint.position_m)).tolist()
            method, args = setpoints.set_position_ned, (PositionNedYaw(north, east, down, yaw_deg),)
        else:  # HOVER
            method, args = setpoints.set_velocity_ned, (VelocityNedYaw(0.0, 0.0, 0.0, yaw_deg),)
        try:
            method(*args)
        except OffboardError as exc:
            what = f"{self.name}: {setpoint.kind.value} setpoint"
            if exc.result in _NO_ANSWER_OFFBOARD:
                raise VehicleTimeout(f"{what} not sent: {exc.result.name}") from exc
            raise CommandDenied(f"{what} refused: {exc.result.name}") from exc
        if entering:
            await self._offboard_call("offboard start", in_thread(setpoints.start))
            self._offboard_started_s = self.clock.now()

    async def land(self, timeout_s: float = 30.0) -> None:
        """PX4 land mode; once the vehicle reports ON_GROUND it is disarmed (PX4 would after COM_DISARM_LAND)."""
        action = self._require("land")
        deadline = self.clock.now() + timeout_s
        if not self._armed and not self._in_air:
            return
        if not self._landing:
            await self._start_landing()
        await self._wait(
            lambda: self._landed_state == LandedState.ON_GROUND or not self._armed,
            deadline,
            lambda: f"not on the ground (landed state {self._landed_state.name}, z {self._z_text()})",
        )
        if self._armed:
            with contextlib.suppress(CommandDenied):  # landing just detected: PX4's auto-disarm follows anyway
                await self._command("disarm", lambda: in_thread(action.disarm))
        await self._wait(lambda: not self._armed, deadline, lambda: "on the ground but still armed")

    async def kill(self) -> None:
        """Cut the motors now, in the air too (MAVSDK action.kill: a forced disarm); the vehicle falls. For a
        scripted motor failure or a last-resort emergency; returns once the vehicle reports itself disarmed."""
        action = self._require("kill")
        await self._command("kill", lambda: in_thread(action.kill))
        await self._wait(lambda: not self._armed, self.clock.now() + self.command_timeout_s, lambda: "still armed")
        self._offboard_started_s = None  # nothing left to stop on close

    async def _start_landing(self) -> None:
        action = self._action
        assert action is not None
        await self._command("land", lambda: in_thread(action.land))
        self._landing = True
        self._offboard_started_s = None  # MAVSDK stops its setpoint stream when it sees the mode change

    # -- shutdown ----------------------------------------------------------------------------------
    async def close(self) -> None:
        """Stop offboard control if this link started it (the vehicle holds), end the telemetry tasks and
        release the Mavsdk instance. Safe to call twice, and after a failed connect."""
        if self._closed:
            return
        self._closed = True
        if self._offboard is not None and self._offboard_started_s is not None and not self._landing:
            try:
                await asyncio.wait_for(in_thread(self._offboard.stop), self.command_timeout_s)
            except (OffboardError, TimeoutError) as exc:
                _log.warning("%s: offboard stop failed on close: %s", self.name, exc)
            self._offboard_started_s = None
        await self._release()

    async def _release(self) -> None:
        for plugin in (self._telemetry, self._direct):  # unsubscribes; waits for a callback that is running
            if plugin is None:
                continue
            try:
                await asyncio.wait_for(in_thread(plugin.destroy), SHUTDOWN_TIMEOUT_S)
            except TimeoutError:
                _log.warning("%s: telemetry not unsubscribed within %s s", self.name, SHUTDOWN_TIMEOUT_S)
        self._telemetry = self._action = self._offboard = self._direct = None
        self._connected = False
        sdk, self._sdk = self._sdk, None
        if sdk is not None:
            try:
                await asyncio.wait_for(in_thread(sdk.destroy), SHUTDOWN_TIMEOUT_S)
            except TimeoutError:
                _log.warning("%s: Mavsdk instance not destroyed within %s s", self.name, SHUTDOWN_TIMEOUT_S)

    # -- helpers -----------------------------------------------------------------------------------
    def _require(self, what: str) -> Action:
        """The action plugin of a connected link; VehicleError otherwise."""
        if self._closed or not self._connected or self._action is None:
            raise VehicleError(f"{self.name}: {what} on a link that is not connected")
        return self._action

    def _missing(self) -> list[str]:
        return missing_health(self._health, self.require_global_position, self._armed)

    def _left(self, deadline: float) -> float:
        return deadline - self.clock.now()

    def _at_altitude(self, altitude_m: float) -> bool:
        if self._position is None or self._velocity is None:
            return False
        near = abs(self._position[2] - altitude_m) <= TAKEOFF_TOLERANCE_M
        return near and abs(self._velocity[2]) <= TAKEOFF_SETTLED_M_S

    def _z_text(self) -> str:
        return "unknown" if self._position is None else f"{self._position[2]:.2f} m"

    def _yaw_target(self, setpoint: Setpoint, now: float) -> float:
        """The yaw (ENU) to send: held from offboard entry, advanced by a VELOCITY setpoint's yaw rate."""
        if self._yaw_target_enu is None:
            self._yaw_target_enu = self._yaw
        elif setpoint.kind is SetpointKind.VELOCITY and setpoint.yaw_rate_rad_s != 0.0:
            step = min(max(now - self._last_send_s, 0.0), YAW_STEP_MAX_S)
            lead = frames.wrap_pi(self._yaw_target_enu + setpoint.yaw_rate_rad_s * step - self._yaw)
            self._yaw_target_enu = frames.wrap_pi(self._yaw + float(np.clip(lead, -YAW_LEAD_MAX_RAD, YAW_LEAD_MAX_RAD)))
        self._last_send_s = now
        return self._yaw_target_enu

    async def _wait(self, done: Callable[[], bool], deadline: float, why: Callable[[], str]) -> None:
        """Poll the telemetry snapshot until done(); VehicleTimeout with why() at the deadline."""
        while not done():
            if self.clock.now() >= deadline:
                self._raise_if_link_lost(why())
                raise VehicleTimeout(f"{self.name}: {why()}")
            await asyncio.sleep(POLL_S)

    async def _command(self, what: str, call: Callable[[], Awaitable[Any]]) -> None:
        """One action command (see `_answered`)."""
        await self._answered(what, call(), ActionError, _NO_ANSWER_ACTION)

    async def _offboard_call(self, what: str, call: Awaitable[Any]) -> None:
        await self._answered(what, call, OffboardError, _NO_ANSWER_OFFBOARD)

    async def _answered(self, what: str, call: Awaitable[Any], error: type[Any], no_answer: tuple) -> None:
        """Await a plugin call: refusal -> CommandDenied with the vehicle's reason, no answer -> VehicleTimeout,
        or VehicleLinkLost when no telemetry came either for LINK_SILENT_S (the link is gone, not the command)."""
        sent_s = self.clock.now()
        try:
            await asyncio.wait_for(call, self.command_timeout_s)
        except TimeoutError as exc:
            self._raise_if_link_lost(what)
            raise VehicleTimeout(f"{self.name}: no answer to {what} within {self.command_timeout_s:g} s") from exc
        except error as exc:
            if exc.result in no_answer:
                self._raise_if_link_lost(what)
                raise VehicleTimeout(f"{self.name}: {what} not answered: {exc.result.name}") from exc
            raise CommandDenied(f"{self.name}: {what} denied: {exc.result.name}{await self._reason(sent_s)}") from exc

    def _raise_if_link_lost(self, what: str) -> None:
        silent_s = self.clock.now() - self._stamp_s
        if silent_s > LINK_SILENT_S:
            heard = "never heard" if math.isinf(silent_s) else f"silent for {silent_s:.1f} s"
            raise VehicleLinkLost(f"{self.name}: vehicle link lost ({heard}): {what} not answered")

    async def _reason(self, since_s: float) -> str:
        """The vehicle's STATUSTEXT sent since since_s (it follows the refusing ack), as ' (text; text)'."""
        deadline = self.clock.now() + STATUS_TEXT_WAIT_S
        while True:
            texts = [text for stamp, text in self._status_texts if stamp >= since_s]
            if texts or self.clock.now() >= deadline:
                return f" ({'; '.join(texts)})" if texts else ""
            await asyncio.sleep(POLL_S)


__all__ = ["DEFAULT_ADDRESS", "MavsdkLink", "missing_health", "rays_from_obstacle_distance"]
