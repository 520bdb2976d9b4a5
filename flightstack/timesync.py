"""Time across machines: every drone's clock against the swarm's timebase, measured and bounded.

Real drones fly on companion computers whose monotonic clocks share neither an epoch nor a rate with each
other or with the ground station. Whatever crosses a process with a time in it (a peer state's stamp, the
go's start, the aligned ticks' grid, a flight log that the ground station lines up with others) is on the
swarm's timebase: the ground station's monotonic clock. Each drone keeps its own clock for everything it
measures itself (telemetry, deadlines, arrival times, neighbour-state age), and converts at the edge
(`Timebase.to_reference`, `Timebase.to_local`).

The offset (and drift) of a drone's clock is measured with NTP's four-timestamp exchange over the drone's
existing Zenoh control session: the drone stamps t1 and sends a `TimeRequest` (a nonce) to the ground
station's queryable on `swarm/v1/<swarm>/time`; the ground station stamps its receipt t2 and its reply t3
(`TimeReply`); the drone stamps the reply's arrival t4. Causality alone bounds the offset of that moment to
[t3 - t4, t2 - t1], an interval as wide as the exchange's round trip minus the ground station's own time;
nothing is assumed about how the round trip splits. `ClockSync` fits offset and drift to the narrowest
recent intervals and reports the estimate's bound (`ClockEstimate.uncertainty_s`).

Why not Zenoh's own timestamps (`Sample.timestamp`, the hybrid logical clock, or 1.10's timestamp
stacks): they carry each sender's system real-time clock, which is neither the clock the loops fly by nor
one that a drone could correct, they measure no offset and no bound, and any sender chooses its own stamp.
A query and its reply on the control session already connect the drone to the ground station; over real
Zenoh on loopback one exchange costs one callback on each side and a round trip of a fraction of a
millisecond.

A stranger must not shift a drone's timebase. On the secured mesh the access rules let only the ground
station declare the time queryable and reply on its key (`flightstack.ground.keys.access_rules`). On any
mesh the estimator also refuses, and counts by reason: a round whose replies disagree with each other
(`conflict`: a second replier answering a query the ground station answers too), a reply to no query
of its own (`unknown_nonce`), a round trip slower than `MAX_ROUND_TRIP_S` (`slow`), and once locked, a
sample whose interval misses the estimate's prediction by more than the bound, the drift allowance and
`SLEW_MARGIN_S` (`inconsistent`). So a forger's answer can move a locked estimate by at most the margin,
and only by agreeing with what the ground station says.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Protocol

MAX_DRIFT = 500e-6
"""Drift (rate difference) of two clocks beyond which a fit is refused: crystal clocks stay within 100 ppm."""
MAX_ROUND_TRIP_S = 0.05
"""Exchanges slower than this say little about the offset and are refused."""
WINDOW = 64
"""Accepted samples the fit looks at (at the sync period of 0.5 s, the last half minute)."""
MIN_DRIFT_SPAN_S = 2.0
"""Drift is fitted only over samples spread this long; before, the fit is a constant offset."""
LOCK_SAMPLES = 5
"""Consistent samples before the estimate counts as locked (`ClockSync.locked`)."""
SLEW_MARGIN_S = 0.001
"""How far beyond its bound a locked estimate lets a new sample's interval lie (a reply delayed in both
directions by the same amount looks like an offset change; the fit absorbs that much)."""
NARROW_FACTOR = 2.0
"""The fit uses samples whose round trip is within this factor (plus 50 us) of the window's fastest."""


class Timebase(Protocol):
    """A conversion between a process's own clock and the swarm's timebase."""

    def to_reference(self, local_s: float) -> float: ...

    def to_local(self, reference_s: float) -> float: ...


class SharedTimebase:
    """The process's clock is the timebase itself: the ground station, one process flying every drone (the
    in-process simulator, lockstep), tests."""

    def to_reference(self, local_s: float) -> float:
        return local_s

    def to_local(self, reference_s: float) -> float:
        return reference_s


SHARED = SharedTimebase()


@dataclass(frozen=True)
class TimeSample:
    """One exchange: t1 and t4 on the drone's clock, t2 and t3 on the timebase."""

    t1: float
    t2: float
    t3: float
    t4: float

    @property
    def round_trip_s(self) -> float:
        return (self.t4 - self.t1) - (self.t3 - self.t2)

    @property
    def offset_s(self) -> float:
        """The interval's middle: timebase minus drone clock."""
        return ((self.t2 - self.t1) + (self.t3 - self.t4)) / 2.0

    @property
    def local_s(self) -> float:
        return (self.t1 + self.t4) / 2.0


@dataclass(frozen=True)
class ClockEstimate:
    """reference = local + offset_s + drift * (local - at_local_s) (drift: how much faster the timebase runs
    than this clock, -100e-6 for a clock 100 ppm fast); the error at at_local_s is within
    uncertainty_s, and grows by `MAX_DRIFT`'s share of the fit's drift error with time from there."""

    offset_s: float
    drift: float
    at_local_s: float
    uncertainty_s: float
    round_trip_s: float
    """The fastest exchange in the fit."""
    samples: int

    def to_reference(self, local_s: float) -> float:
        return local_s + self.offset_s + self.drift * (local_s - self.at_local_s)

    def to_local(self, reference_s: float) -> float:
        return (reference_s - self.offset_s + self.drift * self.at_local_s) / (1.0 + self.drift)

    def bound_s(self, local_s: float, drift_error: float) -> float:
        return self.uncertainty_s + drift_error * abs(local_s - self.at_local_s)

    def to_dict(self) -> dict[str, float | int]:
        return {
            "offset_s": self.offset_s,
            "drift_ppm": self.drift * 1e6,
            "uncertainty_ms": self.uncertainty_s * 1e3,
            "round_trip_ms": self.round_trip_s * 1e3,
            "samples": self.samples,
            "at_local_s": self.at_local_s,
        }


class ClockSync:
    """The drone side's estimate of its clock against the timebase, from `TimeSample`s (module docstring).

    Thread-safe: samples arrive on Zenoh's threads; readers get the newest `ClockEstimate` (an immutable
    object swapped whole). Until the first accepted sample the conversions raise RuntimeError: nothing that
    crosses a process may use a clock that was never measured."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._window: deque[TimeSample] = deque(maxlen=WINDOW)
        self._estimate: ClockEstimate | None = None
        self._drift_error = MAX_DRIFT
        self._refused: dict[str, int] = {}
        self.accepted = 0

    @property
    def estimate(self) -> ClockEstimate | None:
        return self._estimate

    @property
    def locked(self) -> bool:
        return self._estimate is not None and self._estimate.samples >= LOCK_SAMPLES

    def refused(self) -> dict[str, int]:
        with self._lock:
            return dict(self._refused)

    def refuse(self, reason: str) -> None:
        with self._lock:
            self._refused[reason] = self._refused.get(reason, 0) + 1

    def to_reference(self, local_s: float) -> float:
        return self._current().to_reference(local_s)

    def to_local(self, reference_s: float) -> float:
        return self._current().to_local(reference_s)

    def bound_s(self, local_s: float) -> float:
        """The estimate's error bound at local_s."""
        return self._current().bound_s(local_s, self._drift_error)

    def _current(self) -> ClockEstimate:
        estimate = self._estimate
        if estimate is None:
            raise RuntimeError("the clock has not been measured against the timebase yet")
        return estimate

    def add(self, sample: TimeSample) -> bool:
        """Fit one exchange in; False (and counted) when refused."""
        values = (sample.t1, sample.t2, sample.t3, sample.t4)
        if not all(math.isfinite(v) for v in values) or sample.t4 < sample.t1 or sample.t3 < sample.t2:
            self.refuse("malformed")
            return False
        if sample.round_trip_s > MAX_ROUND_TRIP_S:
            self.refuse("slow")
            return False
        with self._lock:
            estimate = self._estimate
            if estimate is not None and estimate.samples >= LOCK_SAMPLES:
                predicted = estimate.to_reference(sample.local_s) - sample.local_s
                allowed = estimate.bound_s(sample.local_s, self._drift_error) + sample.round_trip_s / 2.0
                if abs(sample.offset_s - predicted) > allowed + SLEW_MARGIN_S:
                    self._refused["inconsistent"] = self._refused.get("inconsistent", 0) + 1
                    return False
            self._window.append(sample)
            self._estimate, self._drift_error = _fit(list(self._window))
            self.accepted += 1
        return True


def _fit(window: list[TimeSample]) -> tuple[ClockEstimate, float]:
    """Offset and drift through the narrowest samples, weighted by 1 / round trip squared; the bound is half
    the fastest round trip plus the fit's worst miss of a used sample's middle."""
    fastest = min(s.round_trip_s for s in window)
    used = [s for s in window if s.round_trip_s <= NARROW_FACTOR * fastest + 50e-6]
    anchor = max(s.local_s for s in used)
    weights = [1.0 / max(s.round_trip_s, 1e-6) ** 2 for s in used]
    xs = [s.local_s - anchor for s in used]
    ys = [s.offset_s for s in used]
    total = sum(weights)
    mean_x = sum(w * x for w, x in zip(weights, xs, strict=True)) / total
    mean_y = sum(w * y for w, y in zip(weights, ys, strict=True)) / total
    sxx = sum(w * (x - mean_x) ** 2 for w, x in zip(weights, xs, strict=True))
    span = max(xs) - min(xs)
    drift, drift_error = 0.0, MAX_DRIFT
    if span >= MIN_DRIFT_SPAN_S and sxx > 0:
        slope = sum(w * (x - mean_x) * (y - mean_y) for w, x, y in zip(weights, xs, ys, strict=True)) / sxx
        if abs(slope) <= MAX_DRIFT:
            drift = slope
            # A slope through intervals half a round trip wide over this span is good to about that much.
            drift_error = min(MAX_DRIFT, 2.0 * fastest / span)
    offset = mean_y - drift * mean_x
    miss = max(abs(y - (offset + drift * x)) for x, y in zip(xs, ys, strict=True))
    estimate = ClockEstimate(offset, drift, anchor, fastest / 2.0 + miss, fastest, len(window))
    return estimate, drift_error


__all__ = [
    "LOCK_SAMPLES",
    "MAX_DRIFT",
    "MAX_ROUND_TRIP_S",
    "SHARED",
    "ClockEstimate",
    "ClockSync",
    "SharedTimebase",
    "TimeSample",
    "Timebase",
]
