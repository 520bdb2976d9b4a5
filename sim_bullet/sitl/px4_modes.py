"""PX4's flight modes, arming and offboard rules for one SITL vehicle, without any MAVLink or sockets.

`Commander` is the vehicle's commander and navigator in one: it holds the mode and the armed state, answers
arm/disarm/takeoff/land/hold/return/mode requests with a MAV_RESULT and a reason, applies the offboard
rules (a setpoint stream before entry, COM_OF_LOSS_T then COM_OBL_RC_ACT after loss), detects landing,
auto-disarms (COM_DISARM_LAND, COM_DISARM_PRFLT), and turns the mode into one `Guidance` per tick: a velocity
setpoint in world ENU plus a yaw rate, which is what the simulated low-level controller tracks. Everything
here is ENU; the MAVLink edge (vehicle.py, frames.py) converts.

PX4 custom_mode = main_mode << 16 | sub_mode << 24 (PX4's px4_custom_mode.h). There is no RC in this SITL, so
the manual modes (MANUAL, STABILIZED, ACRO) are refused, and POSCTL/ALTCTL hold position like AUTO.LOITER.

AUTO.MISSION flies the uploaded mission through its navigator (`mission.MissionRunner`): switching to it
needs a mission, switching away pauses it, switching back resumes it. The geofence (`mission.Geofence`,
GF_MAX_HOR_DIST and GF_MAX_VER_DIST from home) is checked every tick while armed: entering a breach says
so and takes GF_ACTION (0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land, PX4's values), once per
breach; arming is refused while in breach. Return mode flies to the nearest of home and the rally points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .frames import wrap_pi
from .mission import Geofence, MissionRunner, NavItem, NavLimits
from .params import ParamStore

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
DENIED = mavlink2.MAV_RESULT_DENIED
UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED
FAILED = mavlink2.MAV_RESULT_FAILED

FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: skip the checks (arm) or disarm in the air (kill)

LANDED_HEIGHT_M = 0.02  # above the resting height: on the ground
AIRBORNE_HEIGHT_M = 0.05  # above the resting height: off the ground
LAND_DETECT_S = 0.3  # on the ground and slow for this long: landed (PX4's land detector takes ~1 s)
OFFBOARD_STREAM_GAP_S = 0.5  # PX4 enters offboard only while setpoints arrive at >= 2 Hz
IDLE_DESCENT_M_S = 0.3  # armed on the ground: push down so the motors idle instead of hovering
GF_ACTIONS = ("none", "warning", "hold", "return", "terminate", "land")  # GF_ACTION's values, in order


class Mode(Enum):
    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return main << 16 | sub << 24

    @property
    def is_auto(self) -> bool:
        return self.value[0] == 4


_BY_MAIN_SUB = {mode.value: mode for mode in Mode}
HOLD_LIKE = (Mode.AUTO_LOITER, Mode.POSCTL, Mode.ALTCTL, Mode.AUTO_READY)
NEEDS_RC = (Mode.MANUAL, Mode.STABILIZED, Mode.ACRO)


def mode_from_custom(custom_mode: int) -> Mode | None:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return mode_from_main_sub(main, sub)


def mode_from_main_sub(main: int, sub: int) -> Mode | None:
    """The mode DO_SET_MODE names (p2 main, p3 sub); a main mode without sub modes ignores p3."""
    if main != 4:
        sub = 0
    return _BY_MAIN_SUB.get((main, sub))


@dataclass
class OffboardSetpoint:
    """One SET_POSITION_TARGET_LOCAL_NED, already in ENU; None where the type mask ignores a whole group,
    NaN in an axis it ignores alone."""

    position_m: np.ndarray | None
    velocity_m_s: np.ndarray | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None


@dataclass
class Guidance:
    velocity_m_s: np.ndarray  # (3,) world ENU
    yaw_rate_rad_s: float
    motors_on: bool


@dataclass
class VehicleState:
    """What the commander reads of the vehicle each tick (world ENU, the estimator's view)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    yaw_rad: float
    tilt_rad: float
    height_m: float  # above the resting height on the floor
    alive: bool
    battery_critical: bool


class Commander:
    def __init__(self, params: ParamStore, home_m: np.ndarray, yaw_rad: float, max_yaw_rate_rad_s: float) -> None:
        self.params = params
        self.home_m = np.array(home_m, dtype=float)
        self.max_yaw_rate = max_yaw_rate_rad_s
        self.mode = Mode.AUTO_LOITER
        self.armed = False
        self.landed = True
        self.failsafe: str | None = None
        self.messages: list[tuple[int, str]] = []  # (MAV_SEVERITY, text) for STATUSTEXT, drained by the link
        self.reset_controller = False  # set when the low-level integrators must start from zero
        self._hold_m = self.home_m.copy()
        self._hold_yaw = yaw_rad
        self._target_alt = 0.0
        self._rtl_phase = "climb"
        self._setpoint: OffboardSetpoint | None = None
        self._last_setpoint_s = -math.inf
        self._ground_since: float | None = 0.0
        self._landed_since = 0.0
        self._armed_at = 0.0
        self._flown_since_arm = False
        self._idle = True
        self._state: VehicleState | None = None
        self.now_s = 0.0
        self.mission = MissionRunner([])
        self.geofence = Geofence()
        self.rally: list[NavItem] = []
        self.fence_breach: str | None = None  # why the vehicle is outside its geofence now, or None
        self.fence_breaches = 0
        self._hold_speed: float | None = None  # a reposition's ground speed; None: MPC_XY_VEL_MAX
        self._rtl_target = self.home_m.copy()

    # -- requests (each returns MAV_RESULT, reason) ----------------------------------------------------
    def prearm_failures(self) -> list[str]:
        s = self._state
        failures = []
        if s is None:
            return ["no state yet"]
        if not s.alive:
            failures.append("vehicle crashed")
        if not self.landed:
            failures.append("vehicle not landed")
        if s.battery_critical:
            failures.append("battery critical")
        if s.tilt_rad > math.radians(30):
            failures.append("attitude not level")
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
            failures.append(f"arming not allowed in {self.mode.name}")
        if self.mode is Mode.AUTO_MISSION and not self.mission.items:
            failures.append("no mission")
        if self.geofence_on and self._fence_violation(s) is not None:
            failures.append("outside the geofence")
        if self.mode is Mode.OFFBOARD and not self._stream_alive():
            failures.append("no offboard setpoint stream")
        return failures

    def arm(self, force: bool = False) -> tuple[int, str]:
        if self.armed:
            return ACCEPTED, "already armed"
        failures = [] if force else self.prearm_failures()
        if self._state is not None and not self._state.alive:
            failures = ["vehicle crashed"]
        if failures:
            return DENIED, "Arming denied: " + ", ".join(failures)
        self.armed = True
        self._armed_at = self.now_s
        self._flown_since_arm = False
        self.failsafe = None
        self.reset_controller = True
        if self._state is not None and self.landed:
            self.home_m = self._state.position_m.copy()
        if self.mode is Mode.AUTO_MISSION:
            self.mission.begin(self.landed)
        return ACCEPTED, "armed"

    def disarm(self, force: bool = False) -> tuple[int, str]:
        if not self.armed:
            return ACCEPTED, "already disarmed"
        if not self.landed and not force:
            return DENIED, "Disarming denied: not landed"
        self._disarm("disarmed")
        return ACCEPTED, "disarmed"

    def takeoff(self, altitude_amsl_m: float = math.nan) -> tuple[int, str]:
        if not self.armed:
            return DENIED, "Takeoff denied: not armed"
        s = self._state
        if math.isfinite(altitude_amsl_m):
            self._target_alt = altitude_amsl_m
        else:
            self._target_alt = self.home_m[2] + self.params.get("MIS_TAKEOFF_ALT")
        if s is not None:
            self._hold_m = s.position_m.copy()
            self._hold_yaw = s.yaw_rad
        self._set(Mode.AUTO_TAKEOFF)
        return ACCEPTED, "takeoff"

    def land(self) -> tuple[int, str]:
        self._capture_hold()
        self._set(Mode.AUTO_LAND)
        return ACCEPTED, "land"

    def return_to_launch(self) -> tuple[int, str]:
        self._capture_hold()
        self._rtl_phase = "climb"
        self._rtl_target = self._return_destination()
        self._set(Mode.AUTO_RTL)
        return ACCEPTED, "return"

    def hold(
        self, position_m: np.ndarray | None = None, speed_m_s: float | None = None, yaw_rad: float | None = None
    ) -> tuple[int, str]:
        """AUTO.LOITER where the vehicle is, or at `position_m` (a reposition: flown at `speed_m_s`, facing
        `yaw_rad`, when given)."""
        self._capture_hold()
        if position_m is not None:
            self._hold_m = np.array(position_m, dtype=float)
            self._hold_speed = speed_m_s
        if yaw_rad is not None:
            self._hold_yaw = yaw_rad
        self._set(Mode.AUTO_LOITER)
        return ACCEPTED, "hold"

    def load_mission(self, items: list[NavItem]) -> None:
        """A new mission (uploaded whole): flown from its first item, at once if flying the old one."""
        self.mission = MissionRunner(items)
        if items:
            self.mission.events.append(("current", 0))
            if self.mode is Mode.AUTO_MISSION:
                self.mission.begin(self.landed)
        elif self.mode is Mode.AUTO_MISSION:
            self._say("Mission cleared, holding", mavlink2.MAV_SEVERITY_WARNING)
            self.hold()

    def start_mission(self, first: int | None = None) -> tuple[int, str]:
        """MISSION_START: AUTO.MISSION from item `first` (None: the current one)."""
        if first is not None and not self.mission.set_current(first):
            return DENIED, f"mission has no item {first}"
        return self.set_mode(Mode.AUTO_MISSION)

    @property
    def geofence_on(self) -> bool:
        """Whether the geofence is active: an action other than none, and zones or a distance limit."""
        p = self.params
        limits = p.get("GF_MAX_HOR_DIST") > 0 or p.get("GF_MAX_VER_DIST") > 0
        return int(p.get("GF_ACTION")) != 0 and (bool(self.geofence) or limits)

    def set_mode(self, mode: Mode | None) -> tuple[int, str]:
        if mode is None:
            return UNSUPPORTED, "unknown mode"
        if mode is self.mode:
            return ACCEPTED, "mode unchanged"
        if mode in NEEDS_RC:
            return DENIED, f"{mode.name} needs manual control (no RC in SITL)"
        if mode is Mode.AUTO_MISSION:
            if not self.mission.items:
                return DENIED, "Mission denied: no mission loaded"
            self.mission.begin(self.landed)
            self._set(Mode.AUTO_MISSION)
            return ACCEPTED, "mission"
        if mode is Mode.OFFBOARD:
            if not self._stream_alive():
                return DENIED, "Offboard denied: no setpoint stream (>= 2 Hz) before entry"
            self.failsafe = None
            self._set(Mode.OFFBOARD)
            return ACCEPTED, "offboard"
        if mode is Mode.AUTO_TAKEOFF:
            return self.takeoff()
        if mode is Mode.AUTO_LAND:
            return self.land()
        if mode is Mode.AUTO_RTL:
            return self.return_to_launch()
        self._capture_hold()
        self._set(mode)
        return ACCEPTED, mode.name

    def offboard_setpoint(self, setpoint: OffboardSetpoint) -> None:
        self._setpoint = setpoint
        self._last_setpoint_s = self.now_s

    # -- one tick --------------------------------------------------------------------------------------
    def update(self, now_s: float, state: VehicleState) -> Guidance:
        self.now_s = now_s
        self._state = state
        self._detect_landing(state)
        if not state.alive:
            if self.armed:
                self._disarm("vehicle crashed", severity=mavlink2.MAV_SEVERITY_CRITICAL)
            return Guidance(np.zeros(3), 0.0, False)
        self._offboard_failsafe()
        self._check_geofence(state)
        self._auto_disarm()
        if not self.armed:
            return Guidance(np.zeros(3), 0.0, False)
        velocity, yaw_rate = self._mode_command(state)
        climbing = velocity[2] > 0.05
        if self.landed and not climbing:
            if not self._idle:
                self.reset_controller = True
            self._idle = True
            return Guidance(np.array([0.0, 0.0, -IDLE_DESCENT_M_S]), 0.0, True)
        if self._idle:
            self.reset_controller = True
            self._idle = False
        return Guidance(velocity, yaw_rate, True)

    @property
    def landed_state(self) -> int:
        if self.landed:
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self.mode is Mode.AUTO_TAKEOFF:
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        if self.mode is Mode.AUTO_LAND or (self.mode is Mode.AUTO_RTL and self._rtl_phase == "land"):
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    # -- internals -------------------------------------------------------------------------------------
    def _set(self, mode: Mode) -> None:
        self.mode = mode
        if mode is not Mode.AUTO_LOITER:
            self._hold_speed = None

    def _say(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        self.messages.append((severity, text))

    def _disarm(self, why: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        self.armed = False
        self._say(f"Disarmed: {why}", severity)
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF):
            self._capture_hold()
            self._set(Mode.AUTO_LOITER)

    def _capture_hold(self) -> None:
        self._hold_speed = None
        if self._state is not None:
            self._hold_m = self._state.position_m.copy()
            self._hold_yaw = self._state.yaw_rad

    def _return_destination(self) -> np.ndarray:
        """Home or the nearest rally point (PX4's RTL_TYPE 0), horizontally from where the vehicle is."""
        here = self._state.position_m if self._state is not None else self.home_m
        best = self.home_m.copy()
        best_distance = float(np.hypot(*(best[:2] - here[:2])))
        for point in self.rally:
            assert point.xy is not None
            z = self.home_m[2] if point.z is None else point.z + (self.home_m[2] if point.z_relative else 0.0)
            distance = float(np.hypot(*(point.xy - here[:2])))
            if distance < best_distance:
                best, best_distance = np.array([point.xy[0], point.xy[1], z]), distance
        return best

    def _fence_violation(self, s: VehicleState) -> str | None:
        p = self.params
        offset = s.position_m - self.home_m
        max_hor, max_ver = p.get("GF_MAX_HOR_DIST"), p.get("GF_MAX_VER_DIST")
        if max_hor > 0 and float(np.hypot(*offset[:2])) > max_hor:
            return f"beyond {max_hor:g} m from home"
        if max_ver > 0 and float(offset[2]) > max_ver:
            return f"above {max_ver:g} m over home"
        return self.geofence.violation(s.position_m[:2])

    def _check_geofence(self, s: VehicleState) -> None:
        """Enter or leave a breach; the action is taken on entering, once."""
        why = self._fence_violation(s) if self.armed and self.geofence_on else None
        if why is None or self.fence_breach is not None:
            self.fence_breach = why
            return
        self.fence_breach = why
        self.fence_breaches += 1
        action = GF_ACTIONS[int(self.params.get("GF_ACTION"))]
        self._say(f"Geofence breached: {why}, action {action}", mavlink2.MAV_SEVERITY_CRITICAL)
        if action == "hold":
            self.hold()
        elif action == "return":
            self.return_to_launch()
        elif action == "land":
            self.land()
        elif action == "terminate":
            self._disarm("flight termination (geofence)", mavlink2.MAV_SEVERITY_EMERGENCY)

    def _stream_alive(self) -> bool:
        """PX4's offboard availability: the newest setpoint is at most 0.5 s old (a >= 2 Hz stream). PX4
        checks only the newest one, so MAVSDK's set-then-start() (one setpoint, then 20 Hz) enters."""
        return self.now_s - self._last_setpoint_s <= OFFBOARD_STREAM_GAP_S

    def _detect_landing(self, s: VehicleState) -> None:
        on_ground = s.height_m < LANDED_HEIGHT_M and abs(s.velocity_m_s[2]) < 0.2
        if s.height_m > AIRBORNE_HEIGHT_M:
            if self.landed:
                self._flown_since_arm = self._flown_since_arm or self.armed
            self.landed = False
            self._ground_since = None
            return
        if on_ground:
            if self._ground_since is None:
                self._ground_since = self.now_s
            if not self.landed and self.now_s - self._ground_since >= LAND_DETECT_S:
                self.landed = True
                self._landed_since = self.now_s
                self._say("Landing detected")

    def _offboard_failsafe(self) -> None:
        if self.mode is not Mode.OFFBOARD:
            return
        loss_s = self.params.get("COM_OF_LOSS_T")
        if self.now_s - self._last_setpoint_s <= loss_s:
            return
        action = int(self.params.get("COM_OBL_RC_ACT"))
        self.failsafe = "offboard lost"
        self._say(f"Failsafe activated: offboard setpoints lost for {loss_s:g} s", mavlink2.MAV_SEVERITY_WARNING)
        self._capture_hold()
        if action == 3:
            self._rtl_phase = "climb"
            self._set(Mode.AUTO_RTL)
        elif action == 4:
            self._set(Mode.AUTO_LAND)
        elif action in (6, 7):
            self._set(Mode.AUTO_LOITER)
            self._disarm("offboard lost (COM_OBL_RC_ACT)", mavlink2.MAV_SEVERITY_CRITICAL)
        else:  # position, altitude, manual: without RC these fall back to hold, as PX4 does
            self._set(Mode.AUTO_LOITER)

    def _auto_disarm(self) -> None:
        if not (self.armed and self.landed):
            return
        after_land = self.params.get("COM_DISARM_LAND")
        preflight = self.params.get("COM_DISARM_PRFLT")
        if self._flown_since_arm and after_land >= 0 and self.now_s - self._landed_since >= after_land:
            self._disarm("landed")
        elif (
            not self._flown_since_arm
            and preflight > 0
            and self.mode is not Mode.AUTO_TAKEOFF
            and self.now_s - self._armed_at >= preflight
        ):
            self._disarm("no takeoff (COM_DISARM_PRFLT)")

    def _goto(self, s: VehicleState, target: np.ndarray, speed_xy: float, feedforward=None) -> np.ndarray:
        p = self.params
        error = target - s.position_m
        vxy = p.get("MPC_XY_P") * error[:2] + (0.0 if feedforward is None else feedforward[:2])
        speed = float(np.hypot(*vxy))
        if speed > speed_xy:
            vxy *= speed_xy / speed
        vz = p.get("MPC_Z_P") * error[2] + (0.0 if feedforward is None else feedforward[2])
        vz = min(max(vz, -p.get("MPC_Z_VEL_MAX_DN")), p.get("MPC_Z_VEL_MAX_UP"))
        return np.array([vxy[0], vxy[1], vz])

    def _heading(self, s: VehicleState, yaw_target: float) -> float:
        rate = self.params.get("MPC_YAW_P") * wrap_pi(yaw_target - s.yaw_rad)
        return float(np.clip(rate, -self.max_yaw_rate, self.max_yaw_rate))

    def _mode_command(self, s: VehicleState) -> tuple[np.ndarray, float]:
        p = self.params
        cruise = p.get("MPC_XY_CRUISE")
        if self.mode is Mode.AUTO_TAKEOFF:
            target = np.array([self._hold_m[0], self._hold_m[1], self._target_alt])
            velocity = self._goto(s, target, cruise)
            velocity[2] = min(velocity[2], p.get("MPC_TKO_SPEED"))
            if s.position_m[2] >= self._target_alt - 0.05:
                self._hold_m = target
                self._set(Mode.AUTO_LOITER)
                self._say("Takeoff complete, holding")
            return velocity, self._heading(s, self._hold_yaw)
        if self.mode is Mode.AUTO_LAND:
            return self._land_command(s), self._heading(s, self._hold_yaw)
        if self.mode is Mode.AUTO_RTL:
            return self._rtl_command(s), self._heading(s, self._hold_yaw)
        if self.mode is Mode.OFFBOARD and self._setpoint is not None:
            return self._offboard_command(s)
        if self.mode is Mode.AUTO_MISSION:
            return self._mission_command(s)
        speed = p.get("MPC_XY_VEL_MAX") if self._hold_speed is None else self._hold_speed
        return self._goto(s, self._hold_m, speed), self._heading(s, self._hold_yaw)

    def _mission_command(self, s: VehicleState) -> tuple[np.ndarray, float]:
        p = self.params
        limits = NavLimits(self.home_m[2], p.get("MIS_TAKEOFF_ALT"), p.get("NAV_ACC_RAD"), p.get("NAV_MC_ALT_RAD"))
        order = self.mission.step(s.position_m, self.landed, self.now_s, limits)
        if order.kind == "return":
            self.return_to_launch()
            return self._rtl_command(s), self._heading(s, self._hold_yaw)
        self._hold_m = order.target.copy()  # the land command descends over it
        if order.kind == "land":
            velocity = self._land_command(s)
            if order.speed_down is not None:
                velocity[2] = -min(order.speed_down, p.get("MPC_Z_VEL_MAX_DN"))
            return velocity, self._heading(s, self._hold_yaw)
        cruise = p.get("MPC_XY_CRUISE") if order.speed_xy is None else min(order.speed_xy, p.get("MPC_XY_VEL_MAX"))
        velocity = self._goto(s, order.target, cruise)
        if order.speed_up is not None:
            velocity[2] = min(velocity[2], order.speed_up)
        if order.speed_down is not None:
            velocity[2] = max(velocity[2], -order.speed_down)
        return velocity, self._heading(s, self._hold_yaw)

    def _land_command(self, s: VehicleState) -> np.ndarray:
        velocity = self._goto(s, np.array([self._hold_m[0], self._hold_m[1], s.position_m[2]]), 0.5)
        velocity[2] = -self.params.get("MPC_LAND_SPEED")
        return velocity

    def _rtl_command(self, s: VehicleState) -> np.ndarray:
        p = self.params
        return_alt = max(self._hold_m[2], self.home_m[2] + p.get("RTL_RETURN_ALT"))
        if self._rtl_phase == "climb":
            if s.position_m[2] >= return_alt - 0.1:
                self._rtl_phase = "return"
            return self._goto(s, np.array([self._hold_m[0], self._hold_m[1], return_alt]), p.get("MPC_XY_CRUISE"))
        if self._rtl_phase == "return":
            target = np.array([self._rtl_target[0], self._rtl_target[1], return_alt])
            if np.hypot(*(target[:2] - s.position_m[:2])) < 0.1:
                self._rtl_phase = "land"
                self._hold_m = target
            return self._goto(s, target, p.get("MPC_XY_CRUISE"))
        return self._land_command(s)

    def _offboard_command(self, s: VehicleState) -> tuple[np.ndarray, float]:
        sp = self._setpoint
        assert sp is not None
        p = self.params
        feedforward = np.zeros(3) if sp.velocity_m_s is None else np.nan_to_num(sp.velocity_m_s)
        if sp.position_m is not None:
            free = np.isnan(sp.position_m)  # axes given no position: velocity only
            target = np.where(free, s.position_m, sp.position_m)
            velocity = np.where(free, feedforward, self._goto(s, target, p.get("MPC_XY_VEL_MAX"), feedforward))
        else:
            velocity = feedforward
        if sp.yaw_rate_rad_s is not None:
            yaw_rate = float(np.clip(sp.yaw_rate_rad_s, -self.max_yaw_rate, self.max_yaw_rate))
        elif sp.yaw_rad is not None:
            yaw_rate = self._heading(s, sp.yaw_rad)
        else:
            yaw_rate = 0.0
        return velocity, yaw_rate


@dataclass
class ModeReport:
    """What the heartbeat carries for a commander."""

    base_mode: int
    custom_mode: int
    system_status: int


def heartbeat_fields(commander: Commander, alive: bool) -> ModeReport:
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
    mode = commander.mode
    if mode.is_auto:
        base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
    elif mode in (Mode.POSCTL, Mode.OFFBOARD):
        base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
    if commander.armed:
        base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    if not alive:
        status = mavlink2.MAV_STATE_EMERGENCY
    elif commander.failsafe is not None:
        status = mavlink2.MAV_STATE_CRITICAL
    elif commander.armed:
        status = mavlink2.MAV_STATE_ACTIVE
    else:
        status = mavlink2.MAV_STATE_STANDBY
    return ModeReport(base, mode.custom_mode, status)


__all__ = [
    "Commander",
    "Guidance",
    "Mode",
    "ModeReport",
    "OffboardSetpoint",
    "VehicleState",
    "heartbeat_fields",
    "mode_from_custom",
    "mode_from_main_sub",
]
