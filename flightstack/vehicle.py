"""The vehicle link contract: what the onboard loop needs from a vehicle, whatever flies it.

One interface, several backends: the in-process simulator (`sim_bullet.sim_vehicles`, N loops and one
simulated world in one process, real time or lockstep) and MAVSDK talking MAVLink to PX4 or to the SITL
vehicles (`flightstack.mavsdk_link`). The loop never knows which one it drives.

Frames and units (docs/architecture.md, Frames and units): world ENU, SI units. A backend that speaks NED/FRD
converts at its own edge. Times are seconds on the clock the loop runs on (`Clock.now()`): the wall clock for
real vehicles and real-time simulation, the simulated clock in lockstep.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np


class VehicleError(RuntimeError):
    """A vehicle did not do what it was asked. The message names the vehicle and the command."""


class VehicleTimeout(VehicleError):
    """No answer (connection, health, ack, reaching altitude) within the allowed time."""


class VehicleLinkLost(VehicleTimeout):
    """No answer because the vehicle's link is silent (no telemetry either): the link is lost, not the
    command; a ground station can still reach the vehicle over its own link."""


class CommandDenied(VehicleError):
    """The vehicle answered and refused (pre-arm checks failed, mode change rejected, ...)."""


class VehicleLanding(VehicleError):
    """The vehicle is landing (or returning) on someone else's word: an operator's land or e-stop through the
    ground station's link, or a failsafe of the autopilot. The drone side does not take it back into offboard
    control; its flight ends with the vehicle's landing."""


class SetpointKind(Enum):
    VELOCITY = "velocity"  # track velocity_m_s (+ yaw rate); hold altitude_m when given
    POSITION = "position"  # go to and hold position_m
    HOVER = "hover"  # level, zero velocity, no position target (the position is not trusted)
    LAND = "land"  # descend in place and disarm on touchdown


@dataclass(frozen=True)
class Setpoint:
    """One tick's command. VELOCITY is the policy's; the others are the safety monitor's."""

    kind: SetpointKind
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # world ENU
    yaw_rate_rad_s: float = 0.0
    altitude_m: float | None = None  # VELOCITY: altitude to hold instead of tracking velocity z
    position_m: tuple[float, float, float] | None = None  # POSITION: world ENU target

    @classmethod
    def velocity(
        cls, velocity_m_s: np.ndarray, yaw_rate_rad_s: float = 0.0, altitude_m: float | None = None
    ) -> Setpoint:
        v = np.asarray(velocity_m_s, dtype=float).reshape(3)
        return cls(SetpointKind.VELOCITY, (float(v[0]), float(v[1]), float(v[2])), float(yaw_rate_rad_s),
                   None if altitude_m is None else float(altitude_m))  # fmt: skip

    @classmethod
    def hold(cls, position_m: np.ndarray | tuple[float, float, float]) -> Setpoint:
        p = np.asarray(position_m, dtype=float).reshape(3)
        return cls(SetpointKind.POSITION, position_m=(float(p[0]), float(p[1]), float(p[2])))


HOVER = Setpoint(SetpointKind.HOVER)
LAND = Setpoint(SetpointKind.LAND)


@dataclass(frozen=True)
class Telemetry:
    """The newest of what the vehicle measures, as the drone itself would know it (never ground truth).

    position_m / position_stamp_s: the newest external pose fix (motion capture, GPS, simulated pose) and
    the time it was taken (it arrives late: stamp < stamp_s). accel_world_m_s2: acceleration in world ENU
    with gravity removed (the estimator's input), None where the vehicle does not report it. rays_m: the
    horizontal range rays in the order of the vehicle's sensor (None when it has none).
    """

    stamp_s: float
    position_m: np.ndarray | None = None
    position_stamp_s: float = -np.inf
    velocity_m_s: np.ndarray | None = None
    yaw_rad: float = 0.0
    accel_world_m_s2: np.ndarray | None = None
    range_down_m: float | None = None
    tilt_cos: float = 1.0
    rays_m: np.ndarray | None = None
    armed: bool = False
    in_air: bool = False
    battery_fraction: float = 1.0
    extra: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class VehicleLink(Protocol):
    """One vehicle. Every coroutine raises VehicleTimeout or CommandDenied, never hangs without bound."""

    drone_id: int

    async def connect(self, timeout_s: float = 10.0) -> None:
        """Reach the vehicle and wait until it is healthy enough to arm."""

    async def arm(self) -> None: ...

    async def takeoff(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        """Take off and return once within a tolerance of altitude_m, ready for setpoints."""

    async def send(self, setpoint: Setpoint) -> None:
        """Offboard command for this tick; the first VELOCITY/POSITION enters offboard control."""

    def telemetry(self) -> Telemetry:
        """The newest telemetry; cheap, never blocks."""

    async def land(self, timeout_s: float = 30.0) -> None:
        """Land and return once on the ground and disarmed."""

    async def close(self) -> None:
        """Release the link; safe to call twice."""


class Clock(Protocol):
    """The loop's time source: the wall clock, or a simulated clock in lockstep."""

    def now(self) -> float: ...

    async def sleep_until(self, t_s: float, precise: bool = False) -> None:
        """Return at t_s (at once if it has passed). precise: a tick's deadline, where waking on time matters
        more than sharing the event loop during the last moments of the wait (`WallClock`)."""
        ...


PRECISE_WAIT_S = 0.002
"""How long before a precise deadline `WallClock` leaves asyncio for a blocking nanosecond sleep."""


async def sleep_until_monotonic(t_s: float, precise: bool = False) -> None:
    """Sleep until time.monotonic() reaches t_s; a t_s already passed still yields once to the event loop.

    asyncio waits in epoll, whose timeout is whole milliseconds rounded up, so an asyncio sleep wakes 0-1 ms
    after its time on top of the kernel's own wake-up, jitter that a 50 Hz loop would carry into every tick.
    precise: asyncio only until `PRECISE_WAIT_S` before t_s, then `time.sleep` for the rest (a nanosecond
    timer, so only the kernel's wake-up is left; it releases the GIL, so the peer link's threads go on, but
    this event loop waits with it for at most `PRECISE_WAIT_S`). How late each kind wakes on a given machine
    is what the onboard bench's jitter job measures (docs/benchmarks.md). For tick deadlines only: a short
    poll would block the event loop for all of it."""
    early = t_s - time.monotonic() - (PRECISE_WAIT_S if precise else 0.0)
    await asyncio.sleep(max(early, 0.0))
    if precise:
        rest = t_s - time.monotonic()
        if rest > 0:
            time.sleep(rest)


class WallClock:
    """time.monotonic and asyncio sleeps: real vehicles and real-time simulation.

    offset_s and drift_ppm are a test aid: the clock then reads offset_s + (1 + drift_ppm * 1e-6) *
    time.monotonic(), as a computer whose clock started elsewhere and runs at its own rate would, so that
    processes of one machine can be flown as if each had a clock of its own (`OnboardConfig.clock_offset_s`,
    `flightstack.timesync`)."""

    def __init__(self, offset_s: float = 0.0, drift_ppm: float = 0.0) -> None:
        self.offset_s, self.drift_ppm = float(offset_s), float(drift_ppm)
        self._rate = 1.0 + self.drift_ppm * 1e-6
        self._skewed = self.offset_s != 0.0 or self.drift_ppm != 0.0

    def now(self) -> float:
        if self._skewed:
            return self.offset_s + self._rate * time.monotonic()
        return time.monotonic()

    async def sleep_until(self, t_s: float, precise: bool = False) -> None:
        if self._skewed:
            t_s = (t_s - self.offset_s) / self._rate
        await sleep_until_monotonic(t_s, precise)


__all__ = [
    "HOVER",
    "LAND",
    "PRECISE_WAIT_S",
    "Clock",
    "CommandDenied",
    "Setpoint",
    "SetpointKind",
    "Telemetry",
    "VehicleError",
    "VehicleLink",
    "VehicleLinkLost",
    "VehicleTimeout",
    "WallClock",
    "sleep_until_monotonic",
]
