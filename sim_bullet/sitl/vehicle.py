"""One SITL vehicle's MAVLink 2 edge: its UDP links, message handlers and telemetry streams.

A vehicle speaks as PX4's autopilot component (sysid i + 1, component 1) on two links, as PX4 SITL does:
the offboard/API link sends to UDP 14540 + i and the GCS link to 14550 (both configurable); each link keeps
its own message intervals (SET_MESSAGE_INTERVAL applies to the link it came on).

Link hygiene, for a network shared with strangers:
- A link belongs to its peer, the address it sends to: datagrams from any other address are counted
  (`LinkStats.foreign`) and ignored, so nobody can re-point a vehicle's telemetry at themselves or spoof
  its client from another port.
- Messages are handled only from the system ids allowed to command a vehicle (`COMMAND_SYSIDS`: MAVSDK's
  and QGroundControl's ground-station ids); any other sender's, the vehicle's own id included, are counted
  (`LinkStats.refused`) and ignored.
- HEARTBEAT cannot be switched off or slowed below 1 Hz; every command's fields are checked and a value out
  of range is answered DENIED or FAILED; positions and altitudes stay within `GEO_LIMIT_M` of the origin.
- Every datagram is parsed on its own and every exception, in a handler or in a stream's encoder, is caught
  and counted, so garbage never reaches the commander and never stops the server.
- With a signing key (`Link.sign_with`, PX4's MAVLink 2 signing): every frame sent is signed, and a frame
  received unsigned, signed with another key, or with a timestamp not after the last one of its stream (a
  replay) is refused and counted (`LinkStats.bad_signature`). Each link is its own signing channel (link id
  0 offboard, 1 GCS) and keeps its streams' timestamps across datagrams.
Frames are converted with `frames` only; `Commander` (px4_modes) holds the flight logic, `MissionProtocol`
(mission_protocol) the mission, fence and rally plans, which the vehicle hands to the commander resolved in
world ENU whenever one changes. The vehicle reads the simulator through `VehicleView`, which the server
fills each tick.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.signing import timestamp_now

from . import frames
from .frames import GeoOrigin
from .ftp import COMPONENT_METADATA_ID, FtpServer, component_metadata, vehicle_files
from .mission import FENCE, MISSION, Geofence, rally_points, resolve
from .mission_protocol import MissionProtocol, MissionStore
from .params import ParamStore, decode_value, encode_value, param_name
from .px4_modes import (
    ACCEPTED,
    DENIED,
    FAILED,
    FORCE_MAGIC,
    UNSUPPORTED,
    Commander,
    Mode,
    OffboardSetpoint,
    heartbeat_fields,
    mode_from_custom,
    mode_from_main_sub,
)

UINT16_MAX = 65535
AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1
# The senders a vehicle obeys: MAVSDK's ground-station system id (the onboard link's) and QGroundControl's.
COMMAND_SYSIDS = frozenset({245, 255})
GEO_LIMIT_M = 100_000.0  # a home, reposition or takeoff target further than this from the origin is refused
HEARTBEAT_MAX_INTERVAL_S = 1.0  # the slowest heartbeat a link may ask for (it cannot switch it off)

# Default stream rates (Hz) of every link; SET_MESSAGE_INTERVAL changes them per link.
DEFAULT_RATES_HZ = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
    mavlink2.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: 10.0,
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,
    mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
REACHED_REPEATS = 10  # PX4 repeats the last MISSION_ITEM_REACHED with MISSION_CURRENT this many times

_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink2.MAV_SYS_STATUS_SENSOR_PROXIMITY
)
_GEOFENCE = mavlink2.MAV_SYS_STATUS_GEOFENCE
_CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | mavlink2.MAV_PROTOCOL_CAPABILITY_FTP
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
)
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
_IGNORE_POSITION = 0b111
_IGNORE_VELOCITY = 0b111 << 3
_IGNORE_YAW = 1 << 10
_IGNORE_YAW_RATE = 1 << 11
_LOCAL_FRAMES = (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_FRD)
_BODY_FRAMES = (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_FRD, mavlink2.MAV_FRAME_BODY_OFFSET_NED)


@dataclass
class VehicleView:
    """The simulator's state of one vehicle, as the server copies it in each tick (world ENU, body FLU)."""

    position_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    omega_flu: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_flu: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 9.81]))
    gyro_flu: np.ndarray = field(default_factory=lambda: np.zeros(3))
    range_down_m: float = 0.0
    rays_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    alive: bool = True
    battery_voltage_v: float = 0.0
    battery_cell_v: float = 0.0
    battery_current_a: float = 0.0
    battery_consumed_mah: float = 0.0
    battery_consumed_j: float = 0.0
    battery_remaining: float = 1.0
    battery_low: bool = False
    battery_critical: bool = False
    battery_time_s: float = 0.0
    sim_time_s: float = 0.0


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    dropped: int = 0  # datagrams or messages that failed to parse or to be handled
    sent: int = 0
    foreign: int = 0  # datagrams from an address other than the link's peer: ignored
    refused: int = 0  # messages from a system id not allowed to command the vehicle: ignored
    send_errors: int = 0  # stream messages that could not be built or encoded: skipped
    bad_signature: int = 0  # with signing on: frames unsigned, wrongly signed or replayed: refused


def enable_signing(mav: mavlink2.MAVLink, key: bytes, link_id: int) -> None:
    """Sign what `mav` packs and verify what it parses with `key` (unsigned frames refused), as link `link_id`;
    the first timestamp is the wall clock's (the protocol's: a receiver takes a new stream at most a minute
    behind its own newest timestamp)."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = None
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp_now()


class Link:
    """One UDP link: a socket, its peer (the address it sends to and the only one it listens to), and its
    stream schedule."""

    def __init__(self, name: str, sysid: int, bind: tuple[str, int], remote: tuple[str, int]) -> None:
        self.name = name
        self.sysid = sysid
        self.remote = socket.getaddrinfo(remote[0], remote[1], socket.AF_INET, socket.SOCK_DGRAM)[0][4][:2]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind(bind)
        self.port = self.sock.getsockname()[1]
        self.encoder = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPONENT)
        self.signing: mavlink2.MAVLinkSigning | None = None
        self.interval_s = {msg: (1.0 / hz if hz > 0 else 0.0) for msg, hz in DEFAULT_RATES_HZ.items()}
        self.next_due = dict.fromkeys(self.interval_s, 0.0)
        self.stats = LinkStats()

    def sign_with(self, key: bytes, link_id: int) -> None:
        """MAVLink 2 signing on this link (module docstring): `key` the vehicle's 32-byte secret."""
        if len(key) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(key)}")
        enable_signing(self.encoder, key, link_id)
        self.signing = self.encoder.signing  # shared by every datagram's parser: replays stay detectable

    def send(self, message) -> None:
        try:
            data = message.pack(self.encoder)
        except Exception:  # a field the message cannot carry (struct.error): never fatal
            self.stats.send_errors += 1
            return
        try:
            self.sock.sendto(data, self.remote)
            self.stats.sent += 1
        except OSError:  # nobody listening (ICMP port unreachable), buffer full: UDP drops, as PX4's does
            pass

    def receive(self) -> list[tuple[bytes, tuple[str, int]]]:
        datagrams = []
        for _ in range(256):
            try:
                data, sender = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # a previous send was refused: the error surfaces on the next call
                continue
            datagrams.append((data, sender))
        return datagrams

    def close(self) -> None:
        self.sock.close()


class SitlVehicle:
    def __init__(
        self,
        index: int,
        commander: Commander,
        params: ParamStore,
        origin: GeoOrigin,
        links: list[Link],
        ray_max_range_m: float,
        range_down_max_m: float,
    ) -> None:
        self.index = index
        self.sysid = index + 1
        self.commander = commander
        self.params = params
        self.origin = origin
        self.links = links
        self.view = VehicleView()
        self.ray_max_range_m = ray_max_range_m
        self.range_down_max_m = range_down_max_m
        self.builders: dict[int, Callable[[Link], object]] = {
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: self._distance_sensor,
            mavlink2.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: self._obstacle_distance,
            mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            COMPONENT_METADATA_ID: self._component_metadata,
        }
        self.files = vehicle_files(params)  # what MAVLink FTP serves: PX4's component metadata
        self.ftp = FtpServer(self.files)
        self.missions = MissionStore()
        self.mission_protocol = MissionProtocol(
            self.sysid,
            self.missions,
            self._on_plan_change,
            lambda seq: self.commander.mission.set_current(seq),
            lambda: self.commander.mission.current,
            lambda severity, text: self.commander.messages.append((severity, text)),
        )
        self._reached_resends: dict[int, int] = {}  # link index -> MISSION_ITEM_REACHED repeats left
        self.handlers = {
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "SET_MODE": self._on_set_mode,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            **dict.fromkeys(self.mission_protocol.handlers, self.mission_protocol.handle),
        }
        self.commands_seen: dict[int, int] = {}  # command id -> count, for tests and diagnostics
        self.setpoints_received = 0

    # -- receiving -----------------------------------------------------------------------------------
    def poll(self) -> None:
        """Read and handle every datagram waiting on this vehicle's links."""
        for link in self.links:
            for data, sender in link.receive():
                if sender != link.remote:
                    link.stats.foreign += 1
                    continue
                link.stats.datagrams += 1
                self._handle_datagram(link, data)
        self._flush_statustext()

    def _handle_datagram(self, link: Link, data: bytes) -> None:
        parser = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=AUTOPILOT_COMPONENT)
        parser.robust_parsing = True
        if link.signing is not None:
            parser.signing = link.signing
        try:
            messages = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed frames even in robust mode
            link.stats.dropped += 1
            return
        for message in messages:
            try:
                kind = message.get_type()
                if kind == "BAD_DATA":
                    link.stats.dropped += 1
                    if "signature" in str(getattr(message, "reason", "")).lower():
                        link.stats.bad_signature += 1
                    continue
                link.stats.messages += 1
                if message.get_srcSystem() not in COMMAND_SYSIDS:
                    link.stats.refused += 1
                    continue
                handler = self.handlers.get(kind)
                if handler is not None:
                    handler(link, message)
            except Exception:  # a well-framed message with nonsense fields: drop it, keep flying
                link.stats.dropped += 1

    def _for_me(self, message) -> bool:
        system = getattr(message, "target_system", 0)
        component = getattr(message, "target_component", 0)
        return system in (0, self.sysid) and component in (0, AUTOPILOT_COMPONENT)

    # -- commands ------------------------------------------------------------------------------------
    def _on_command(self, link: Link, m) -> None:
        if not self._for_me(m):
            return
        command = m.command
        self.commands_seen[command] = self.commands_seen.get(command, 0) + 1
        is_int = m.get_type() == "COMMAND_INT"
        p = [m.param1, m.param2, m.param3, m.param4]
        if is_int:
            # x, y are degE7 in global frames (what MAVSDK sends); z is metres
            p += [m.x * 1e-7, m.y * 1e-7, m.z] if m.frame != mavlink2.MAV_FRAME_LOCAL_NED else [m.x, m.y, m.z]
        else:
            p += [m.param5, m.param6, m.param7]
        after = []
        before = (self.commander.mode, self.commander.armed)
        try:
            result, reason = self._execute(link, command, p, after)
        except (ValueError, OverflowError, TypeError) as exc:  # nonsense parameters: answered, never fatal
            result, reason, after = FAILED, f"command {command} failed: {exc}", []
        link.send(
            link.encoder.command_ack_encode(
                command, result, target_system=m.get_srcSystem(), target_component=m.get_srcComponent()
            )
        )
        self._answered(result, reason, before)
        for message in after:
            link.send(message)

    def _answered(self, result: int, reason: str, before: tuple) -> None:
        """After a command or a mode change: a refusal's reason as STATUSTEXT (what PX4 says), and a changed
        mode or arming state announced at once."""
        if result != ACCEPTED and reason:
            self.commander.messages.append((mavlink2.MAV_SEVERITY_WARNING, reason))
        if (self.commander.mode, self.commander.armed) != before:
            self.announce_state()

    def announce_state(self) -> None:
        """Send the next heartbeat now on every link: mode and armed changes show without a 1 s lag."""
        for each in self.links:
            each.next_due[mavlink2.MAVLINK_MSG_ID_HEARTBEAT] = 0.0

    def _execute(self, link: Link, command: int, p: list[float], after: list) -> tuple[int, str]:
        c = self.commander
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            return c.arm(force) if p[0] > 0.5 else c.disarm(force)
        if command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            if math.isfinite(p[6]) and not abs(p[6] - self.origin.altitude_m) <= GEO_LIMIT_M:
                return DENIED, f"takeoff altitude {p[6]:g} m is out of range"
            return c.takeoff(p[6])
        if command == mavlink2.MAV_CMD_NAV_LAND:
            return c.land()
        if command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return c.return_to_launch()
        if command == mavlink2.MAV_CMD_NAV_LOITER_UNLIM:
            return c.hold()
        if command == mavlink2.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return DENIED, "DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED"
            return c.set_mode(mode_from_main_sub(int(p[1]), int(p[2])))
        if command == mavlink2.MAV_CMD_DO_REPOSITION:
            if not (math.isfinite(p[4]) and math.isfinite(p[5])):
                return DENIED, "reposition needs latitude and longitude"
            target = self._geo_target("reposition", p[4], p[5], p[6])
            if isinstance(target, str):
                return DENIED, target
            if not math.isfinite(p[6]):
                target[2] = self.view.position_m[2]
            speed = p[0] if math.isfinite(p[0]) and p[0] > 0 else None  # -1: the default speed
            yaw = float(frames.yaw_ned_to_enu(math.radians(p[3]))) if math.isfinite(p[3]) else None
            return c.hold(target, speed, yaw)
        if command == mavlink2.MAV_CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) and p[0] >= 0 else None
            return c.start_mission(first)
        if command == mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT:
            if math.isfinite(p[1]) and int(p[1]) == 1:
                c.mission.restart()
            if math.isfinite(p[0]) and p[0] >= 0 and not c.mission.set_current(int(p[0])):
                return DENIED, f"mission has no item {p[0]:g}"
            after.append(self._mission_current(link))
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] == -1.0:  # the protocol's "no change"
                return ACCEPTED, ""
            if not (math.isfinite(p[1]) and p[1] > 0):
                return DENIED, f"speed {p[1]:g} m/s is not a speed"
            self.params.set("MPC_XY_CRUISE", p[1])
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_DO_SET_HOME:
            if p[0] > 0.5:
                c.home_m = self.view.position_m.copy()
            elif math.isfinite(p[4]) and math.isfinite(p[5]):
                home = self._geo_target("home", p[4], p[5], p[6])
                if isinstance(home, str):
                    return DENIED, home
                c.home_m = home
            else:
                return DENIED, "DO_SET_HOME needs a position"
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_DO_FLIGHTTERMINATION:
            if p[0] > 0.5:
                return c.disarm(force=True)
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, int(p[0]), p[1])
        if command == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            if msg_id not in link.interval_s:
                return UNSUPPORTED, ""
            interval = link.interval_s[msg_id]
            after.append(link.encoder.message_interval_encode(msg_id, int(interval * 1e6) if interval > 0 else -1))
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            builder = self.builders.get(int(p[0]))
            if builder is None:
                return UNSUPPORTED, ""
            after.append(builder(link))
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            after.append(self._autopilot_version(link))
            return ACCEPTED, ""
        if command == mavlink2.MAV_CMD_GET_HOME_POSITION:
            after.append(self._home_position(link))
            return ACCEPTED, ""
        return UNSUPPORTED, ""

    def _geo_target(self, what: str, lat: float, lon: float, alt: float) -> np.ndarray | str:
        """World ENU of a global position (a NaN altitude: the origin's), or why it is refused (off the globe,
        or beyond GEO_LIMIT_M)."""
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            return f"{what}: lat/lon not on Earth ({lat:.4g}, {lon:.4g})"  # fits a STATUSTEXT
        target = self.origin.to_enu(lat, lon, alt if math.isfinite(alt) else self.origin.altitude_m)
        if not float(np.abs(target).max()) <= GEO_LIMIT_M:
            distance_km = float(np.linalg.norm(target)) / 1000
            return f"{what}: {distance_km:.0f} km from origin, limit {GEO_LIMIT_M / 1000:g}"
        return target

    def _set_interval(self, link: Link, msg_id: int, interval_us: float) -> tuple[int, str]:
        if msg_id not in link.interval_s:
            return UNSUPPORTED, ""
        if not math.isfinite(interval_us):
            return DENIED, f"message interval {interval_us} us is not a number"
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT and not 0 <= interval_us <= HEARTBEAT_MAX_INTERVAL_S * 1e6:
            return DENIED, "HEARTBEAT cannot be switched off or slowed below 1 Hz"
        if interval_us < 0:
            link.interval_s[msg_id] = 0.0
        elif interval_us == 0:
            hz = DEFAULT_RATES_HZ[msg_id]
            link.interval_s[msg_id] = 1.0 / hz if hz > 0 else 0.0
        else:
            link.interval_s[msg_id] = max(interval_us * 1e-6, 0.002)
        link.next_due[msg_id] = time.monotonic()
        return ACCEPTED, ""

    # -- offboard setpoints --------------------------------------------------------------------------
    def _on_position_target(self, link: Link, m) -> None:
        """Position, velocity or both, per axis as the type mask says (PX4 takes e.g. xy velocity with z
        position); acceleration and force fields are not supported and ignored. NaN marks an ignored axis."""
        if not self._for_me(m):
            return
        mask = m.type_mask
        frame = m.coordinate_frame
        if frame not in (*_LOCAL_FRAMES, *_BODY_FRAMES, mavlink2.MAV_FRAME_LOCAL_OFFSET_NED):
            raise ValueError(f"unsupported frame {frame}")
        yaw_enu = self._yaw_enu()
        body = frame in _BODY_FRAMES
        position = velocity = None
        if mask & _IGNORE_POSITION != _IGNORE_POSITION:
            ned = _axes(mask, 0, (m.x, m.y, m.z))
            if frame in _LOCAL_FRAMES:
                position = frames.ned_to_enu(ned)
            elif body:
                position = self.view.position_m + frames.body_yaw_velocity_to_enu(ned, yaw_enu)
            else:
                position = self.view.position_m + frames.ned_to_enu(ned)
        if mask & _IGNORE_VELOCITY != _IGNORE_VELOCITY:
            ned = _axes(mask, 3, (m.vx, m.vy, m.vz))
            velocity = frames.body_yaw_velocity_to_enu(ned, yaw_enu) if body else frames.ned_to_enu(ned)
        yaw = None if mask & _IGNORE_YAW or not math.isfinite(m.yaw) else float(frames.yaw_ned_to_enu(m.yaw))
        rate = None
        if not mask & _IGNORE_YAW_RATE and math.isfinite(m.yaw_rate):
            rate = frames.yaw_rate_ned_to_enu(m.yaw_rate)
        self.setpoints_received += 1
        self.commander.offboard_setpoint(OffboardSetpoint(position, velocity, yaw, rate))

    # -- parameters ----------------------------------------------------------------------------------
    def _param_value(self, link: Link, index: int):
        p = self.params.by_index(index)
        return link.encoder.param_value_encode(
            p.name.encode("ascii"), encode_value(p.value, p.type), p.type, len(self.params), index
        )

    def _on_param_request_list(self, link: Link, m) -> None:
        if not self._for_me(m):
            return
        for index in range(len(self.params)):
            link.send(self._param_value(link, index))

    def _on_param_request_read(self, link: Link, m) -> None:
        if not self._for_me(m):
            return
        index = m.param_index if m.param_index >= 0 else self.params.index_of(param_name(m.param_id))
        if index is not None and self.params.by_index(index) is not None:
            link.send(self._param_value(link, index))

    def _on_param_set(self, link: Link, m) -> None:
        if not self._for_me(m):
            return
        name = param_name(m.param_id)
        p = self.params.by_name(name)
        if p is None:
            self.commander.messages.append((mavlink2.MAV_SEVERITY_WARNING, f"unknown parameter {name}"))
            return
        self.params.set(name, decode_value(m.param_value, p.type))
        link.send(self._param_value(link, self.params.index_of(name)))

    def _on_set_mode(self, link: Link, m) -> None:
        """SET_MODE, the message older ground stations send instead of DO_SET_MODE."""
        if m.target_system != self.sysid or not m.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return
        before = (self.commander.mode, self.commander.armed)
        result, reason = self.commander.set_mode(mode_from_custom(m.custom_mode))
        self._answered(result, reason, before)

    def _on_ftp(self, link: Link, m) -> None:
        """MAVLink FTP (`ftp.FtpServer`): every request answered, if only with a NAK, so no client waits for
        a timeout."""
        if m.target_system not in (0, self.sysid) or m.target_component not in (0, AUTOPILOT_COMPONENT):
            return
        client = (m.get_srcSystem(), m.get_srcComponent())
        for payload in self.ftp.handle(bytes(m.payload), client):
            link.send(link.encoder.file_transfer_protocol_encode(0, *client, list(payload)))

    def _on_plan_change(self, mission_type: int) -> None:
        items = self.missions.plans[mission_type]
        if mission_type == MISSION:
            self.commander.load_mission(resolve(items, self.origin))
        elif mission_type == FENCE:
            self.commander.geofence = Geofence.from_items(items, self.origin)
        else:
            self.commander.rally = rally_points(items, self.origin)

    def _on_timesync(self, link: Link, m) -> None:
        if m.tc1 == 0:
            link.send(link.encoder.timesync_encode(time.monotonic_ns(), m.ts1))

    # -- streams -------------------------------------------------------------------------------------
    def send_due(self, now_wall_s: float) -> None:
        """Send every stream whose interval has passed, on every link, and the mission's news."""
        self.mission_protocol.tick()
        self._send_mission_events()
        for k, link in enumerate(self.links):
            for msg_id, interval in link.interval_s.items():
                if interval <= 0 or now_wall_s < link.next_due[msg_id]:
                    continue
                due = link.next_due[msg_id] + interval
                link.next_due[msg_id] = due if due > now_wall_s else now_wall_s + interval  # late: no burst
                try:
                    message = self.builders[msg_id](link)
                except Exception:  # a value the message cannot carry: skip this one, keep every stream going
                    link.stats.send_errors += 1
                    continue
                link.send(message)
                if msg_id == mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT:
                    self._repeat_reached(k, link)
        self._flush_statustext()

    def _send_mission_events(self) -> None:
        """MISSION_CURRENT when the current item changes and MISSION_ITEM_REACHED when one is reached, on every
        link at once (the 1 Hz MISSION_CURRENT stream repeats them)."""
        events = self.commander.mission.events
        while events:
            kind, seq = events.pop(0)
            for link in self.links:
                if kind == "current":
                    link.send(self._mission_current(link))
                else:
                    link.send(link.encoder.mission_item_reached_encode(seq))
            if kind == "reached":
                self._reached_resends = dict.fromkeys(range(len(self.links)), REACHED_REPEATS)

    def _repeat_reached(self, k: int, link: Link) -> None:
        """With link k's MISSION_CURRENT, the last MISSION_ITEM_REACHED again, REACHED_REPEATS times."""
        reached = self.commander.mission.reached
        if self._reached_resends.get(k, 0) > 0 and reached >= 0:
            self._reached_resends[k] -= 1
            link.send(link.encoder.mission_item_reached_encode(reached))

    def _mission_current(self, link: Link):
        runner = self.commander.mission
        in_mission = self.commander.mode is Mode.AUTO_MISSION
        return link.encoder.mission_current_encode(
            runner.current if runner.items else 0,
            len(runner.items) if runner.items else UINT16_MAX,
            runner.state(in_mission),
            1 if in_mission else 2,
        )

    def _flush_statustext(self) -> None:
        while self.commander.messages:
            severity, text = self.commander.messages.pop(0)
            for link in self.links:
                link.send(link.encoder.statustext_encode(severity, text[:50].encode("ascii", errors="replace")))

    def _time_boot_ms(self) -> int:
        return int(self.view.sim_time_s * 1000) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return int(self.view.sim_time_s * 1e6)

    def _yaw_enu(self) -> float:
        x, y, z, w = self.view.quat_xyzw
        return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

    def _heartbeat(self, link: Link):
        report = heartbeat_fields(self.commander, self.view.alive)
        return link.encoder.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR,
            mavlink2.MAV_AUTOPILOT_PX4,
            report.base_mode,
            report.custom_mode,
            report.system_status,
        )

    def _sys_status(self, link: Link):
        v = self.view
        health = _SENSORS
        if v.battery_critical:
            health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
        if not v.alive:
            health &= ~(mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink2.MAV_SYS_STATUS_AHRS)
        present = _SENSORS | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
        if not self.commander.prearm_failures():
            health |= mavlink2.MAV_SYS_STATUS_PREARM_CHECK
        if self.commander.geofence_on:  # present only when set up
            present |= _GEOFENCE
        if self.commander.fence_breach is None:  # healthy unless breached (a clear bit reads as a breach)
            health |= _GEOFENCE
        return link.encoder.sys_status_encode(
            present,
            present,
            health,
            100,
            int(v.battery_voltage_v * 1000),
            int(v.battery_current_a * 100),
            round(v.battery_remaining * 100),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _extended_sys_state(self, link: Link):
        return link.encoder.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, self.commander.landed_state)

    def _attitude_wxyz(self) -> np.ndarray:
        return frames.quat_enu_flu_to_ned_frd(self.view.quat_xyzw)

    def _attitude(self, link: Link):
        roll, pitch, yaw = frames.euler_from_wxyz(self._attitude_wxyz())
        rates = frames.flu_to_frd(self.view.omega_flu)
        return link.encoder.attitude_encode(self._time_boot_ms(), roll, pitch, yaw, *rates.tolist())

    def _attitude_quaternion(self, link: Link):
        q = self._attitude_wxyz()
        rates = frames.flu_to_frd(self.view.omega_flu)
        return link.encoder.attitude_quaternion_encode(self._time_boot_ms(), *q.tolist(), *rates.tolist())

    def _local_position(self, link: Link):
        p = frames.enu_to_ned(self.view.position_m)
        v = frames.enu_to_ned(self.view.velocity_m_s)
        return link.encoder.local_position_ned_encode(self._time_boot_ms(), *p.tolist(), *v.tolist())

    def _global_position(self, link: Link):
        lat, lon, alt = self.origin.to_global(self.view.position_m)
        v = frames.enu_to_ned(self.view.velocity_m_s)
        heading = math.degrees(float(frames.yaw_enu_to_ned(self._yaw_enu()))) % 360.0
        return link.encoder.global_position_int_encode(
            self._time_boot_ms(),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            round((self.view.position_m[2] - self.commander.home_m[2]) * 1000),
            *(round(c * 100) for c in v),
            int(heading * 100) % 36000,
        )

    def _home_position(self, link: Link):
        home = self.commander.home_m
        lat, lon, alt = self.origin.to_global(home)
        local = frames.enu_to_ned(home)
        return link.encoder.home_position_encode(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            *local.tolist(),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._time_usec(),
        )

    def _battery_status(self, link: Link):
        v = self.view
        cells = int(self.params.get("BAT_N_CELLS"))
        voltages = [int(v.battery_cell_v * 1000)] * min(cells, 10) + [UINT16_MAX] * (10 - min(cells, 10))
        if v.battery_critical:
            state = mavlink2.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif v.battery_low:
            state = mavlink2.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            state = mavlink2.MAV_BATTERY_CHARGE_STATE_OK
        return link.encoder.battery_status_encode(
            0,
            mavlink2.MAV_BATTERY_FUNCTION_ALL,
            mavlink2.MAV_BATTERY_TYPE_LIPO,
            32767,  # INT16_MAX: temperature unknown
            voltages,
            int(v.battery_current_a * 100),
            int(v.battery_consumed_mah),
            int(v.battery_consumed_j / 100),  # hJ
            round(v.battery_remaining * 100),
            int(v.battery_time_s),
            state,
        )

    def _distance_sensor(self, link: Link):
        max_cm = int(self.range_down_max_m * 100)
        current = int(np.clip(self.view.range_down_m * 100, 1, max_cm))
        return link.encoder.distance_sensor_encode(
            self._time_boot_ms(),
            1,
            max_cm,
            current,
            mavlink2.MAV_DISTANCE_SENSOR_LASER,
            0,
            mavlink2.MAV_SENSOR_ROTATION_PITCH_270,
            255,
        )

    def _obstacle_distance(self, link: Link):
        rays = self.view.rays_m
        count = len(rays)
        max_cm = int(self.ray_max_range_m * 100)
        distances = [UINT16_MAX] * 72
        increment = 360.0 / count if count else 0.0
        # MAVLink counts clockwise from forward (FRD), the simulator counter-clockwise (FLU): ray k sits at
        # clockwise angle (count - k) * increment.
        for j in range(min(count, 72)):
            ray = rays[(count - j) % count]
            distances[j] = max_cm + 1 if ray >= self.ray_max_range_m else int(np.clip(ray * 100, 1, max_cm))
        return link.encoder.obstacle_distance_encode(
            self._time_usec(),
            mavlink2.MAV_DISTANCE_SENSOR_LASER,
            distances,
            int(increment) if float(increment).is_integer() else 0,
            1,
            max_cm,
            increment_f=increment,
            angle_offset=0.0,
            frame=mavlink2.MAV_FRAME_BODY_FRD,
        )

    def _highres_imu(self, link: Link):
        acc = frames.flu_to_frd(self.view.accel_flu)
        gyro = frames.flu_to_frd(self.view.gyro_flu)
        return link.encoder.highres_imu_encode(
            self._time_usec(), *acc.tolist(), *gyro.tolist(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0, 0b111111
        )

    def _component_metadata(self, link: Link):
        return component_metadata(self.files, self._time_boot_ms()).message()

    def _autopilot_version(self, link: Link):
        return link.encoder.autopilot_version_encode(
            _CAPABILITIES,
            PX4_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x5349544C0000 + self.sysid,  # "SITL" + sysid: a unique, stable uid
        )

    def close(self) -> None:
        for link in self.links:
            with contextlib.suppress(OSError):
                link.close()


def _axes(mask: int, first_bit: int, values: tuple[float, float, float]) -> np.ndarray:
    """The three fields a type mask group covers, NaN where ignored. As in PX4, a NaN in a used field also
    leaves that axis uncontrolled (MAVSDK's position-velocity setpoint with NaN north/east: xy velocity with
    an altitude); an infinite one makes the whole message invalid."""
    out = np.full(3, np.nan)
    for axis, value in enumerate(values):
        if not mask & (1 << (first_bit + axis)):
            if math.isinf(value):
                raise ValueError("infinite setpoint")
            out[axis] = value
    return out


__all__ = ["DEFAULT_RATES_HZ", "GeoOrigin", "Link", "LinkStats", "SitlVehicle", "VehicleView"]
