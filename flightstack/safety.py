"""The safety monitor: what overrides the policy when the estimator, the pose source, the peers, the geofence,
the policy or the operator says the drone must not simply fly on.

Small on purpose, so that it is tested on its own and works when the policy, the link or the estimator does
not: pure logic, no I/O, no threads, no clock of its own. The control loop
calls `SafetyMonitor.step` once per tick with what it knows and sends the command of the decision instead of
the policy's setpoint whenever that command is not `Command.NONE`.

Causes, in priority order (the first active one decides, `Cause` lists them in this order):

1. `ESTOP`: the operator's emergency stop. Land now (`LAND_NOW`), latched.
2. `ESTIMATOR_DIVERGED` / `POSE_LOST`: the estimator reports divergence, the position is not finite, or the
   last pose is older than `pose_timeout_s`. Without a trustworthy position nothing position-based can be
   flown, so hover (`HOVER`: level attitude, zero velocity, no position target) and, if the cause lasts
   `hover_before_land_s`, land (`LAND`), latched.
3. `GEOFENCE`: the position is outside the fence or closer than `geofence_margin_m` to any of its five
   faces (the four sides and the ceiling `z_max`). Stop and hold (`STOP_HOLD`) at the breach point
   clamped into the fence's inner box, so the hold target itself is never in the margin.
4. `POLICY`: the policy produced NaN or out-of-range output (`policy_ok` False). Hold position (`HOLD`).
5. `PEERS_LOST`: peers are expected but none has been heard for `peers_lost_timeout_s`. Hold position
   (`HOLD`): the policy flies on neighbour state and has none.

Estop outranks everything because it is the operator's decision. A bad position outranks the geofence
because a geofence check on a wrong position means nothing. The geofence outranks the policy and the peers
because it bounds where the drone can be whatever the policy does; policy failure outranks lost peers
because both hold position and the policy's is the more specific reason.

Recovery rules:
- `HOLD`, `STOP_HOLD` and `HOVER` are not latched: each tick re-evaluates the causes, so the state returns
  to `NOMINAL` (or to the next active cause) on the first tick its cause is clear. A `STOP_HOLD` drone holds
  a point inside the fence, so it clears once it has stopped there. The hover-to-land timer restarts when
  the position cause clears.
- `LAND` and `LAND_NOW` latch: once entered they hold until `reset()`, whatever the inputs do, because a
  landing that stops halfway when a flaky signal comes back is worse than a landing. `LAND_NOW` still
  replaces a latched `LAND` when the operator presses estop. `reset()` is the operator's step after the
  vehicle is down and the cause is understood; an estop still asserted at the next tick latches again.
- Time never runs backwards for the monitor: a `now_s` below the last one (or not finite) is read as the
  last one, so a clock glitch can delay a timer but cannot cancel a latch or raise. Likewise a position or
  pose age that is not a number reads as a failed estimator or a lost pose, never as an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np


class SafetyState(Enum):
    NOMINAL = "nominal"
    HOVER = "hover"
    LAND = "land"
    HOLD = "hold"
    STOP_HOLD = "stop_hold"
    LAND_NOW = "land_now"


class Command(Enum):
    """What the control loop sends this tick.

    NONE: the policy's setpoint. HOVER: level attitude and zero velocity, no position target (the position
    is not trusted). HOLD_POSITION: hold `SafetyDecision.hold_position_m`. STOP: brake to zero velocity and
    hold `SafetyDecision.hold_position_m`. LAND: descend in place and disarm on touchdown.
    """

    NONE = "none"
    HOVER = "hover"
    HOLD_POSITION = "hold_position"
    LAND = "land"
    STOP = "stop"


class Cause(Enum):
    """Why the monitor overrides the policy, in priority order (first is strongest)."""

    ESTOP = "estop"
    ESTIMATOR_DIVERGED = "estimator_diverged"
    POSE_LOST = "pose_lost"
    GEOFENCE = "geofence"
    POLICY = "policy"
    PEERS_LOST = "peers_lost"


COMMAND_OF_STATE = {
    SafetyState.NOMINAL: Command.NONE,
    SafetyState.HOVER: Command.HOVER,
    SafetyState.LAND: Command.LAND,
    SafetyState.HOLD: Command.HOLD_POSITION,
    SafetyState.STOP_HOLD: Command.STOP,
    SafetyState.LAND_NOW: Command.LAND,
}


def _check_finite(name: str, value: float, minimum: float = -math.inf) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < minimum:
        allowed = "finite" if minimum == -math.inf else f"finite and >= {minimum}"
        raise ValueError(f"{name} must be {allowed}, got {value!r}")


def _as_float(value: object) -> float:
    """The value as a float, NaN when it is none (the monitor reads garbage inputs as failures, not errors)."""
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


@dataclass(frozen=True)
class Geofence:
    """The box the drone may fly in, world ENU metres; the floor is the ground."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    z_max: float

    def __post_init__(self) -> None:
        for name in ("x_min", "x_max", "y_min", "y_max", "z_max"):
            _check_finite(f"geofence.{name}", getattr(self, name))
        if not (self.x_min < self.x_max and self.y_min < self.y_max and self.z_max > 0):
            raise ValueError(f"geofence must have x_min < x_max, y_min < y_max and z_max > 0, got {self}")


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """Thresholds of the monitor; seconds and metres."""

    pose_timeout_s: float = 0.5
    hover_before_land_s: float = 2.0
    peers_lost_timeout_s: float = 1.0
    geofence: Geofence
    geofence_margin_m: float = 0.2

    def __post_init__(self) -> None:
        _check_finite("pose_timeout_s", self.pose_timeout_s, 0.0)
        _check_finite("hover_before_land_s", self.hover_before_land_s, 0.0)
        _check_finite("peers_lost_timeout_s", self.peers_lost_timeout_s, 0.0)
        _check_finite("geofence_margin_m", self.geofence_margin_m, 0.0)
        if not isinstance(self.geofence, Geofence):
            raise ValueError(f"geofence must be a Geofence, got {type(self.geofence).__name__}")
        fence, margin = self.geofence, self.geofence_margin_m
        if 2 * margin >= min(fence.x_max - fence.x_min, fence.y_max - fence.y_min) or margin >= fence.z_max:
            raise ValueError(f"geofence_margin_m {margin} leaves no room inside the geofence {fence}")

    def inner_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) corners of the region where no geofence breach is reported; z from -inf."""
        fence, margin = self.geofence, self.geofence_margin_m
        lower = np.array([fence.x_min + margin, fence.y_min + margin, -np.inf])
        upper = np.array([fence.x_max - margin, fence.y_max - margin, fence.z_max - margin])
        return lower, upper


@dataclass(frozen=True)
class SafetyDecision:
    """One tick's verdict.

    causes: every cause active this tick, strongest first (the state follows the first one unless a latch
    holds). hold_position_m: the point to hold for HOLD_POSITION and STOP, None otherwise.
    """

    state: SafetyState
    command: Command
    reason: str
    causes: tuple[Cause, ...] = ()
    hold_position_m: tuple[float, float, float] | None = None


class SafetyMonitor:
    """The state machine of the module docstring; one per drone."""

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self._lower, self._upper = config.inner_box()
        self.reset()

    def reset(self) -> None:
        """Back to NOMINAL: clears the latches and every timer (the operator's step, see the module doc)."""
        self._now_s = -math.inf
        self._latched: SafetyState | None = None
        self._latched_reason = ""
        self._position_bad_since_s: float | None = None
        self._peers_silent_since_s: float | None = None
        self._state = SafetyState.NOMINAL
        self._hold_position_m: tuple[float, float, float] | None = None

    @property
    def state(self) -> SafetyState:
        return self._state

    def step(
        self,
        now_s: float,
        *,
        estimator_diverged: bool,
        pose_age_s: float,
        peers_heard: int,
        peers_expected: int,
        position: np.ndarray,
        policy_ok: bool,
        estop: bool,
    ) -> SafetyDecision:
        """Evaluate one tick.

        now_s: the loop's monotonic clock. pose_age_s: age of the newest pose measurement. peers_heard:
        peers whose messages are fresh this tick (the peer link's staleness window decides); peers_expected:
        how many the drone should hear, 0 for a solo flight. position: (3,) estimated position, world ENU.
        """
        now_s = _as_float(now_s)
        if math.isfinite(now_s) and now_s > self._now_s:
            self._now_s = now_s
        elif not math.isfinite(self._now_s):
            self._now_s = 0.0
        now = self._now_s
        cfg = self.config

        try:
            position = np.asarray(position, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            position = np.full(3, np.nan)
        position_finite = position.shape == (3,) and bool(np.isfinite(position).all())
        pose_age_s = _as_float(pose_age_s)
        age_ok = math.isfinite(pose_age_s) and pose_age_s <= cfg.pose_timeout_s

        causes: list[Cause] = []
        reasons: dict[Cause, str] = {}
        if estop:
            causes.append(Cause.ESTOP)
            reasons[Cause.ESTOP] = "operator estop: landing now"
        if estimator_diverged or not position_finite:
            causes.append(Cause.ESTIMATOR_DIVERGED)
            reasons[Cause.ESTIMATOR_DIVERGED] = (
                "estimator diverged"
                if estimator_diverged
                else f"estimated position not a finite 3-vector: {position.tolist()}"
            )
        if not age_ok:
            causes.append(Cause.POSE_LOST)
            reasons[Cause.POSE_LOST] = f"pose lost: age {pose_age_s!r} s > {cfg.pose_timeout_s} s"

        position_bad = Cause.ESTIMATOR_DIVERGED in causes or Cause.POSE_LOST in causes
        if position_bad:
            if self._position_bad_since_s is None:
                self._position_bad_since_s = now
        else:
            self._position_bad_since_s = None

        if position_finite and bool(((position < self._lower) | (position > self._upper)).any()):
            causes.append(Cause.GEOFENCE)
            reasons[Cause.GEOFENCE] = (
                f"geofence: position {np.round(position, 3).tolist()} outside "
                f"{np.round(self._lower, 3).tolist()}..{np.round(self._upper, 3).tolist()} "
                f"(fence less {cfg.geofence_margin_m} m margin)"
            )
        if not policy_ok:
            causes.append(Cause.POLICY)
            reasons[Cause.POLICY] = "policy output invalid (NaN or out of range)"

        if peers_expected > 0 and peers_heard <= 0:
            if self._peers_silent_since_s is None:
                self._peers_silent_since_s = now
            silent_s = now - self._peers_silent_since_s
            if silent_s >= cfg.peers_lost_timeout_s:
                causes.append(Cause.PEERS_LOST)
                reasons[Cause.PEERS_LOST] = f"all {peers_expected} peers silent for {silent_s:.2f} s"
        else:
            self._peers_silent_since_s = None

        if Cause.ESTOP in causes:
            self._latch(SafetyState.LAND_NOW, reasons[Cause.ESTOP])
        elif (
            self._latched is None
            and self._position_bad_since_s is not None
            and now - self._position_bad_since_s >= cfg.hover_before_land_s
        ):
            first = next(c for c in causes if c in (Cause.ESTIMATOR_DIVERGED, Cause.POSE_LOST))
            self._latch(SafetyState.LAND, f"{reasons[first]} for {cfg.hover_before_land_s} s: landing")

        if self._latched is not None:
            state, reason = self._latched, self._latched_reason
        elif position_bad:
            first = next(c for c in causes if c in (Cause.ESTIMATOR_DIVERGED, Cause.POSE_LOST))
            state, reason = SafetyState.HOVER, f"{reasons[first]}: hovering"
        elif Cause.GEOFENCE in causes:
            state, reason = SafetyState.STOP_HOLD, reasons[Cause.GEOFENCE]
        elif Cause.POLICY in causes:
            state, reason = SafetyState.HOLD, reasons[Cause.POLICY]
        elif Cause.PEERS_LOST in causes:
            state, reason = SafetyState.HOLD, reasons[Cause.PEERS_LOST]
        else:
            state, reason = SafetyState.NOMINAL, "nominal"

        if state in (SafetyState.HOLD, SafetyState.STOP_HOLD):
            if state is not self._state or self._hold_position_m is None:
                target = np.clip(position, self._lower, self._upper) if state is SafetyState.STOP_HOLD else position
                self._hold_position_m = (float(target[0]), float(target[1]), float(target[2]))
        else:
            self._hold_position_m = None
        self._state = state
        return SafetyDecision(state, COMMAND_OF_STATE[state], reason, tuple(causes), self._hold_position_m)

    def _latch(self, state: SafetyState, reason: str) -> None:
        if self._latched is not SafetyState.LAND_NOW:
            self._latched, self._latched_reason = state, reason
