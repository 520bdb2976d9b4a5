"""The simulated world the benchmarked loops fly in: a formation's ground truth, one drone's noisy sensors
as a vehicle link hands them over, and the neighbours' states as a peer link hands them over.

The inputs are built from the vehicle profile (sensor noise, pose-fix rate, latency and dropout), so that
the filters do the work they do in flight; what the profile does not hold (peer transport, rays) is an
assumption named below. Building the inputs is never part of a timed tick: a vehicle's telemetry and a
peer link's states are snapshots a real drone reads, not computed on its control thread.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from ..peer import PeerLink, PeerState
from ..profile import VehicleProfile
from ..vehicle import Setpoint, Telemetry
from .common import RATE_HZ

# Assumptions, not profile values: the profile has no peer-link or ray figures.
PEER_DELAY_S = (0.3e-3, 3.0e-3)  # transport delay of a simulated peer message, uniform
PEER_LOSS = 0.02  # share of simulated peer messages lost
PEER_VELOCITY_SIGMA_M_S = 0.05  # error of a peer's broadcast velocity, NeighbourConfig's assumption
POSE_LATENCY_JITTER = 0.5  # a fix's latency is the profile's times uniform(1 -/+ this)
RAY_MISS = 0.3  # share of rays that see nothing (+inf)
FORMATION_RADIUS_M = 0.8  # drones on a ring: every pair within the 2 m sensing radius


class Formation:
    """Ground truth of `count` drones on a ring of `FORMATION_RADIUS_M` that turns slowly while its centre
    flies a 1.5 m circle at 0.3 m/s, with a small altitude wave; world ENU, analytic derivatives."""

    def __init__(self, count: int) -> None:
        self.count = count
        self.slot_rad = 2.0 * np.pi * np.arange(count) / count
        self.centre_radius_m, self.centre_rate = 1.5, 0.3 / 1.5
        self.ring_rate = 0.25

    def state(self, t: float | np.ndarray, index: int | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration (..., 3) of drone(s) `index` at time(s) t (broadcast)."""
        if isinstance(t, float | int) and isinstance(index, int | np.integer):
            return self._state_of_one(float(t), int(index))
        t, index = np.broadcast_arrays(np.asarray(t, dtype=float), np.asarray(index))
        big, w = self.centre_radius_m, self.centre_rate
        r, v = FORMATION_RADIUS_M, self.ring_rate
        centre, ring, z_phase = w * t, v * t + self.slot_rad[index], 0.5 * t + self.slot_rad[index]
        cc, sc, cr, sr = np.cos(centre), np.sin(centre), np.cos(ring), np.sin(ring)
        pos = np.stack([big * cc + r * cr, big * sc + r * sr, 1.0 + 0.1 * np.sin(z_phase)], axis=-1)
        vel = np.stack([-big * w * sc - r * v * sr, big * w * cc + r * v * cr, 0.05 * np.cos(z_phase)], axis=-1)
        acc = np.stack(
            [-big * w * w * cc - r * v * v * cr, -big * w * w * sc - r * v * v * sr, -0.025 * np.sin(z_phase)], axis=-1
        )
        return pos, vel, acc

    def _state_of_one(self, t: float, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`state` of one drone at one time on Python floats: a bench vehicle's telemetry is read at every
        tick, and a real link's telemetry is a snapshot that costs next to nothing, not numpy's broadcasting
        over a handful of values (equal to the array path to the last bits of the trigonometry)."""
        big, w = self.centre_radius_m, self.centre_rate
        r, v = FORMATION_RADIUS_M, self.ring_rate
        slot = float(self.slot_rad[index])
        centre, ring, z_phase = w * t, v * t + slot, 0.5 * t + slot
        cc, sc, cr, sr = math.cos(centre), math.sin(centre), math.cos(ring), math.sin(ring)
        pos = np.array([big * cc + r * cr, big * sc + r * sr, 1.0 + 0.1 * math.sin(z_phase)])
        vel = np.array([-big * w * sc - r * v * sr, big * w * cc + r * v * cr, 0.05 * math.cos(z_phase)])
        acc = np.array(
            [-big * w * w * cc - r * v * v * cr, -big * w * w * sc - r * v * v * sr, -0.025 * math.sin(z_phase)]
        )
        return pos, vel, acc


class OwnSensors:
    """Noisy own-drone inputs from the formation's truth for drone `index`: the accelerometer (tick mean,
    world frame, gravity removed), pose fixes at the profile's rate with latency and dropout, the downward
    range and the yaw estimate."""

    def __init__(self, formation: Formation, index: int, profile: VehicleProfile, rng: np.random.Generator) -> None:
        self.formation, self.index, self.rng = formation, index, rng
        self.sensors = profile.sensors
        self._next_fix_s = -math.inf
        self._pending: list[tuple[float, float, np.ndarray]] = []  # (arrival, stamp, position)

    def accel(self, t: float, dt: float) -> np.ndarray:
        sigma = self.sensors.imu.accel_noise_density / math.sqrt(max(dt, 1e-3))
        return self.formation.state(t, self.index)[2] + self.rng.normal(0.0, sigma, 3)

    def fixes(self, t: float) -> list[tuple[np.ndarray, float]]:
        """Pose fixes (position, stamp) that have arrived by t, oldest first."""
        pose = self.sensors.pose
        period = 1.0 / pose.rate_hz
        if self._next_fix_s == -math.inf:
            self._next_fix_s = t
        while self._next_fix_s <= t:
            stamp = self._next_fix_s
            self._next_fix_s += period
            if self.rng.random() < pose.dropout_probability:
                continue
            latency = pose.latency_s * self.rng.uniform(1.0 - POSE_LATENCY_JITTER, 1.0 + POSE_LATENCY_JITTER)
            truth = self.formation.state(stamp, self.index)[0]
            self._pending.append((stamp + latency, stamp, truth + self.rng.normal(0.0, pose.sigma_position_m, 3)))
        arrived = sorted((p for p in self._pending if p[0] <= t), key=lambda p: p[0])
        self._pending = [p for p in self._pending if p[0] > t]
        return [(position, stamp) for _, stamp, position in arrived]

    def range_down(self, t: float) -> float:
        return float(self.formation.state(t, self.index)[0][2] + self.rng.normal(0.0, self.sensors.range_down.sigma_m))

    def yaw(self, t: float) -> float:
        return 0.2 * t + float(self.rng.normal(0.0, self.sensors.pose.sigma_yaw_rad))

    def rays(self, count: int) -> np.ndarray:
        ranges = self.rng.uniform(0.3, self.sensors.rays.max_range_m, count)
        return np.where(self.rng.random(count) < RAY_MISS, np.inf, ranges)


class BenchVehicle:
    """A `VehicleLink` whose telemetry is the formation's truth for drone `index` seen through `OwnSensors`
    (accelerometer, the newest pose fix with its latency and dropout, downward range, yaw, rays), stamped on
    `clock` (formation time is clock() - start_s); setpoints are counted and dropped, the formation flies
    its script. `hold()` takes the telemetry now and hands that same snapshot to every read until the next
    `hold()`: the compute rows build a tick's inputs before the timed tick, as a real link's telemetry is
    ready when the loop reads it."""

    def __init__(
        self,
        index: int,
        formation: Formation,
        profile: VehicleProfile,
        rays: int,
        clock: Callable[[], float] = time.monotonic,
        start_s: float = 0.0,
    ) -> None:
        self.drone_id = index
        self.formation, self.rays, self.clock, self.start_s = formation, rays, clock, start_s
        self.sensors = OwnSensors(formation, index, profile, np.random.default_rng(1000 + index))
        self._fix = (formation.state(0.0, index)[0], start_s)
        self._last_s = start_s
        self._held: Telemetry | None = None
        self.setpoints = 0

    async def connect(self, timeout_s: float = 10.0) -> None:
        return None

    async def arm(self) -> None:
        return None

    async def takeoff(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        return None

    async def send(self, setpoint: Setpoint) -> None:
        self.setpoints += 1

    async def land(self, timeout_s: float = 30.0) -> None:
        return None

    async def close(self) -> None:
        return None

    def hold(self) -> None:
        self._held = self._read()

    def telemetry(self) -> Telemetry:
        return self._held if self._held is not None else self._read()

    def _read(self) -> Telemetry:
        now = self.clock()
        t, dt = now - self.start_s, max(now - self._last_s, 1e-3)
        self._last_s = now
        fixes = self.sensors.fixes(t)
        if fixes:
            position, stamp = fixes[-1]
            self._fix = (position, self.start_s + stamp)
        return Telemetry(
            stamp_s=now,
            position_m=self._fix[0],
            position_stamp_s=self._fix[1],
            yaw_rad=self.sensors.yaw(t),
            accel_world_m_s2=self.sensors.accel(t, dt),
            range_down_m=self.sensors.range_down(t),
            rays_m=self.sensors.rays(self.rays),
            armed=True,
            in_air=True,
        )


class SteppedClock:
    """The loop's clock of the compute rows: simulated time, set by the bench before each tick (ticks run
    back to back, so the wall clock would not advance one period between them)."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s

    async def sleep_until(self, t_s: float, precise: bool = False) -> None:
        self.t_s = max(self.t_s, t_s)


class SimulatedPeers:
    """The peer link of the compute rows: the formation's other drones as a `PeerLink` hands them to
    `DroneLoop`. Each neighbour broadcasts its (noisy) estimate once per tick at its own phase; each message
    arrives after a random transport delay or is lost; the link keeps each peer's newest state and when it
    arrived, dropping one older than it holds, and every neighbour's liveliness token is present. `leader`
    broadcasts the leader's role. Arrivals are on `clock`, the loop's clock (as `PeerLink(clock=...)`). The
    drone's own states go out through `link`, a real started PeerLink.

    `deliver(t)` moves the simulated transport on to t before a tick, so that no message is made while the
    tick is timed."""

    def __init__(
        self,
        formation: Formation,
        ids: Sequence[int],
        profile: VehicleProfile,
        rng: np.random.Generator,
        link: PeerLink,
        clock: Callable[[], float],
        leader: int | None = None,
    ) -> None:
        self.formation, self.ids, self.rng, self.link, self.leader = formation, list(ids), rng, link, leader
        self.clock = clock
        self.sigma_m = profile.sensors.pose.sigma_position_m
        self.phase_s = rng.uniform(0.0, 1.0 / RATE_HZ, len(self.ids))
        self.estop_requested = False
        self._next_k = 1  # broadcast k is stamped (k - 1) / rate + phase: never before the clock's zero
        self._in_flight: list[tuple[float, PeerState]] = []  # (arrival, state)
        self._latest: dict[int, tuple[PeerState, float]] = {}
        self._alive = frozenset(self.ids)

    def deliver(self, t: float) -> None:
        """Every broadcast due by t sent, every message that arrived by t stored as its peer's newest."""
        period = 1.0 / RATE_HZ
        ids = np.asarray(self.ids)
        while (self._next_k - 1) * period <= t:
            stamps = (self._next_k - 1) * period + self.phase_s
            pos, vel, _ = self.formation.state(stamps, ids)
            pos = pos + self.rng.normal(0.0, self.sigma_m, pos.shape)
            vel = vel + self.rng.normal(0.0, PEER_VELOCITY_SIGMA_M_S, vel.shape)
            arrivals = stamps + self.rng.uniform(*PEER_DELAY_S, len(ids))
            pos, vel = pos.tolist(), vel.tolist()  # tuples of Python floats, as PeerState holds them
            for j in np.flatnonzero(self.rng.random(len(ids)) >= PEER_LOSS):
                peer = int(ids[j])
                role = "leader" if peer == self.leader else "follower"
                state = PeerState(peer, float(stamps[j]), self._next_k, tuple(pos[j]), tuple(vel[j]), role)
                self._in_flight.append((float(arrivals[j]), state))
            self._next_k += 1
        self._in_flight.sort(key=lambda item: item[0])
        count = next((i for i, (arrival, _) in enumerate(self._in_flight) if arrival > t), len(self._in_flight))
        arrived, self._in_flight = self._in_flight[:count], self._in_flight[count:]
        for arrival, state in arrived:
            held = self._latest.get(state.drone_id)
            if held is None or state.seq > held[0].seq:
                self._latest[state.drone_id] = (state, arrival)

    def fresh_peers(self, max_age_s: float, now_s: float | None = None) -> dict[int, PeerState]:
        now = self.clock() if now_s is None else now_s
        return {i: s for i, (s, t) in self._latest.items() if now - t <= max_age_s}

    def alive_peers(self) -> frozenset[int]:
        return self._alive

    def publish(self, state: PeerState) -> None:
        self.link.publish(state)

    def close(self) -> bool:
        return True  # the bench closes `link` itself
