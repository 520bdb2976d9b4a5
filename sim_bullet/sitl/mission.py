"""Mission plans of a SITL vehicle, without MAVLink framing: the items as uploaded, what PX4 accepts of them,
the navigator that flies AUTO.MISSION, and the geofence and rally points.

Three plans live on a vehicle, as on PX4, each uploaded and downloaded with the mission protocol
(`mission_protocol`): the mission, the geofence and the rally points. An item is kept as the wire carried
it (`MissionItem`), so a download returns what was uploaded; `check_item` refuses what PX4 refuses, with
PX4's MAV_MISSION_RESULT. For flying, the items are resolved once into world ENU (`NavItem`); the
navigator (`MissionRunner`) then says each tick where the vehicle should go (`Order`), and the commander
flies there. Everything after resolution is ENU, like the commander.

What the navigator flies, as PX4's multicopter navigator does:
- NAV_TAKEOFF: climb where the vehicle is to the item's altitude.
- NAV_WAYPOINT: fly to it at the cruise speed (or the mission's DO_CHANGE_SPEED); reached inside the
  acceptance radius (param2, else NAV_ACC_RAD) and NAV_MC_ALT_RAD vertically; then hold param1 seconds.
- NAV_LOITER_TIME: as a waypoint, holding param1 seconds; NAV_LOITER_UNLIM: hold there for good.
- NAV_DELAY: hold where the vehicle is for param1 seconds.
- NAV_LAND: fly to its position (if given) at the current altitude, descend, reached once landed.
- NAV_RETURN_TO_LAUNCH: switch to Return mode (the mission counts the item reached).
- DO_CHANGE_SPEED: the horizontal (speed type 0/1), climb (2) or descent (3) speed for the rest of the
  mission; DO_JUMP: jump to an item, a number of times.
- Camera, gimbal and ROI items are accepted and passed (this SITL has neither camera nor gimbal).
A mission started on the ground whose current item is not a takeoff first climbs where it stands to that
item's altitude (at least MIS_TAKEOFF_ALT), as PX4 does. An item with autocontinue 0 is held once reached.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .frames import GeoOrigin, inside_polygon

MISSION = mavlink2.MAV_MISSION_TYPE_MISSION
FENCE = mavlink2.MAV_MISSION_TYPE_FENCE
RALLY = mavlink2.MAV_MISSION_TYPE_RALLY
MISSION_TYPES = (MISSION, FENCE, RALLY)
TYPE_NAMES = {MISSION: "mission", FENCE: "fence", RALLY: "rally"}
MAX_ITEMS = {MISSION: 500, FENCE: 64, RALLY: 8}  # PX4's storage on a flight controller without an SD card

ACCEPTED = mavlink2.MAV_MISSION_ACCEPTED
ERROR = mavlink2.MAV_MISSION_ERROR
UNSUPPORTED = mavlink2.MAV_MISSION_UNSUPPORTED
UNSUPPORTED_FRAME = mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
INVALID_PARAM1 = mavlink2.MAV_MISSION_INVALID_PARAM1
INVALID_PARAM2 = mavlink2.MAV_MISSION_INVALID_PARAM2
INVALID_X = mavlink2.MAV_MISSION_INVALID_PARAM5_X
INVALID_Y = mavlink2.MAV_MISSION_INVALID_PARAM6_Y
INVALID_Z = mavlink2.MAV_MISSION_INVALID_PARAM7

GLOBAL_FRAMES = {
    mavlink2.MAV_FRAME_GLOBAL: False,  # frame -> altitude relative to home
    mavlink2.MAV_FRAME_GLOBAL_INT: False,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT: True,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True,
}
INT_FRAMES = (mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

TAKEOFF = mavlink2.MAV_CMD_NAV_TAKEOFF
WAYPOINT = mavlink2.MAV_CMD_NAV_WAYPOINT
LOITER_UNLIM = mavlink2.MAV_CMD_NAV_LOITER_UNLIM
LOITER_TIME = mavlink2.MAV_CMD_NAV_LOITER_TIME
LAND = mavlink2.MAV_CMD_NAV_LAND
RETURN = mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH
DELAY = mavlink2.MAV_CMD_NAV_DELAY
CHANGE_SPEED = mavlink2.MAV_CMD_DO_CHANGE_SPEED
JUMP = mavlink2.MAV_CMD_DO_JUMP
POLYGON_INCLUSION = mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
POLYGON_EXCLUSION = mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CIRCLE_INCLUSION = mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CIRCLE_EXCLUSION = mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
FENCE_RETURN_POINT = mavlink2.MAV_CMD_NAV_FENCE_RETURN_POINT
RALLY_POINT = mavlink2.MAV_CMD_NAV_RALLY_POINT

# What each plan accepts: items with a global position, and (mission only) items without one (MAV_FRAME_MISSION).
POSITIONAL = {
    MISSION: frozenset({TAKEOFF, WAYPOINT, LOITER_UNLIM, LOITER_TIME, LAND}),
    FENCE: frozenset({POLYGON_INCLUSION, POLYGON_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION, FENCE_RETURN_POINT}),
    RALLY: frozenset({RALLY_POINT}),
}
PASSED = frozenset(  # accepted and passed: this SITL has no camera, gimbal or actuators
    {
        mavlink2.MAV_CMD_IMAGE_START_CAPTURE,
        mavlink2.MAV_CMD_IMAGE_STOP_CAPTURE,
        mavlink2.MAV_CMD_VIDEO_START_CAPTURE,
        mavlink2.MAV_CMD_VIDEO_STOP_CAPTURE,
        mavlink2.MAV_CMD_DO_MOUNT_CONTROL,
        mavlink2.MAV_CMD_DO_MOUNT_CONFIGURE,
        mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
        mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
        mavlink2.MAV_CMD_DO_SET_ROI_NONE,
        mavlink2.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
        mavlink2.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
        mavlink2.MAV_CMD_SET_CAMERA_MODE,
        mavlink2.MAV_CMD_SET_CAMERA_ZOOM,
        mavlink2.MAV_CMD_SET_CAMERA_FOCUS,
        mavlink2.MAV_CMD_DO_LAND_START,
    }
)
NON_POSITIONAL = frozenset({RETURN, DELAY, CHANGE_SPEED, JUMP}) | PASSED


@dataclass(frozen=True)
class MissionItem:
    """One item as the wire carried it. For a global frame x, y are latitude and longitude in degE7 (a float
    MISSION_ITEM's degrees converted), z metres; for MAV_FRAME_MISSION they are the raw parameters 5-7."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    mission_type: int = MISSION

    @classmethod
    def from_message(cls, m) -> MissionItem:
        """From MISSION_ITEM_INT or MISSION_ITEM (whose latitude and longitude are float degrees)."""
        x, y = float(m.x), float(m.y)
        if m.get_type() == "MISSION_ITEM" and m.frame in GLOBAL_FRAMES:
            if not (math.isfinite(x) and math.isfinite(y) and abs(x) <= 90 and abs(y) <= 180):
                x = y = math.inf  # refused by check_item
            else:
                x, y = float(round(x * 1e7)), float(round(y * 1e7))
        return cls(
            m.seq,
            m.frame,
            m.command,
            m.current,
            m.autocontinue,
            m.param1,
            m.param2,
            m.param3,
            m.param4,
            x,
            y,
            m.z,
            getattr(m, "mission_type", MISSION),
        )

    def encode(self, encoder: mavlink2.MAVLink, target: tuple[int, int], as_int: bool, current_seq: int):
        """The MISSION_ITEM_INT (or, for a client that asked in float, MISSION_ITEM) that carries this item."""
        args = (
            self.seq,
            _wire_frame(self.frame, as_int),
            self.command,
            int(self.seq == current_seq),
            self.autocontinue,
            self.param1,
            self.param2,
            self.param3,
            self.param4,
        )
        if as_int:
            return encoder.mission_item_int_encode(
                *target, *args, int(self.x), int(self.y), self.z, mission_type=self.mission_type
            )
        x, y = (self.x * 1e-7, self.y * 1e-7) if self.frame in GLOBAL_FRAMES else (self.x, self.y)
        return encoder.mission_item_encode(*target, *args, x, y, self.z, mission_type=self.mission_type)


def _wire_frame(frame: int, as_int: bool) -> int:
    """PX4 answers a float client in float frames and an int client in int frames."""
    if frame not in GLOBAL_FRAMES:
        return frame
    relative = GLOBAL_FRAMES[frame]
    if as_int:
        return mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if relative else mavlink2.MAV_FRAME_GLOBAL_INT
    return mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT if relative else mavlink2.MAV_FRAME_GLOBAL


def check_item(item: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED, or PX4's reason to refuse the item in its plan."""
    if item.frame in GLOBAL_FRAMES:
        if item.command not in POSITIONAL.get(item.mission_type, ()):
            return UNSUPPORTED
        if not (math.isfinite(item.x) and abs(item.x) <= 90e7):
            return INVALID_X
        if not (math.isfinite(item.y) and abs(item.y) <= 180e7):
            return INVALID_Y
        if not math.isfinite(item.z) and item.command not in (LAND, LOITER_TIME, LOITER_UNLIM):
            return INVALID_Z
        if item.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION) and not (
            math.isfinite(item.param1) and item.param1 >= 3
        ):
            return INVALID_PARAM1  # PX4: a polygon has at least three vertices
        if item.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION) and not (
            math.isfinite(item.param1) and item.param1 > 0
        ):
            return INVALID_PARAM1
        if item.command in (WAYPOINT, LOITER_TIME) and not (math.isfinite(item.param1) and item.param1 >= 0):
            return INVALID_PARAM1  # a hold time
        return ACCEPTED
    if item.frame == mavlink2.MAV_FRAME_MISSION:
        if item.mission_type != MISSION or item.command not in NON_POSITIONAL:
            return UNSUPPORTED
        if item.command == DELAY and not (math.isfinite(item.param1) and item.param1 >= 0):
            return INVALID_PARAM1
        if item.command == JUMP and not (math.isfinite(item.param1) and item.param1 >= 0):
            return INVALID_PARAM1
        if item.command == JUMP and not (math.isfinite(item.param2) and item.param2 >= -1):
            return INVALID_PARAM2
        return ACCEPTED
    return UNSUPPORTED_FRAME


def check_plan(items: list[MissionItem]) -> str | None:
    """Why a complete plan is refused (its items each accepted alone), or None: a polygon's vertices
    consecutive and as many as each says, and every DO_JUMP to an item of the plan."""
    k = 0
    while k < len(items):
        item = items[k]
        if item.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
            n = int(item.param1)
            group = items[k : k + n]
            if len(group) < n or any(v.command != item.command or int(v.param1) != n for v in group):
                return f"fence polygon at item {k} has not {n} consecutive vertices"
            k += n
            continue
        if item.command == JUMP and not int(item.param1) < len(items):
            return f"DO_JUMP at item {k} to item {int(item.param1)}, the plan has {len(items)}"
        k += 1
    return None


def plan_crc(items: list[MissionItem]) -> int:
    """The plan's opaque id: a CRC-32 of every item's fields, so equal plans share it."""
    crc = 0
    for item in items:
        crc = zlib.crc32(
            struct.pack(
                "<HBHBfffffffB",
                item.seq,
                item.frame,
                item.command,
                item.autocontinue,
                item.param1,
                item.param2,
                item.param3,
                item.param4,
                item.x,
                item.y,
                item.z,
                item.mission_type,
            ),
            crc,
        )
    return crc


# -- resolved for flying -----------------------------------------------------------------------------
@dataclass(frozen=True)
class NavItem:
    """A mission item in world ENU: `xy` None where the vehicle is; `z` metres, above home if
    `z_relative`, else world ENU; None to keep the altitude."""

    seq: int
    command: int
    xy: np.ndarray | None
    z: float | None
    z_relative: bool
    params: tuple[float, float, float, float]
    autocontinue: bool


def resolve(items: list[MissionItem], origin: GeoOrigin) -> list[NavItem]:
    out = []
    for item in items:
        xy: np.ndarray | None = None
        z: float | None = None
        relative = False
        if item.frame in GLOBAL_FRAMES:
            relative = GLOBAL_FRAMES[item.frame]
            if item.x != 0 or item.y != 0:  # PX4: 0, 0 is "where the vehicle is"
                xy = origin.to_enu(item.x * 1e-7, item.y * 1e-7, origin.altitude_m)[:2]
            if math.isfinite(item.z):
                z = item.z if relative else item.z - origin.altitude_m
        params = (item.param1, item.param2, item.param3, item.param4)
        out.append(NavItem(item.seq, item.command, xy, z, relative, params, bool(item.autocontinue)))
    return out


@dataclass
class Order:
    """What the navigator asks of the commander this tick: fly to `target` (world ENU) at `speed_xy`
    (None: cruise), land at `target`'s xy, or switch to Return mode."""

    kind: str  # "goto", "land", "return"
    target: np.ndarray
    speed_xy: float | None = None
    speed_up: float | None = None
    speed_down: float | None = None


@dataclass
class NavLimits:
    """The parameters the navigator reads each tick."""

    home_z: float
    takeoff_alt_m: float  # MIS_TAKEOFF_ALT
    acceptance_radius_m: float  # NAV_ACC_RAD
    altitude_radius_m: float  # NAV_MC_ALT_RAD


@dataclass
class MissionRunner:
    """The mission navigator: its current item, the items reached, and where to fly meanwhile.
    `events` collects ("current", seq) and ("reached", seq) for MISSION_CURRENT and MISSION_ITEM_REACHED."""

    items: list[NavItem]
    current: int = 0
    reached: int = -1
    finished: bool = False
    started: bool = False
    events: list[tuple[str, int]] = field(default_factory=list)
    speed_xy: float | None = None
    speed_up: float | None = None
    speed_down: float | None = None
    _anchor: np.ndarray | None = None  # where the current item began (targets "where the vehicle is")
    _arrived_s: float | None = None
    _held_at: np.ndarray | None = None  # where the last item held: the mission ends holding there
    _jumps_done: dict[int, int] = field(default_factory=dict)
    _climbing_first: bool = False

    def set_current(self, seq: int) -> bool:
        """Make `seq` the current item (MISSION_SET_CURRENT, DO_SET_MISSION_CURRENT, MISSION_START)."""
        if not 0 <= seq < len(self.items):
            return False
        self.current = seq
        self.finished = False
        self._start_item()
        self.events.append(("current", seq))
        return True

    def restart(self) -> None:
        self.reached = -1
        self.started = False
        self.speed_xy = self.speed_up = self.speed_down = None
        self._jumps_done.clear()
        self.set_current(0)

    def begin(self, landed: bool) -> None:
        """Entering AUTO.MISSION: a finished mission starts again from its first item; a paused one goes on
        with its current item."""
        if self.finished:
            self.restart()
        self.started = True
        self._start_item()
        self._climbing_first = landed and self.items[self.current].command not in (TAKEOFF, LAND)

    def state(self, active: bool) -> int:
        """MISSION_CURRENT's mission_state."""
        if not self.items:
            return mavlink2.MISSION_STATE_NO_MISSION
        if self.finished:
            return mavlink2.MISSION_STATE_COMPLETE
        if not self.started:
            return mavlink2.MISSION_STATE_NOT_STARTED
        return mavlink2.MISSION_STATE_ACTIVE if active else mavlink2.MISSION_STATE_PAUSED

    def step(self, position: np.ndarray, landed: bool, now_s: float, limits: NavLimits) -> Order:
        for _ in range(len(self.items) + 1):  # items without a position pass in the same tick
            if self.finished or not self.items:
                if self._anchor is None:
                    self._anchor = position.copy() if self._held_at is None else self._held_at
                return self._goto(self._here(position))  # PX4 loiters where the mission ended
            item = self.items[self.current]
            if self._anchor is None:
                self._anchor = position.copy()
            order = self._fly(item, position, landed, now_s, limits)
            if order is not None:
                return order
        return self._goto(self._here(position))

    # -- internals -----------------------------------------------------------------------------------
    def _fly(self, item: NavItem, position: np.ndarray, landed: bool, now_s: float, limits: NavLimits):
        """The order for `item`, or None once it is done (the next item is current then)."""
        command = item.command
        if command == CHANGE_SPEED:
            self._change_speed(item.params)
            self._reach()
            return self._advance()
        if command == JUMP:
            return self._jump(item)
        if command in PASSED:
            self._reach()
            return self._advance()
        if command == RETURN:
            self._reach()
            self._advance()
            return Order("return", position.copy())
        target = self._target(item, position, limits)
        anchor = target if self._anchor is None else self._anchor
        if self._climbing_first:
            climb_to = max(float(target[2]), limits.home_z + limits.takeoff_alt_m)
            if position[2] < climb_to - limits.altitude_radius_m:
                return self._goto(np.array([anchor[0], anchor[1], climb_to]))
            self._climbing_first = False
        if command == TAKEOFF:
            above = np.array([anchor[0], anchor[1], target[2]])
            if position[2] < target[2] - limits.altitude_radius_m:
                return self._goto(above)
            return self._reached_then(item, above, now_s, 0.0)
        if command == LAND:
            horizontal = float(np.hypot(*(target[:2] - position[:2])))
            if item.xy is not None and horizontal > limits.acceptance_radius_m and not landed:
                return self._goto(np.array([target[0], target[1], position[2]]))
            if landed:
                self._reach()
                return self._advance()
            return Order("land", np.array([target[0], target[1], position[2]]), speed_down=self.speed_down)
        if command == DELAY:
            return self._reached_then(item, self._here(position), now_s, item.params[0])
        radius = item.params[1] if command == WAYPOINT and item.params[1] > 0 else limits.acceptance_radius_m
        inside = (
            float(np.hypot(*(target[:2] - position[:2]))) <= radius
            and abs(float(target[2] - position[2])) <= limits.altitude_radius_m
        )
        if not inside and self._arrived_s is None:
            return self._goto(target)
        if command == LOITER_UNLIM:
            return self._goto(target)
        return self._reached_then(item, target, now_s, item.params[0])

    def _reached_then(self, item: NavItem, hold_at: np.ndarray, now_s: float, hold_s: float) -> Order | None:
        if self._arrived_s is None:
            self._arrived_s = now_s
        self._held_at = hold_at
        if now_s - self._arrived_s < hold_s or not item.autocontinue:
            if not item.autocontinue and self.reached != self.current:
                self._reach()
            return self._goto(hold_at)
        self._reach()
        return self._advance()

    def _target(self, item: NavItem, position: np.ndarray, limits: NavLimits) -> np.ndarray:
        assert self._anchor is not None
        xy = self._anchor[:2] if item.xy is None else item.xy
        if item.z is None:
            z = float(self._anchor[2])
        else:
            z = item.z + limits.home_z if item.z_relative else item.z
        return np.array([xy[0], xy[1], z])

    def _here(self, position: np.ndarray) -> np.ndarray:
        return (self._anchor if self._anchor is not None else position).copy()

    def _goto(self, target: np.ndarray) -> Order:
        return Order("goto", target, self.speed_xy, self.speed_up, self.speed_down)

    def _change_speed(self, params: tuple[float, float, float, float]) -> None:
        speed_type, speed = int(params[0]), params[1]
        if not (math.isfinite(speed) and speed > 0):  # -1: no change
            return
        if speed_type in (0, 1):
            self.speed_xy = speed
        elif speed_type == 2:
            self.speed_up = speed
        elif speed_type == 3:
            self.speed_down = speed

    def _jump(self, item: NavItem) -> Order | None:
        repeat = int(item.params[1])
        done = self._jumps_done.get(item.seq, 0)
        self._reach()
        if repeat < 0 or done < repeat:
            self._jumps_done[item.seq] = done + 1
            self.set_current(int(item.params[0]))
            return None
        return self._advance()

    def _reach(self) -> None:
        self.reached = self.current
        self.events.append(("reached", self.current))

    def _advance(self) -> Order | None:
        """Make the next item current (or finish); None, for `_fly`: this item is done."""
        if self.current + 1 >= len(self.items):
            if self.reached != self.current:
                self._reach()
            self.finished = True
            self._anchor = None
            return None
        self.current += 1
        self._start_item()
        self.events.append(("current", self.current))
        return None

    def _start_item(self) -> None:
        self._anchor = None
        self._arrived_s = None
        self._held_at = None


# -- geofence and rally points -------------------------------------------------------------------------
@dataclass(frozen=True)
class Geofence:
    """PX4's geofence zones in world ENU (x east, y north): the vehicle must be inside one inclusion zone
    when there is any, and outside every exclusion zone."""

    polygons: tuple[tuple[bool, np.ndarray], ...] = ()  # (inclusion, vertices (n, 2))
    circles: tuple[tuple[bool, np.ndarray, float], ...] = ()  # (inclusion, centre (2,), radius m)

    @classmethod
    def from_items(cls, items: list[MissionItem], origin: GeoOrigin) -> Geofence:
        polygons, circles = [], []
        k = 0
        while k < len(items):
            item = items[k]
            xy = origin.to_enu(item.x * 1e-7, item.y * 1e-7, origin.altitude_m)[:2]
            if item.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
                n = int(item.param1)
                vertices = [origin.to_enu(v.x * 1e-7, v.y * 1e-7, origin.altitude_m)[:2] for v in items[k : k + n]]
                polygons.append((item.command == POLYGON_INCLUSION, np.array(vertices)))
                k += n
                continue
            if item.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
                circles.append((item.command == CIRCLE_INCLUSION, xy, float(item.param1)))
            k += 1
        return cls(tuple(polygons), tuple(circles))

    def __bool__(self) -> bool:
        return bool(self.polygons or self.circles)

    def violation(self, xy: np.ndarray) -> str | None:
        """Why the horizontal position `xy` breaks the zones, or None."""
        inclusions = 0
        inside_one = False
        for inclusion, vertices in self.polygons:
            inside = inside_polygon(xy, vertices)
            if inclusion:
                inclusions += 1
                inside_one = inside_one or inside
            elif inside:
                return "inside an exclusion polygon"
        for inclusion, centre, radius in self.circles:
            inside = float(np.hypot(*(xy - centre))) <= radius
            if inclusion:
                inclusions += 1
                inside_one = inside_one or inside
            elif inside:
                return "inside an exclusion circle"
        if inclusions and not inside_one:
            return "outside the inclusion zones"
        return None


def rally_points(items: list[MissionItem], origin: GeoOrigin) -> list[NavItem]:
    return [item for item in resolve(items, origin) if item.command == RALLY_POINT and item.xy is not None]


__all__ = [
    "FENCE",
    "MAX_ITEMS",
    "MISSION",
    "MISSION_TYPES",
    "RALLY",
    "Geofence",
    "MissionItem",
    "MissionRunner",
    "NavItem",
    "NavLimits",
    "Order",
    "check_item",
    "check_plan",
    "plan_crc",
    "rally_points",
    "resolve",
]
