"""Onboard state estimation: the drone's own position and velocity, and a track of each neighbour.

Both are Kalman filters over the state [position (3), velocity (3)], world ENU, SI units, with a
constant-velocity model driven by white acceleration noise of spectral density q (m^2/s^3, the square of a
density in m/s^2/sqrt(Hz)); over an interval dt the process noise is the exact integral
q [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis, so one step of 2 dt equals two steps of dt. (For the
accelerometer, whose error is held over a tick as the tick's mean reading, the exact position term is
dt^3/4: the model is a little conservative there.)

`OwnStateEstimator` takes the accelerometer, rotated to world and with gravity removed, as the control
input, and fuses external pose fixes and the downward range. `NeighbourTracks` keeps one filter per peer,
fed by the peers' broadcast states and optionally by UWB ranges to them.

Late measurements are fused by re-filtering: each filter keeps a short history of what it did (input
changes and measurements, each with the state and covariance right after it). A measurement stamped
before the filter's time is inserted at its own time: the filter goes back to the state just before that
time and re-runs every later step with the inputs and measurements it had used. The result is exactly the
filter that would have seen every measurement on time, in time order, which a state-augmentation or
extrapolated-measurement method only approximates (an extrapolated measurement shares process noise with
the prediction, and the filter then counts that noise twice and claims too small a covariance). The cost is
a few filter steps per late fix, bounded by the history window. Predictions are lazy: `OwnStateEstimator.
predict` only moves the filter's time, and the state is predicted when a measurement or a reader needs it,
so a fix that arrives late but after every step already recorded (the common case: it was taken during the
tick just predicted) is an ordinary forward step, with nothing to re-run.

Every single-filter step is filterpy's: each filter is a filterpy `KalmanFilter` and is stepped with its
`predict` and `update` (filterpy is the project's filter library; its per-call bookkeeping is large next to
the arithmetic of a 6-state filter, which is why the lazy prediction above keeps it to one or two steps per
tick).

Neighbour tracks are fused one message at a time through those predict and update steps, or a tick's worth
at once (`update_many`, `update_ranges`), where the common case is one batched numpy step over all tracks
with the same equations; the result is the same.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from filterpy.kalman import KalmanFilter

from flightstack.profile import VehicleProfile, load_profile

# Assumption: acceleration a Crazyflie flying velocity setpoints reaches without warning (m/s^2/sqrt(Hz));
# over one 20 ms tick it adds 0.14 m/s of velocity uncertainty, over 0.1 s 2 cm of position uncertainty.
MANOEUVRE_ACCEL_DENSITY = 1.0

_STATE = 6
_EYE3 = np.eye(3)
_EYE6 = np.eye(_STATE)
_POSITION_ROWS = np.hstack([_EYE3, np.zeros((3, 3))])
_ALTITUDE_ROW = np.eye(1, _STATE, 2)
# Blocks of the constant-velocity matrices: F = I + dt _DRIFT; Q = q (dt^3/3 PP + dt^2/2 PV + dt VV).
_DRIFT = np.zeros((_STATE, _STATE))
_DRIFT[:3, 3:] = _EYE3
_Q_BLOCKS = np.stack([np.kron(block, _EYE3) for block in ([[1, 0], [0, 0]], [[0, 1], [1, 0]], [[0, 0], [0, 1]])])
_Q_BLOCKS_FLAT = _Q_BLOCKS.reshape(3, -1)
_Q_POWERS = np.array([3.0, 2.0, 1.0])
_Q_SCALE = np.array([1.0 / 3.0, 0.5, 1.0])
_B_POSITION = np.vstack([_EYE3, np.zeros((3, 3))])
_B_VELOCITY = np.vstack([np.zeros((3, 3)), _EYE3])


def process_noise(dt: float, accel_density: float) -> np.ndarray:
    """(6, 6) process noise of the constant-velocity model over dt for white acceleration noise of this
    density (m/s^2/sqrt(Hz)) on each axis."""
    coefficients = np.array([dt**3 / 3.0, dt**2 / 2.0, dt]) * accel_density**2
    return (coefficients @ _Q_BLOCKS_FLAT).reshape(_STATE, _STATE)


def _predict_batch(x: np.ndarray, P: np.ndarray, dt: np.ndarray, accel_density: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity prediction of M states x (M, 6), covariances P (M, 6, 6) over dt (M,) each."""
    F = _EYE6 + dt[:, None, None] * _DRIFT
    coefficients = (accel_density**2 * _Q_SCALE) * dt[:, None] ** _Q_POWERS  # [dt^3/3, dt^2/2, dt] q per row
    Q = (coefficients @ _Q_BLOCKS_FLAT).reshape(-1, _STATE, _STATE)
    x_pred = x.copy()
    x_pred[:, :3] += dt[:, None] * x[:, 3:]
    return x_pred, F @ P @ F.transpose(0, 2, 1) + Q


class _Input(NamedTuple):
    """What drives the model until the next input: a world-frame acceleration (3, 1) or none (constant
    velocity), and the density (m/s^2/sqrt(Hz)) of the acceleration the model does not know."""

    accel: np.ndarray | None
    density: float


class _Measurement(Protocol):
    def __call__(self, kf: KalmanFilter) -> bool:
        """Fuse into `kf` at its current time; False where the measurement was rejected."""
        ...


class _Event(NamedTuple):
    """One step of a filter's history at time t: an input change (measurement None) or a measurement."""

    t: float
    input: _Input | None
    measurement: _Measurement | None


class _Checkpoint(NamedTuple):
    x: np.ndarray
    P: np.ndarray
    input: _Input


class _RefilteredKalman:
    """A constant-velocity Kalman filter with its recent history, so that a measurement older than the
    filter's time is fused at its own time and the steps after it re-run (see the module docstring).

    `t` is the filter's time; the state in `kf` is predicted to it lazily, when read (`kf`) or when a
    measurement needs it, so `_kf_t`, the time of the state actually held, may lie before `t`. No step is
    ever recorded after `_kf_t`, and the input in effect since `_kf_t` is `_input`.
    """

    def __init__(self, x: np.ndarray | tuple[float, ...], P: np.ndarray, t: float, input_: _Input) -> None:
        self._kf = KalmanFilter(dim_x=_STATE, dim_z=3)
        self._kf.x = np.asarray(x, dtype=float).reshape(_STATE, 1)
        self._kf.P = np.asarray(P, dtype=float).reshape(_STATE, _STATE)
        self.t = self._kf_t = t
        self._input = input_
        self._base_t = t
        self._base = _Checkpoint(self._kf.x, self._kf.P, input_)
        self._times: list[float] = []
        self._events: list[_Event] = []
        self._after: list[_Checkpoint] = []

    @property
    def kf(self) -> KalmanFilter:
        """The state and covariance at the filter's time `t`."""
        self._step_to(self.t)
        return self._kf

    @property
    def earliest_s(self) -> float:
        """The oldest time a measurement can still be fused at."""
        return self._base_t

    def propagate(self, t_end: float) -> None:
        """Move the filter's time forward to t_end, predicting with the input in effect (nothing if t_end is
        not later); the prediction itself waits until the state is needed."""
        if t_end > self.t:
            self.t = t_end

    def _step_to(self, t: float) -> None:
        """Predict the held state from `_kf_t` to t with the input in effect (nothing if t is not later)."""
        dt = t - self._kf_t
        if dt <= 0.0:
            return
        F = _EYE6 + dt * _DRIFT
        Q = process_noise(dt, self._input.density)
        if self._input.accel is None:
            self._kf.predict(F=F, Q=Q)
        else:
            B = (0.5 * dt * dt) * _B_POSITION + dt * _B_VELOCITY
            self._kf.predict(u=self._input.accel, B=B, F=F, Q=Q)
        self._kf_t = t

    def set_input(self, input_: _Input) -> None:
        """From now on the model is driven by `input_`."""
        self._step_to(self.t)
        self._record(_Event(self.t, input_, None))

    def measure(self, t: float, measurement: _Measurement) -> bool:
        """Fuse `measurement` taken at time t: forward if no recorded step lies after t (a t before the
        filter's time but after every step is an ordinary forward step), else by re-filtering from t; a t
        before `earliest_s` is fused at `earliest_s`."""
        if t >= self._kf_t:
            self._step_to(t)
            self.t = max(self.t, t)
            return self._record(_Event(t, None, measurement))
        return self._refilter(_Event(max(t, self._base_t), None, measurement))

    def forget_before(self, t: float) -> None:
        """Drop the history up to time t; the last checkpoint at or before t becomes the base."""
        keep_from = bisect_right(self._times, t)
        if keep_from == 0:
            return
        self._base_t = self._times[keep_from - 1]
        self._base = self._after[keep_from - 1]
        del self._times[:keep_from], self._events[:keep_from], self._after[:keep_from]

    def adopt(self, t: float, x: np.ndarray, P: np.ndarray, measurement: _Measurement) -> None:
        """Take x (6, 1) and P as the result of fusing `measurement` at t, computed outside (batched).
        t must not be before the filter's time; re-filtering later re-runs `measurement` itself."""
        self._kf.x, self._kf.P, self.t, self._kf_t = x, P, t, t
        self._times.append(t)
        self._events.append(_Event(t, None, measurement))
        self._after.append(_Checkpoint(x, P, self._input))

    def rebase(self, t: float, x: np.ndarray, P: np.ndarray) -> None:
        """Take x (6, 1) and P as the state at t, computed outside (batched), and forget the history: the
        same as `adopt` followed by `forget_before(t)`, without building the step that would be dropped."""
        self._kf.x, self._kf.P, self.t, self._kf_t = x, P, t, t
        self._base_t, self._base = t, _Checkpoint(x, P, self._input)
        self._times.clear()
        self._events.clear()
        self._after.clear()

    def _record(self, event: _Event) -> bool:
        if event.measurement is None:
            assert event.input is not None  # an event without a measurement is an input change
            self._input = event.input
            accepted = True
        else:
            accepted = event.measurement(self._kf)
        self._times.append(event.t)
        self._events.append(event)
        self._after.append(_Checkpoint(self._kf.x, self._kf.P, self._input))
        return accepted

    def _refilter(self, late: _Event) -> bool:
        start = bisect_right(self._times, late.t)
        later = self._events[start:]
        if start:
            checkpoint, self._kf_t = self._after[start - 1], self._times[start - 1]
        else:
            checkpoint, self._kf_t = self._base, self._base_t
        del self._times[start:], self._events[start:], self._after[start:]
        self._kf.x, self._kf.P, self._input = checkpoint
        self._step_to(late.t)
        accepted = self._record(late)
        for event in later:
            self._step_to(event.t)
            self._record(event)
        return accepted


class _LinearFix:
    """z = H x + noise of covariance R, fused as it is (no gate)."""

    __slots__ = ("H", "R", "z")

    def __init__(self, z: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        self.z, self.H, self.R = z, H, R

    def __call__(self, kf: KalmanFilter) -> bool:
        kf.update(self.z, R=self.R, H=self.H)
        return True


def _scalar_update(kf: KalmanFilter, residual: float, H: np.ndarray, variance: float, gate_sigma: float) -> bool:
    """Fuse one scalar measurement with row H (1, 6) and this residual (measured minus predicted), unless
    the residual is more than gate_sigma standard deviations of its prediction."""
    PHt = kf.P @ H.T
    S = (H @ PHt)[0, 0] + variance
    if not residual * residual <= gate_sigma * gate_sigma * S:
        return False
    K = PHt / S
    I_KH = _EYE6 - K @ H
    kf.x = kf.x + K * residual
    kf.P = I_KH @ kf.P @ I_KH.T + variance * (K @ K.T)
    return True


class _Altitude:
    """Altitude above the floor from the downward range: z = range cos(tilt) + floor height."""

    __slots__ = ("altitude_m", "gate_sigma", "variance")

    def __init__(self, altitude_m: float, variance: float, gate_sigma: float) -> None:
        self.altitude_m, self.variance, self.gate_sigma = altitude_m, variance, gate_sigma

    def __call__(self, kf: KalmanFilter) -> bool:
        residual = self.altitude_m - float(kf.x[2, 0])
        return _scalar_update(kf, residual, _ALTITUDE_ROW, self.variance, self.gate_sigma)


class _RangeTo:
    """Distance from a known point to the tracked position, linearised at the track's prior (EKF)."""

    __slots__ = ("gate_sigma", "origin", "origin_covariance", "range_m", "variance")

    def __init__(
        self,
        range_m: float,
        origin: np.ndarray,
        origin_covariance: np.ndarray | None,
        variance: float,
        gate_sigma: float,
    ) -> None:
        self.range_m, self.origin, self.origin_covariance = range_m, origin, origin_covariance
        self.variance, self.gate_sigma = variance, gate_sigma

    def __call__(self, kf: KalmanFilter) -> bool:
        offset = kf.x[:3, 0] - self.origin
        predicted = float(np.linalg.norm(offset))
        if predicted < 1e-6:
            return False  # the direction, and so the linearisation, is undefined
        direction = offset / predicted
        H = np.zeros((1, _STATE))
        H[0, :3] = direction
        variance = self.variance
        if self.origin_covariance is not None:
            variance += float(direction @ self.origin_covariance @ direction)
        return _scalar_update(kf, self.range_m - predicted, H, variance, self.gate_sigma)


def _state_floats(message: PeerMessage) -> tuple[float, ...]:
    """A message's position and velocity as 6 Python floats, through numpy for anything but floats; a
    ValueError naming both shapes where they are not 3 numbers each."""
    try:
        z = np.array((*message.position, *message.velocity), dtype=float)
    except (TypeError, ValueError):
        z = None
    if z is None or z.shape != (_STATE,):
        shapes = f"{_shape_text(message.position)} and {_shape_text(message.velocity)}"
        raise ValueError(f"position and velocity must have shape (3,) each, got {shapes}")
    return tuple(z.tolist())


def _shape_text(value) -> str:
    try:
        return str(np.shape(value))
    except ValueError:
        return "a ragged sequence"


def _finite_vector(values: Sequence[float] | np.ndarray, name: str) -> np.ndarray | None:
    """(3,) float array, or None where any entry is not finite; ValueError on a wrong shape."""
    array = np.asarray(values, dtype=float)
    if array.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {array.shape}")
    return array if np.isfinite(array).all() else None


# ---------------------------------------------------------------------------------------------- own state


@dataclass(frozen=True)
class OwnStateConfig:
    """Noise and limits of the own-state filter; `from_profile` fills the sensor fields from a profile."""

    pose_sigma_m: float
    """1-sigma noise of one external pose fix, per axis (profile sensors.pose.sigma_position)."""
    range_down_sigma_m: float
    """1-sigma noise of the downward range (profile sensors.range_down.sigma)."""
    range_down_max_m: float
    """Ranges beyond this are not fused (profile sensors.range_down.max_range)."""
    accel_noise_density: float
    """White noise of the accelerometer, m/s^2/sqrt(Hz) (profile sensors.imu.accel_noise_density)."""
    accel_error_density: float = 0.05
    """m/s^2/sqrt(Hz) of world-frame acceleration error the accelerometer's white noise does not cover:
    attitude error in the rotation to world, bias, vibration. Assumption: a 0.3 deg tilt error (0.05 m/s^2)
    with a correlation time of about a second; without it the filter would trust a biased input for seconds."""
    manoeuvre_accel_density: float = MANOEUVRE_ACCEL_DENSITY
    """m/s^2/sqrt(Hz) of unknown acceleration for a predict without accelerometer input."""
    max_fix_delay_s: float = 0.25
    """History window: fixes older than this at arrival are dropped. Assumption: 25 times the cf21 pose
    latency, room for a radio link's delay."""
    range_down_gate_sigma: float = 5.0
    """A range whose altitude is further than this many sigma from the prediction is rejected (an object
    under the drone, a wrong return)."""
    range_down_min_tilt_cos: float = 0.7
    """Ranges taken at a tilt beyond about 45 deg are not fused: the beam no longer meets the floor below."""
    floor_height_m: float = 0.0
    """World z of the floor the downward range measures to."""
    initial_position_sigma_m: float = 0.3
    """1-sigma uncertainty of the position given to `reset` (a drone placed by hand on its pad)."""
    initial_velocity_sigma_m_s: float = 0.1
    """1-sigma uncertainty of the velocity given to `reset` (at rest on the ground)."""
    max_covariance_trace: float = 1.0
    """`diverged` above this trace of the covariance (m^2 + (m/s)^2; e.g. 0.58 m/s per velocity axis)."""

    @classmethod
    def from_profile(cls, profile: VehicleProfile) -> OwnStateConfig:
        sensors = profile.sensors
        return cls(
            pose_sigma_m=sensors.pose.sigma_position_m,
            range_down_sigma_m=sensors.range_down.sigma_m,
            range_down_max_m=sensors.range_down.max_range_m,
            accel_noise_density=sensors.imu.accel_noise_density,
        )

    @property
    def input_density(self) -> float:
        """Total density (m/s^2/sqrt(Hz)) of the error of the accelerometer input."""
        return math.hypot(self.accel_noise_density, self.accel_error_density)


@dataclass
class OwnStateCounters:
    fixes_fused: int = 0
    fixes_too_old: int = 0  # older than max_fix_delay_s at arrival
    fixes_rejected: int = 0  # not finite
    ranges_fused: int = 0
    ranges_rejected: int = 0  # out of reach, too tilted, not finite or outside the gate


class OwnStateEstimator:
    """The drone's own position and velocity, world ENU.

    Each control tick: `predict(dt, accel_world)` to the tick's time, then `update_pose` for every pose
    fix that has arrived and `update_range_down` for the downward range. The filter's time is the end of
    the last predict; callers pass `now_s`, their clock at that moment, with each fix, so that a fix
    stamped `now_s - d` is fused d seconds back in the filter's past (re-filtering, see the module
    docstring). The clocks need no common epoch, only a common rate.
    """

    def __init__(
        self,
        config: OwnStateConfig | None = None,
        position: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        velocity: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
    ) -> None:
        self.config = config if config is not None else OwnStateConfig.from_profile(load_profile())
        cfg = self.config
        self._pose_R = cfg.pose_sigma_m**2 * _EYE3
        self._range_variance = cfg.range_down_sigma_m**2
        self._no_input = _Input(None, cfg.manoeuvre_accel_density)
        self.counters = OwnStateCounters()
        self.reset(position, velocity)

    def reset(
        self, position: Sequence[float] | np.ndarray, velocity: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
    ) -> None:
        """Start again from this position and velocity with the configured initial uncertainty; the
        history and the last fix are forgotten."""
        cfg = self.config
        x = np.concatenate([np.asarray(position, dtype=float), np.asarray(velocity, dtype=float)])
        P = np.diag([cfg.initial_position_sigma_m**2] * 3 + [cfg.initial_velocity_sigma_m_s**2] * 3)
        self._filter = _RefilteredKalman(x, P, 0.0, self._no_input)
        self._last_fix_stamp_s = -math.inf

    def predict(self, dt: float, accel_world: Sequence[float] | np.ndarray | None = None) -> None:
        """Advance by dt seconds, driven by accel_world: the mean accelerometer reading over the interval,
        rotated to world ENU, with gravity removed (zero at rest), m/s^2. Without it (None, or not finite)
        the model is constant velocity with the manoeuvre noise."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        accel = None if accel_world is None else _finite_vector(accel_world, "accel_world")
        if accel is None:
            self._filter.set_input(self._no_input)
        else:
            self._filter.set_input(_Input(accel.reshape(3, 1), self.config.input_density))
        self._filter.propagate(self._filter.t + dt)
        self._filter.forget_before(self._filter.t - self.config.max_fix_delay_s)

    def update_pose(self, position: Sequence[float] | np.ndarray, stamp_s: float, now_s: float) -> bool:
        """Fuse an external position fix measured at stamp_s and handed over at now_s (both the caller's
        clock). A stamp after now_s counts as now; a fix older than `max_fix_delay_s` is dropped. Returns
        whether the fix was fused."""
        fix = _finite_vector(position, "position")
        if fix is None or not math.isfinite(stamp_s) or not math.isfinite(now_s):
            self.counters.fixes_rejected += 1
            return False
        stamp_s = min(stamp_s, now_s)
        delay = now_s - stamp_s
        if delay > self.config.max_fix_delay_s:
            self.counters.fixes_too_old += 1
            return False
        # A fix from before the last reset is fused at the reset, the oldest state there is.
        self._filter.measure(self._filter.t - delay, _LinearFix(fix.reshape(3, 1), _POSITION_ROWS, self._pose_R))
        self._last_fix_stamp_s = max(self._last_fix_stamp_s, stamp_s)
        self.counters.fixes_fused += 1
        return True

    def update_range_down(self, range_m: float, tilt_cos: float) -> bool:
        """Fuse the downward range as altitude, range_m * tilt_cos above the floor, at the filter's time.
        tilt_cos is the cosine of the angle between body z and world z. Returns whether it was fused."""
        cfg = self.config
        usable = (
            math.isfinite(range_m)
            and math.isfinite(tilt_cos)
            and 0.0 < range_m <= cfg.range_down_max_m
            and tilt_cos >= cfg.range_down_min_tilt_cos
        )
        altitude = _Altitude(
            cfg.floor_height_m + range_m * tilt_cos, self._range_variance * tilt_cos**2, cfg.range_down_gate_sigma
        )
        if usable and self._filter.measure(self._filter.t, altitude):
            self.counters.ranges_fused += 1
            return True
        self.counters.ranges_rejected += 1
        return False

    @property
    def state(self) -> np.ndarray:
        """(6,) [position, velocity], a copy."""
        return self._filter.kf.x[:, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """(6, 6) covariance of `state`, a copy."""
        return self._filter.kf.P.copy()

    @property
    def position(self) -> np.ndarray:
        return self._filter.kf.x[:3, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._filter.kf.x[3:, 0].copy()

    def diverged(self) -> bool:
        """True where the estimate is unusable: a non-finite state or covariance, a negative variance, or
        a covariance trace above `max_covariance_trace`."""
        x, P = self._filter.kf.x, self._filter.kf.P
        if not (np.isfinite(x).all() and np.isfinite(P).all()):
            return True
        variances = np.diag(P)
        return bool((variances < 0.0).any() or variances.sum() > self.config.max_covariance_trace)

    def pose_age_s(self, now_s: float) -> float:
        """Seconds since the stamp of the newest fused fix (inf before the first)."""
        return now_s - self._last_fix_stamp_s


# ---------------------------------------------------------------------------------------------- neighbours


@dataclass(frozen=True)
class NeighbourConfig:
    """Noise and timing of the neighbour tracks; `from_profile` fills the sensor fields from a profile."""

    position_sigma_m: float
    """1-sigma error of a peer's broadcast position, per axis; its own fix noise bounds it (profile
    sensors.pose.sigma_position)."""
    uwb_sigma_m: float
    """1-sigma noise of a UWB range (profile sensors.uwb.sigma)."""
    uwb_max_range_m: float
    """Ranges beyond this are not fused (profile sensors.uwb.max_range)."""
    velocity_sigma_m_s: float = 0.05
    """1-sigma error of a peer's broadcast velocity, per axis. Assumption: a filtered velocity estimate."""
    manoeuvre_accel_density: float = MANOEUVRE_ACCEL_DENSITY
    """m/s^2/sqrt(Hz) of a peer's unknown acceleration between its messages."""
    timeout_s: float = 0.5
    """A track whose newest message is older than this is stale and removed; a message older than this on
    arrival is dropped. Assumption: 25 lost messages at 50 Hz."""
    uwb_gate_sigma: float = 5.0
    """A range further than this many sigma from the prediction is rejected (non-line-of-sight)."""

    @classmethod
    def from_profile(cls, profile: VehicleProfile) -> NeighbourConfig:
        sensors = profile.sensors
        return cls(
            position_sigma_m=sensors.pose.sigma_position_m,
            uwb_sigma_m=sensors.uwb.sigma_m,
            uwb_max_range_m=sensors.uwb.max_range_m,
        )


@dataclass
class NeighbourCounters:
    fused: int = 0
    duplicates: int = 0  # same seq as the last fused message
    out_of_order: int = 0  # older seq or older stamp than the last fused message
    too_old: int = 0  # older than timeout_s on arrival
    rejected: int = 0  # not finite
    stale_removed: int = 0
    ranges_fused: int = 0
    ranges_rejected: int = 0  # no live track, out of reach, not finite, too old or outside the gate


class PeerMessage(NamedTuple):
    """What the tracks use of one peer's broadcast state (the peer link's schema carries more)."""

    peer_id: Hashable
    stamp_s: float
    seq: int
    position: Sequence[float] | np.ndarray  # (3,) world ENU, m
    velocity: Sequence[float] | np.ndarray  # (3,) world ENU, m/s


class NeighbourPrediction(NamedTuple):
    """Every live track predicted to one time, in the order the tracks were created."""

    ids: tuple[Hashable, ...]
    positions: np.ndarray  # (M, 3)
    velocities: np.ndarray  # (M, 3)
    covariances: np.ndarray  # (M, 6, 6)
    ages_s: np.ndarray  # (M,) time since the stamp of each track's newest message


class _Track:
    __slots__ = ("filter", "last_seq", "last_stamp_s")

    def __init__(self, filter_: _RefilteredKalman, seq: int, stamp_s: float) -> None:
        self.filter, self.last_seq, self.last_stamp_s = filter_, seq, stamp_s


class NeighbourTracks:
    """One constant-velocity Kalman filter per neighbour id, fed by the peers' messages.

    A track's filter holds its estimate at the time of the newest information it fused (a message stamp or
    a range); `predict_all` and `snapshot` predict every track from there to now in one batched step
    without changing the filters, so a message that arrives late is still fused at its own stamp. Stamps
    and now_s are on one clock: the caller converts a sender's stamp to it first (`DroneLoop` does, from
    the swarm's timebase, `flightstack.timesync`).

    `update` and `update_range` fuse one measurement through the filter's own predict and update;
    `update_many` and `update_ranges` give the same result for a whole tick's worth, with the common case
    (one new measurement per live track, newer than the track) fused in one batched numpy step.
    """

    def __init__(self, config: NeighbourConfig | None = None) -> None:
        self.config = config if config is not None else NeighbourConfig.from_profile(load_profile())
        cfg = self.config
        self._message_variances = np.array([cfg.position_sigma_m**2] * 3 + [cfg.velocity_sigma_m_s**2] * 3)
        self._message_R = np.diag(self._message_variances)
        self._input = _Input(None, cfg.manoeuvre_accel_density)
        self._uwb_variance = cfg.uwb_sigma_m**2
        self._tracks: dict[Hashable, _Track] = {}
        self.counters = NeighbourCounters()

    def __len__(self) -> int:
        return len(self._tracks)

    def __contains__(self, peer_id: Hashable) -> bool:
        return peer_id in self._tracks

    def update(
        self,
        peer_id: Hashable,
        stamp_s: float,
        seq: int,
        position: Sequence[float] | np.ndarray,
        velocity: Sequence[float] | np.ndarray,
        now_s: float,
    ) -> bool:
        """Fuse one peer message (its broadcast position and velocity at stamp_s) received at now_s.

        Dropped and counted: a duplicate (same seq as the last fused), an out-of-order message (older seq
        or older stamp than the last fused), one older than `timeout_s`, one with non-finite values. A
        stamp after now_s counts as now. A message for an unknown or stale id starts a new track (so a
        peer that restarts its sequence numbers is heard again once its old track has gone stale). Returns
        whether the message was fused.
        """
        admitted = self._admit(PeerMessage(peer_id, stamp_s, seq, position, velocity), now_s)
        if admitted is None:
            return False
        track, z, stamp_s = admitted
        if track is None:
            self._create(peer_id, z, stamp_s, seq)
        else:
            track.filter.measure(stamp_s, self._message_fix(z))
            self._fused(track, stamp_s, seq)
        return True

    def update_many(self, messages: Iterable[PeerMessage], now_s: float) -> int:
        """Fuse messages received by now_s, in arrival order, as `update` on each in turn would; returns
        how many were fused."""
        fused_before = self.counters.fused
        batch: list[tuple[_Track, tuple[float, ...], float, int]] = []
        later: list[PeerMessage] = []
        seen: set[Hashable] = set()
        for message in messages:
            if message.peer_id in seen:
                later.append(message)  # after this id's batched message, through `update`
                continue
            admitted = self._admit(message, now_s)
            if admitted is None:
                continue
            seen.add(message.peer_id)
            track, z, stamp_s = admitted
            if track is None:
                self._create(message.peer_id, z, stamp_s, message.seq)
            elif stamp_s >= track.filter.t:
                batch.append((track, z, stamp_s, message.seq))
            else:
                track.filter.measure(stamp_s, self._message_fix(z))
                self._fused(track, stamp_s, message.seq)
        if batch:
            self._fuse_messages(batch)
        for message in later:
            self.update(*message, now_s)
        return self.counters.fused - fused_before

    def update_range(
        self,
        peer_id: Hashable,
        range_m: float,
        own_position: Sequence[float] | np.ndarray,
        now_s: float,
        own_covariance: np.ndarray | None = None,
    ) -> bool:
        """Fuse a UWB range from own_position (world ENU) to this peer, measured at now_s, linearised at the
        track's prediction (EKF). own_covariance (3, 3), the own position's covariance, adds its share along
        the line of sight to the range noise. Returns whether it was fused."""
        track = self._tracks.get(peer_id)
        origin = _finite_vector(own_position, "own_position")
        if track is not None and origin is not None and self._range_usable(track, range_m, now_s):
            measurement = self._range_to(range_m, origin, own_covariance)
            if track.filter.measure(now_s, measurement):
                track.filter.forget_before(now_s - self.config.timeout_s)
                self.counters.ranges_fused += 1
                return True
        self.counters.ranges_rejected += 1
        return False

    def update_ranges(
        self,
        peer_ids: Sequence[Hashable],
        ranges_m: Sequence[float] | np.ndarray,
        own_position: Sequence[float] | np.ndarray,
        now_s: float,
        own_covariance: np.ndarray | None = None,
    ) -> np.ndarray:
        """`update_range` for several peers measured at now_s from one own position; (K,) bool, fused."""
        if len(peer_ids) != len(ranges_m):
            raise ValueError(f"{len(peer_ids)} peer ids but {len(ranges_m)} ranges")
        origin = _finite_vector(own_position, "own_position")
        fused = np.zeros(len(peer_ids), dtype=bool)
        batch: list[tuple[int, _Track, _RangeTo]] = []
        later: list[int] = []
        seen: set[Hashable] = set()
        for k, (peer_id, range_m) in enumerate(zip(peer_ids, ranges_m, strict=True)):
            track = self._tracks.get(peer_id)
            if peer_id in seen or (track is not None and now_s < track.filter.t):
                seen.add(peer_id)
                later.append(k)  # a second range to one peer, or one older than the track: one by one
            elif origin is not None and track is not None and self._range_usable(track, float(range_m), now_s):
                seen.add(peer_id)
                batch.append((k, track, self._range_to(float(range_m), origin, own_covariance)))
            else:
                self.counters.ranges_rejected += 1
        if batch:
            fused[[k for k, _, _ in batch]] = self._fuse_ranges([(t, m) for _, t, m in batch], now_s)
        for k in later:
            fused[k] = self.update_range(peer_ids[k], float(ranges_m[k]), own_position, now_s, own_covariance)
        return fused

    def predict_all(self, now_s: float) -> NeighbourPrediction:
        """Remove stale tracks, then predict every live track to now_s (batched; the filters keep their
        posteriors)."""
        tracks = self._live(now_s)
        if not tracks:
            empty = np.zeros((0, 3))
            return NeighbourPrediction((), empty, empty.copy(), np.zeros((0, _STATE, _STATE)), np.zeros(0))
        x, P, t = self._gather(tracks)
        x, P = _predict_batch(x, P, np.maximum(now_s - t, 0.0), self.config.manoeuvre_accel_density)
        ages = now_s - np.array([track.last_stamp_s for track in tracks])
        return NeighbourPrediction(tuple(self._tracks), x[:, :3], x[:, 3:], P, ages)

    def snapshot(self, now_s: float) -> tuple[tuple[Hashable, ...], np.ndarray, np.ndarray, np.ndarray]:
        """(ids, positions (M, 3), velocities (M, 3), ages_s (M,)) of the live tracks at now_s: `predict_all`
        without the covariances, which a control tick does not read (under half the cost)."""
        tracks = self._live(now_s)
        if not tracks:
            return (), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        filters = [track.filter for track in tracks]
        x = np.array([f.kf.x for f in filters])[:, :, 0]
        dt = np.maximum(now_s - np.array([f.t for f in filters]), 0.0)
        positions = x[:, :3] + dt[:, None] * x[:, 3:]  # the state part of `_predict_batch`, to the bit
        ages = now_s - np.array([track.last_stamp_s for track in tracks])
        return tuple(self._tracks), positions, x[:, 3:], ages

    def _live(self, now_s: float) -> list[_Track]:
        """The tracks heard within the timeout, after removing the others."""
        timeout = self.config.timeout_s
        for peer_id in [i for i, track in self._tracks.items() if now_s - track.last_stamp_s > timeout]:
            self._remove(peer_id)
        return list(self._tracks.values())

    def _admit(self, message: PeerMessage, now_s: float) -> tuple[_Track | None, tuple[float, ...], float] | None:
        """(track, [position, velocity] as 6 floats, stamp) for a message to fuse, track None where it starts
        a new one; None where it is dropped (counted). Removes the id's track if it has gone stale."""
        try:
            z = (*message.position, *message.velocity)
        except TypeError:
            z = ()
        if len(z) != _STATE or not all(type(value) is float for value in z):
            z = _state_floats(message)  # arrays or other numbers: checked and converted through numpy
        stamp_s = message.stamp_s
        if not (all(map(math.isfinite, z)) and math.isfinite(stamp_s) and math.isfinite(now_s)):
            self.counters.rejected += 1
            return None
        stamp_s = min(stamp_s, now_s)
        if now_s - stamp_s > self.config.timeout_s:
            self.counters.too_old += 1
            return None
        track = self._tracks.get(message.peer_id)
        if track is not None and now_s - track.last_stamp_s > self.config.timeout_s:
            self._remove(message.peer_id)
            return None, z, stamp_s
        if track is not None:
            if message.seq == track.last_seq:
                self.counters.duplicates += 1
                return None
            if message.seq < track.last_seq or stamp_s < track.last_stamp_s:
                self.counters.out_of_order += 1
                return None
        return track, z, stamp_s

    def _message_fix(self, z: tuple[float, ...]) -> _LinearFix:
        return _LinearFix(np.array(z).reshape(_STATE, 1), _EYE6, self._message_R)

    def _create(self, peer_id: Hashable, z: tuple[float, ...], stamp_s: float, seq: int) -> None:
        self._tracks[peer_id] = _Track(_RefilteredKalman(z, self._message_R, stamp_s, self._input), seq, stamp_s)
        self.counters.fused += 1

    def _fused(self, track: _Track, stamp_s: float, seq: int) -> None:
        # Later messages are newer than this one, so nothing before it is ever re-run.
        track.filter.forget_before(stamp_s)
        track.last_seq, track.last_stamp_s = seq, stamp_s
        self.counters.fused += 1

    def _fuse_messages(self, batch: list[tuple[_Track, tuple[float, ...], float, int]]) -> None:
        """Predict each track to its message's stamp and fuse the message, all at once (Joseph form, as
        `KalmanFilter.update`)."""
        tracks = [track for track, _, _, _ in batch]
        z = np.array([z for _, z, _, _ in batch])
        stamps = np.array([stamp for _, _, stamp, _ in batch])
        x, P, t = self._gather(tracks)
        x, P = _predict_batch(x, P, stamps - t, self.config.manoeuvre_accel_density)
        R = self._message_R
        gain = P @ np.linalg.inv(P + R)  # P S^-1
        x = x + (gain @ (z - x)[:, :, None])[:, :, 0]
        I_K = _EYE6 - gain
        # Joseph form; R is diagonal, so K R K^T is (K scaled by R's diagonal) K^T.
        P = I_K @ P @ I_K.transpose(0, 2, 1) + (gain * self._message_variances) @ gain.transpose(0, 2, 1)
        for i, (track, _, stamp, seq) in enumerate(batch):
            track.filter.rebase(stamp, x[i, :, None], P[i])  # later messages are newer: nothing is re-run
            track.last_seq, track.last_stamp_s = seq, stamp
        self.counters.fused += len(batch)

    def _range_usable(self, track: _Track, range_m: float, now_s: float) -> bool:
        return (
            math.isfinite(range_m)
            and 0.0 < range_m <= self.config.uwb_max_range_m
            and math.isfinite(now_s)
            and now_s - track.last_stamp_s <= self.config.timeout_s
            and now_s >= track.filter.earliest_s
        )

    def _range_to(self, range_m: float, origin: np.ndarray, own_covariance: np.ndarray | None) -> _RangeTo:
        cov = None if own_covariance is None else np.asarray(own_covariance, dtype=float).reshape(3, 3)
        return _RangeTo(range_m, origin, cov, self._uwb_variance, self.config.uwb_gate_sigma)

    def _fuse_ranges(self, batch: list[tuple[_Track, _RangeTo]], now_s: float) -> np.ndarray:
        """Predict each track to now_s and fuse its range (the batched `_RangeTo`); (K,) bool, fused."""
        tracks = [track for track, _ in batch]
        x, P, t = self._gather(tracks)
        x, P = _predict_batch(x, P, now_s - t, self.config.manoeuvre_accel_density)
        origin = np.stack([m.origin for _, m in batch])
        measured = np.array([m.range_m for _, m in batch])
        offset = x[:, :3] - origin
        predicted = np.linalg.norm(offset, axis=1)
        valid = predicted >= 1e-6
        H = np.zeros((len(batch), 1, _STATE))
        H[:, 0, :3] = offset / np.where(valid, predicted, 1.0)[:, None]
        variance = np.full(len(batch), self._uwb_variance)
        for i, (_, m) in enumerate(batch):
            if m.origin_covariance is not None:
                variance[i] += H[i, 0, :3] @ m.origin_covariance @ H[i, 0, :3]
        PHt = P @ H.transpose(0, 2, 1)
        S = (H @ PHt)[:, 0, 0] + variance
        residual = measured - predicted
        accepted = valid & (residual * residual <= self.config.uwb_gate_sigma**2 * S)
        gain = np.where(accepted[:, None, None], PHt / S[:, None, None], 0.0)
        x = x + gain[:, :, 0] * residual[:, None]
        I_KH = _EYE6 - gain @ H
        P = I_KH @ P @ I_KH.transpose(0, 2, 1) + variance[:, None, None] * (gain @ gain.transpose(0, 2, 1))
        for i, (track, measurement) in enumerate(batch):
            track.filter.adopt(now_s, x[i, :, None], P[i], measurement)
            if accepted[i]:
                track.filter.forget_before(now_s - self.config.timeout_s)
        self.counters.ranges_fused += int(accepted.sum())
        self.counters.ranges_rejected += int((~accepted).sum())
        return accepted

    @staticmethod
    def _gather(tracks: list[_Track]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 6) states, (M, 6, 6) covariances and (M,) times of these tracks' filters."""
        filters = [track.filter for track in tracks]
        states = [f.kf for f in filters]
        x = np.array([state.x for state in states])[:, :, 0]
        return x, np.array([state.P for state in states]), np.array([f.t for f in filters])

    def _remove(self, peer_id: Hashable) -> None:
        del self._tracks[peer_id]
        self.counters.stale_removed += 1
