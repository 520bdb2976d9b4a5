"""The onboard loop of one drone: a fixed-rate asyncio loop built from named parts.

One tick, in this order: read the vehicle's telemetry; own-state estimator (predict with the accelerometer,
fuse the pose fix and the downward range); neighbour tracks from the peer link's newest messages; the
leader's pilot (`WaypointGuidance`) when this drone leads, else the observation (this drone's own row of the
swarm as it knows it, `build_own_observation`, in the spec the policy was trained on) and the policy;
validation of the policy's output and the wall shield on its velocity (`shield.py`); the safety monitor; the
setpoint to the vehicle link; this drone's own `PeerState` to the swarm; one record to the flight log.

Leadership is decided on each drone from its own peer view with flightstack's rule (`leadership.py`): the
current leader is kept while it is heard; after `leader_timeout_s` of silence (its messages stop or its
liveliness token goes) the drone elects, from the largest connected group of the drones it knows (the
silent leader excluded), the one furthest along the mission's route. Every drone also follows the leader's
progress through the mission's waypoints (the same list is given to every drone) from the leader's broadcast
position, with the leader's own acceptance rule, so that followers know the leader's next waypoint (an
observation input); when the leader changes, every drone restarts that progress where the new leader stands
(`WaypointGuidance.resume`), and the new leader flies on from there. Claims in the peer messages reconcile
views that differ: a drone whose leader reports itself a follower while another drone claims to lead adopts
the claimant, and of two claimants the higher index steps down.

A NaN, out-of-range or failing policy output never reaches the vehicle: it sets `policy_ok` False for the
safety monitor, which answers with a position hold. A vehicle that reports itself disarmed (landed,
crashed, motors cut) ends the loop: it stops publishing and closes its links.

Scheduling: tick k is due at start_s + k / rate_hz on the swarm's timebase (absolute deadlines, so no drift),
shifted by the drone's tick phase (`LoopConfig.tick_phase_s`, for drones that share a computer);
each tick records its lateness (wake-up time minus deadline) and its compute time (wall clock, without the
waits inside the tick; the newest tick's split by stage is `last_tick`, a `TickStages`), and a tick that
falls a whole period behind skips to the next deadline in the future, counting the missed ones. The peer
link must stamp arrivals with the loop's clock (`PeerLink(clock=clock.now)`): a neighbour's age is measured
on this drone's clock, from the neighbour's stamp (on the timebase) converted to it (`DroneLoop.timebase`).
The wait for a deadline is precise (`Clock.sleep_until(t, precise=True)`: asyncio alone wakes up to a
millisecond late), and a runner may put the loop's thread at a real-time priority for the flight
(`realtime`, `OnboardConfig.realtime_priority`).

Aligned ticks (`LoopConfig.tick_grid`): tick deadlines lie on the grid k / rate_hz of the swarm's timebase
(the ground station's clock, `flightstack.timesync`), each waited for on the drone's own clock through the
drone's measured offset and drift, so every drone ticks at the same instants, to within its clock's bound,
without a message between them. A tick then publishes first: right after the own-state
estimator, the drone's state at the tick's time goes out (its role and health as the previous tick left
them), and the neighbours are read `read_offset_s` after the deadline, by when the other drones' states of
the same tick have arrived, or earlier, as soon as every live neighbour's state of this tick is in. A
neighbour's state is then a few milliseconds old when used, instead of half a period on average (up to a
whole one) with independent tick phases.

Before the first tick a runner calls `settle_heap()` once per process: the objects of start-up leave the
garbage collector's view, so that it never stalls a tick walking them.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import math
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol, cast

import numpy as np

from .action import ActionSpec, action_to_velocity
from .estimation import NeighbourTracks, OwnStateEstimator, PeerMessage
from .flightlog import FlightLog
from .guidance import GuidanceConfig, WaypointGuidance, route_progress
from .leadership import NO_LEADER, LeaderMonitor, elect_leader
from .observation import ObservationInputs, ObservationSpec, build_own_observation
from .peer import PeerLink, PeerMessageError, PeerState
from .safety import Command, SafetyDecision, SafetyMonitor, SafetyState
from .shield import shield_velocity
from .timesync import SHARED, Timebase
from .vehicle import HOVER, LAND, Clock, Setpoint, VehicleError, VehicleLanding, VehicleLink, WallClock

HEALTH_OF_STATE = {
    SafetyState.NOMINAL: "ok",
    SafetyState.HOLD: "degraded",
    SafetyState.STOP_HOLD: "degraded",
    SafetyState.HOVER: "degraded",
    SafetyState.LAND: "failsafe",
    SafetyState.LAND_NOW: "failsafe",
}
_EPS_S = 1e-9
PEER_POLL_S = 0.0002  # how often a wait for peers' states looks again


class Policy(Protocol):
    """Observations (M, size) -> actions (M, dims) in [-1, 1]; `OnnxPolicy` and the flocking baseline are."""

    def __call__(self, obs: np.ndarray, /) -> np.ndarray: ...


@dataclass(frozen=True)
class MissionConfig:
    """The leader's mission, the same for every drone of the swarm."""

    waypoints_m: tuple[tuple[float, float, float], ...]
    """World ENU waypoints the leader flies in order."""
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    leader_timeout_s: float = 0.5
    """Silence after which the leader counts as failed."""
    initial_leader: int = 0


@dataclass(frozen=True)
class LoopConfig:
    """What one drone is told before it flies."""

    drone_id: int
    swarm_size: int
    """Drones of the swarm; their ids are 0 .. swarm_size - 1."""
    rate_hz: float
    obs_spec: ObservationSpec
    action_spec: ActionSpec
    geofence_m: tuple[float, float, float, float]
    """(x_min, x_max, y_min, y_max) world ENU, the observation's boundary block."""
    altitude_hold_m: float | None = None
    """Planar policies fly at this altitude; None: the action's z commands the climb rate."""
    mission: MissionConfig | None = None
    """None: no leader, every drone flies the policy."""
    peer_timeout_s: float = 0.5
    """A peer whose newest message arrived longer ago than this is not counted as present."""
    peer_sync_timeout_s: float = 0.0
    """Lockstep only (> 0): a tick's own state goes out at the start of the next tick, and each tick waits
    up to this much wall time for the previous tick's state of every live peer, so that every drone sees
    exactly the previous tick's states and the flight does not depend on delivery timing. 0: publish at the
    end of the tick and use whatever has arrived (real time, real vehicles)."""
    takeoff_altitude_m: float | None = None
    """Take off to this altitude before the first tick; None: the vehicle is already flying."""
    action_tolerance: float = 1e-6
    """Actions beyond [-1 - tolerance, 1 + tolerance] count as out of range."""
    seed: int = 0
    """Seeds the random neighbour-slot arrangement (together with the drone id)."""
    tick_grid: bool = False
    """Aligned ticks (module docstring): deadlines at k / rate_hz of the timebase, own state published
    at the start of the tick, neighbours read `read_offset_s` later. False: deadlines from the run's start,
    own state published at the end of the tick. Not with lockstep (peer_sync_timeout_s > 0)."""
    tick_phase_s: float = 0.0
    """Where in the period this drone's ticks lie: each deadline is shifted this much later. Drones that
    share one computer (a SITL swarm on one host) spread their phases over the period, so that their ticks
    take turns on its CPUs instead of all waking at the same instant and waiting for each other; drones with
    a computer each leave it at 0. In [0, 1 / rate_hz)."""
    read_offset_s: float = 0.005
    """tick_grid only: how long after the deadline the neighbours are read at the latest (earlier once every
    live neighbour's state of the tick has arrived). Assumption: room for every drone's wake-up and
    estimator (small next to this offset; `flightstack bench` measures both on a given machine) and the
    loopback or radio transport."""

    def __post_init__(self) -> None:
        if not 0 <= self.drone_id < self.swarm_size:
            raise ValueError(f"drone_id must lie in 0..{self.swarm_size - 1}, got {self.drone_id}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {self.rate_hz!r}")
        if self.obs_spec.dims != self.action_spec.dims:
            raise ValueError(f"observation dims {self.obs_spec.dims} differ from action dims {self.action_spec.dims}")
        if self.mission is not None and not self.mission.waypoints_m:
            raise ValueError("a mission needs at least one waypoint")
        if not (math.isfinite(self.read_offset_s) and 0.0 <= self.read_offset_s < 1.0 / self.rate_hz):
            raise ValueError(f"read_offset_s must lie in [0, {1.0 / self.rate_hz}) s, got {self.read_offset_s!r}")
        if not (math.isfinite(self.tick_phase_s) and 0.0 <= self.tick_phase_s < 1.0 / self.rate_hz):
            raise ValueError(f"tick_phase_s must lie in [0, {1.0 / self.rate_hz}) s, got {self.tick_phase_s!r}")
        if self.tick_grid and self.peer_sync_timeout_s > 0:
            raise ValueError("tick_grid and lockstep (peer_sync_timeout_s > 0) exclude each other")


@dataclass
class LoopStats:
    """Per-tick timing of one loop (seconds): lateness on the loop's clock, compute on the wall clock; each
    tick's deadline and the time it ended, on the loop's clock (to place a tick against other timelines)."""

    drone_id: int
    lateness_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    """Each tick's CPU time on the loop's thread (`time.thread_time`): with `compute_s` it tells a costly tick
    from one that waited for a CPU or for the GIL."""
    deadline_s: list[float] = field(default_factory=list)
    ended_s: list[float] = field(default_factory=list)
    missed_ticks: int = 0
    sync_timeouts: int = 0
    stop_reason: str = ""

    @property
    def ticks(self) -> int:
        return len(self.compute_s)

    def summary(self) -> dict:
        """Tick count, missed ticks, the stop reason, and p50 / p99 / max of lateness and compute in ms."""

        def percentiles(values: list[float]) -> dict[str, float | None]:
            if not values:
                return {"p50_ms": None, "p99_ms": None, "max_ms": None}
            ms = np.asarray(values) * 1e3
            return {
                "p50_ms": float(np.percentile(ms, 50)),
                "p99_ms": float(np.percentile(ms, 99)),
                "max_ms": float(ms.max()),
            }

        return {
            "drone_id": self.drone_id,
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "sync_timeouts": self.sync_timeouts,
            "stop_reason": self.stop_reason,
            "lateness": percentiles(self.lateness_s),
            "compute": percentiles(self.compute_s),
            "cpu": percentiles(self.cpu_s),
        }

    @classmethod
    def merged(cls, stats: list[LoopStats]) -> LoopStats:
        """All loops' ticks together (drone_id -1)."""
        out = cls(-1)
        for s in stats:
            out.lateness_s += s.lateness_s
            out.compute_s += s.compute_s
            out.cpu_s += s.cpu_s
            out.deadline_s += s.deadline_s
            out.ended_s += s.ended_s
            out.missed_ticks += s.missed_ticks
            out.sync_timeouts += s.sync_timeouts
        return out


@dataclass(slots=True)
class TickStages:
    """Seconds one tick spent in each of its stages (wall clock, without the waits inside the tick); they add
    up to the tick's compute time. A benchmark reads them to time the tick that flies, stage by stage."""

    estimate_s: float
    """Own-state estimator: predict with the accelerometer, fuse the pose fix and the downward range."""
    neighbours_s: float
    """Neighbour tracks from the peer link's newest states and the leadership rule (aligned ticks: also the
    own state published before the wait)."""
    observe_s: float
    """The rays, the mission's progress and the observation (followers only)."""
    policy_s: float
    """The policy, its output's validation and the action mapping; the leader's waypoint guidance."""
    output_s: float
    """The safety monitor, the setpoint to the vehicle and the own state to the swarm."""

    @property
    def compute_s(self) -> float:
        return self.estimate_s + self.neighbours_s + self.observe_s + self.policy_s + self.output_s


def settle_heap() -> float:
    """Collect once, then freeze every surviving object out of the garbage collector (`gc.freeze()`); a
    runner calls it after start-up (imports, policy, links, filters) and before the first tick. Returns
    the seconds it took.

    Why: a full collection walks every tracked object, and an onboard process holds tens of thousands of
    them after start-up (onnxruntime, Zenoh, MAVSDK, numpy, the parts); walking them all can take a whole
    tick's period on a small computer, a tick lost whenever the collector picks one in flight, and the first
    young collection after start-up is as slow. Frozen objects are never walked again, so a collection has
    only the flight's own objects to walk; the collector stays on for what the flight allocates."""
    started = time.perf_counter()
    gc.collect()
    gc.freeze()
    return time.perf_counter() - started


REALTIME_PRIORITY_RANGE = (1, 98)
"""SCHED_FIFO priorities a loop may ask for: 99 is left to the kernel's own real-time threads and to
`flightstack.bench.hostprobe`'s probes, which must preempt whatever they measure."""


def check_realtime_priority(priority: int | None) -> None:
    """ValueError unless priority is None or an integer in REALTIME_PRIORITY_RANGE."""
    if priority is None:
        return
    low, high = REALTIME_PRIORITY_RANGE
    if isinstance(priority, bool) or not isinstance(priority, int) or not low <= priority <= high:
        raise ValueError(f"realtime_priority: must be an integer in [{low}, {high}] or null, got {priority!r}")


def realtime_refusal(priority: int) -> str | None:
    """Why this process may not run a thread at SCHED_FIFO `priority` (None: it may). Tried on a thread of its
    own, which ends right after, so the caller's own scheduling never changes."""
    check_realtime_priority(priority)
    answer: list[str | None] = []

    def attempt() -> None:
        with realtime(priority) as scheduling:
            answer.append(None if scheduling.startswith("SCHED_FIFO") else scheduling)

    thread = threading.Thread(target=attempt, name="realtime-probe")
    thread.start()
    thread.join()
    return answer[0] if answer else "the probe thread failed"


@contextlib.contextmanager
def realtime(priority: int | None) -> Iterator[str]:
    """Run the calling thread at SCHED_FIFO `priority` inside the block, then as before; yields what it runs
    at ("SCHED_FIFO 50", or "normal" with the reason when None was asked for or the system refuses).

    A control loop on a companion computer runs at a real-time priority so that it wakes when its deadline
    comes instead of when the normal scheduler gets to it; the gain matters most when many loops wake at
    once (aligned ticks), and `flightstack bench --realtime-priority N` measures it on a given machine.
    Only this thread changes: threads it starts inside the block inherit the policy, the Zenoh and MAVSDK
    threads opened before it keep theirs. A loop that sleeps between ticks takes the CPU only for its
    ticks, and Linux keeps a share of every second for normal tasks (/proc/sys/kernel/sched_rt_runtime_us)
    whatever the real-time ones do. Refusal (no CAP_SYS_NICE and no rtprio limit, or not Linux) is not an
    error: the loop flies at normal priority and says so."""
    check_realtime_priority(priority)
    if priority is None:
        yield "normal"
        return
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except AttributeError:
        yield "normal (no real-time scheduling on this system)"
        return
    except OSError as exc:
        yield f"normal (SCHED_FIFO {priority} refused: {exc.strerror or exc})"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        os.sched_setscheduler(0, *before)


async def await_tick_states(
    peers, clock, deadline_s: float, period_s: float, read_offset_s: float, stamp_deadline_s: float | None = None
) -> None:
    """Aligned ticks: wait until every live neighbour still publishing has sent its state of the tick at
    `deadline_s` (on `clock`; `stamp_deadline_s`: the same instant on the swarm's timebase, which the
    neighbours' stamps are on, default deadline_s), at most until `read_offset_s` after it (a neighbour
    silent for two periods is not awaited). `peers` has `awaited_peers` (PeerLink), `clock` has `now` and
    `sleep_until`. A PeerLink on the wall clock wakes the wait itself when the last awaited state arrives
    (`PeerLink.wait_tick_states`); other peers (a lockstep test's) are polled every PEER_POLL_S on `clock`."""
    latest_s = deadline_s + read_offset_s
    stamp_s = deadline_s if stamp_deadline_s is None else stamp_deadline_s
    tick_s, silent_s = stamp_s - _EPS_S, stamp_s - 2.0 * period_s
    if isinstance(clock, WallClock) and hasattr(peers, "wait_tick_states"):
        await peers.wait_tick_states(tick_s, silent_s, latest_s)
        return
    while peers.awaited_peers(tick_s, silent_s):
        now = clock.now()
        if now >= latest_s:
            return
        await clock.sleep_until(min(latest_s, now + PEER_POLL_S))


class DroneLoop:
    """One drone's loop, composed of its parts (see the module docstring)."""

    def __init__(
        self,
        config: LoopConfig,
        *,
        vehicle: VehicleLink,
        peers: PeerLink,
        policy: Policy,
        safety: SafetyMonitor,
        clock: Clock,
        estimator: OwnStateEstimator | None = None,
        tracks: NeighbourTracks | None = None,
        log: FlightLog | None = None,
        timebase: Timebase = SHARED,
    ) -> None:
        """timebase: the swarm's timebase against `clock` (`flightstack.timesync`): the peer states' stamps,
        the start and the aligned ticks' grid are on it; SHARED where the clock is the timebase itself."""
        self.config = config
        self.timebase = timebase
        self.vehicle = vehicle
        self.peers = peers
        self.policy = policy
        self.safety = safety
        self.clock = clock
        self.estimator = estimator if estimator is not None else OwnStateEstimator()
        self.tracks = tracks if tracks is not None else NeighbourTracks()
        self.log = log
        self.drone_id = config.drone_id
        self.period_s = 1.0 / config.rate_hz
        self.stats = LoopStats(config.drone_id)
        self.rng = np.random.default_rng([config.seed, config.drone_id])
        n = config.swarm_size
        self._ray_angles = 2.0 * np.pi * np.arange(config.obs_spec.rays) / max(config.obs_spec.rays, 1)
        self._sensed_counts = np.zeros((1, n, 3), dtype=np.int64)
        self._geofence = np.array([config.geofence_m], dtype=float)
        self._last_seq: dict[int, int] = {}
        self._last_fix_stamp_s = -math.inf
        self._last_now_s: float | None = None
        self._estimator_started = False
        self._seq = 0
        self._pending: PeerState | None = None
        self._tick = 0
        self._stop_reason: str | None = None
        self._hold_reason: str | None = None
        self._hold_at: np.ndarray | None = None
        self.members = frozenset(range(config.swarm_size))
        """The drones that fly (`set_roster`): states from any other id are ignored."""
        self.running = False
        self.last_tick: TickStages | None = None
        """What the newest completed tick spent in each stage; None before the first."""
        mission = config.mission
        self.leader_id = NO_LEADER
        self._guidance: WaypointGuidance | None = None
        self._monitor: LeaderMonitor | None = None
        if mission is not None:
            self.leader_id = mission.initial_leader
            self._guidance = WaypointGuidance(np.array([mission.waypoints_m], dtype=float), mission.guidance)
            self._monitor = LeaderMonitor(mission.leader_timeout_s)
            self._monitor.observe(np.ones(1, dtype=bool), 0.0)

    # -- what others read --------------------------------------------------------------------------
    @property
    def is_leader(self) -> bool:
        return self.leader_id == self.drone_id

    @property
    def waypoints_reached(self) -> int:
        if self._guidance is None:
            return 0
        return int(min(self._guidance.index[0], self._guidance.waypoints_m.shape[1]))

    @property
    def mission_finished(self) -> bool:
        return bool(self._guidance is not None and self._guidance.finished[0])

    @property
    def sensed_neighbours(self) -> int:
        """Neighbours within the sensing radius at the newest observation (what the policy's slots take)."""
        return int(self._sensed_counts[0, self.drone_id, 1])

    @property
    def stop_reason(self) -> str | None:
        """Why the loop was asked to stop; None while it flies on."""
        return self._stop_reason

    def stop(self, reason: str = "stopped") -> None:
        """Ask the loop to end after the current tick (the first reason given is kept)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def hold(self, reason: str) -> None:
        """Hover where the drone is from the next tick on, until the loop ends (the safety monitor still
        overrides it: a landing it asks for is flown)."""
        if self._hold_reason is None:
            self._hold_reason = reason

    def set_roster(self, members, leader: int) -> None:
        """Before the flight: the drones that fly (a fleet's launch; the others never will) and the first
        leader among them."""
        members = frozenset(int(m) for m in members)
        n = self.config.swarm_size
        if self.drone_id not in members or leader not in members or not all(0 <= m < n for m in members):
            raise ValueError(f"a roster of drones in 0..{n - 1} that holds drone {self.drone_id} and leader "
                             f"{leader}, got {sorted(members)}")  # fmt: skip
        self.members = members
        if self.config.mission is not None:
            self.leader_id = leader

    # -- running -----------------------------------------------------------------------------------
    async def run(self, *, start_s: float | None = None, duration_s: float | None = None) -> LoopStats:
        """Connect, (take off,) tick until `stop()`, the vehicle goes down or duration_s has passed since
        start_s (on the timebase; default: now); then close the vehicle and peer links. Returns the timing
        statistics. Deadlines are kept on the timebase and each is waited for on the loop's clock."""
        clock, period, phase, timebase = self.clock, self.period_s, self.config.tick_phase_s, self.timebase
        self.running = True
        try:
            await self.vehicle.connect()
            await self.vehicle.arm()
            if self.config.takeoff_altitude_m is not None:
                await self.vehicle.takeoff(self.config.takeoff_altitude_m)
            start = timebase.to_reference(clock.now()) if start_s is None else start_s
            end = math.inf if duration_s is None else start + duration_s
            if self.config.tick_grid:  # grid points k / rate_hz of the timebase: every process computes the same floats
                rate = self.config.rate_hz
                first = math.ceil(start * rate - 1e-6)

                def deadline_of(k: int) -> float:
                    return (first + k) / rate + phase

            else:

                def deadline_of(k: int) -> float:
                    return start + phase + k * period

            k = 0
            while self._stop_reason is None:
                deadline = deadline_of(k)
                await clock.sleep_until(timebase.to_local(deadline), precise=True)
                if self._stop_reason is not None:
                    break
                if deadline >= end - _EPS_S:
                    self.stop("duration reached")
                    break
                woke = clock.now()
                behind = int((woke - timebase.to_local(deadline)) // period)
                if behind >= 1:  # whole periods lost: skip to the newest due deadline
                    self.stats.missed_ticks += behind
                    k += behind
                    deadline = deadline_of(k)
                local_deadline = timebase.to_local(deadline)
                await self.tick(local_deadline, woke - local_deadline)
                k += 1
        except VehicleError as exc:
            self.stop(f"vehicle error: {exc}")
        finally:
            self.running = False
            self.stats.stop_reason = self._stop_reason or "cancelled"
            if self.log is not None:
                self.log.write({"event": "stop", "t_s": clock.now(), "reason": self.stats.stop_reason})
                self.log.flush()
            await self.vehicle.close()
            self.peers.close()
        return self.stats

    async def tick(self, deadline_s: float, lateness_s: float = 0.0) -> None:
        """One tick due at deadline_s on the loop's clock (see the module docstring for the order of the
        parts); what each stage took is in `last_tick` afterwards."""
        cfg = self.config
        if self._pending is not None:  # lockstep: the last tick's state, computed while still flying
            self.peers.publish(self._pending)
            self._pending = None
        telemetry = self.vehicle.telemetry()
        if not telemetry.armed:
            self.stop("vehicle down: disarmed")
            return
        if cfg.peer_sync_timeout_s > 0:
            await self._sync_peers(deadline_s)
        started, cpu_started = time.perf_counter(), time.thread_time()
        now = self.clock.now()
        dt = self._estimate(telemetry, now)
        estimated = time.perf_counter()
        waited_s = cpu_waited_s = 0.0
        if cfg.tick_grid:  # publish first, then give the other drones' states of this tick time to arrive
            self._publish(now, self.estimator.position, self.estimator.velocity, self.safety.state)
            waiting, cpu_waiting = time.perf_counter(), time.thread_time()
            await await_tick_states(self.peers, self.clock, deadline_s, self.period_s, cfg.read_offset_s,
                                    self.timebase.to_reference(deadline_s))  # fmt: skip
            waited_s = time.perf_counter() - waiting
            cpu_waited_s = time.thread_time() - cpu_waiting
        positions, velocities, present, heard, claims = self._neighbours(now)
        self._lead(now, dt, positions, present, heard, claims)
        known = time.perf_counter()
        position, velocity = self.estimator.position, self.estimator.velocity
        yaw = float(telemetry.yaw_rad)
        rays = self._rays(telemetry)
        # A position that is not finite flies nothing position-based: the monitor hovers on the estimator's cause.
        finite = bool(np.isfinite(position).all())
        follows = finite and not self.is_leader
        obs = action = None
        if follows:
            self._advance_mission(positions, present)
            obs = self._observe(positions, velocities, present, yaw, rays)
        observed = time.perf_counter()
        policy_error = ""
        candidate = None
        policy_ok = True
        if follows:
            assert obs is not None  # built above whenever the drone follows
            try:
                action = np.asarray(self.policy(obs[None]), dtype=np.float64)
            except Exception as exc:  # a failing policy is a safety cause, never a crash of the loop
                policy_error = repr(exc)
            policy_ok = action is not None and self._action_ok(action)
            if policy_ok and action is not None:
                velocity_sp = action_to_velocity(cfg.action_spec, action[0], yaw)
                velocity_sp = shield_velocity(velocity_sp[None], rays[None], self._ray_directions(yaw)[None])[0]
                candidate = Setpoint.velocity(velocity_sp, altitude_m=cfg.altitude_hold_m)
        elif finite:  # the leader flies its waypoints
            assert self._guidance is not None  # a drone leads only on a mission
            neighbours = np.where(present[:, None], positions, np.nan)
            neighbours = np.delete(neighbours, self.drone_id, axis=0)
            dirs = self._ray_directions(yaw)
            command, altitude = self._guidance.command(position[None], neighbours[None], rays[None], dirs[None])
            candidate = Setpoint.velocity(command[0], altitude_m=float(altitude[0]))
        decided = time.perf_counter()
        decision = self.safety.step(
            now,
            estimator_diverged=self.estimator.diverged(),
            pose_age_s=self.estimator.pose_age_s(now),
            peers_heard=int(present.sum()) - 1,
            # A leader flies its waypoints, not the policy: with nobody left to hear (a lone survivor), it
            # finishes the mission rather than holding where the policy would have had no neighbours.
            peers_expected=0 if self.is_leader else len(self.members) - 1,
            position=position,
            policy_ok=policy_ok,
            estop=self.peers.estop_requested,
        )
        if self._hold_reason is not None and finite:
            if self._hold_at is None:
                self._hold_at = position.copy()
                if self.log is not None:
                    self.log.write({"event": "hold", "t_s": now, "reason": self._hold_reason,
                                    "position_m": [round(float(v), 3) for v in position]})  # fmt: skip
            candidate = Setpoint.hold(self._hold_at)
        setpoint = self._command(decision, candidate)
        try:
            await self.vehicle.send(setpoint)
        except VehicleLanding as exc:
            self.stop(f"vehicle landing: {exc}")
        except VehicleError as exc:
            self.stop(f"vehicle refused the setpoint: {exc}")
            return
        if not cfg.tick_grid:
            self._publish(now, position, velocity, decision.state)
        ended = time.perf_counter()
        compute_s = ended - started - waited_s
        cpu_s = time.thread_time() - cpu_started - cpu_waited_s
        self.last_tick = TickStages(
            estimate_s=estimated - started,
            neighbours_s=known - estimated - waited_s,
            observe_s=observed - known,
            policy_s=decided - observed,
            output_s=ended - decided,
        )
        self.stats.lateness_s.append(lateness_s)
        self.stats.compute_s.append(compute_s)
        self.stats.cpu_s.append(cpu_s)
        self.stats.deadline_s.append(deadline_s)
        self.stats.ended_s.append(self.clock.now())
        if self.log is not None:
            self.log.write(
                {
                    "tick": self._tick,
                    "t_s": now,
                    "swarm_t_s": self.timebase.to_reference(now),
                    "deadline_s": deadline_s,
                    "lateness_s": lateness_s,
                    "compute_s": compute_s,
                    "cpu_s": cpu_s,
                    "stages_s": dataclasses.asdict(self.last_tick),
                    "position_m": position,
                    "velocity_m_s": velocity,
                    "yaw_rad": yaw,
                    "pose_age_s": self.estimator.pose_age_s(now),
                    "role": "leader" if self.is_leader else "follower",
                    "leader": self.leader_id,
                    "waypoint_index": self.waypoints_reached,
                    "peers": [int(i) for i in np.flatnonzero(present) if i != self.drone_id],
                    "observation": obs,
                    "action": action,
                    "policy_error": policy_error,
                    "setpoint": {
                        "kind": setpoint.kind.value,
                        "velocity_m_s": setpoint.velocity_m_s,
                        "altitude_m": setpoint.altitude_m,
                        "position_m": setpoint.position_m,
                    },
                    "safety": {
                        "state": decision.state.value,
                        "command": decision.command.value,
                        "reason": decision.reason,
                        "causes": [c.value for c in decision.causes],
                    },
                }
            )
        self._tick += 1

    # -- parts of a tick ---------------------------------------------------------------------------
    async def _sync_peers(self, now: float) -> None:
        """Lockstep: wait (bounded, wall time) for the previous tick's state of every live peer that is
        still publishing (its newest state is not older than the tick before)."""
        if self._tick == 0:
            return
        deadline = time.monotonic() + self.config.peer_sync_timeout_s
        previous = self.timebase.to_reference(now) - self.period_s - _EPS_S
        while True:
            latest = self.peers.peers()
            waiting = [
                i
                for i in self.peers.alive_peers()
                if i not in latest or previous - self.period_s <= latest[i][0].stamp_s < previous
            ]
            if not waiting:
                return
            if time.monotonic() > deadline:
                self.stats.sync_timeouts += 1
                return
            await asyncio.sleep(PEER_POLL_S)

    def _estimate(self, telemetry, now: float) -> float:
        """Own state to now from the telemetry; returns the time since the last tick."""
        estimator = self.estimator
        dt = 0.0 if self._last_now_s is None else max(now - self._last_now_s, 0.0)
        self._last_now_s = now
        fix = telemetry.position_m
        if not self._estimator_started:
            if fix is None or not np.isfinite(fix).all():
                return dt  # no fix yet: the pose age stays infinite and the monitor hovers
            estimator.reset(fix)
            self._estimator_started = True
        else:
            estimator.predict(dt, telemetry.accel_world_m_s2)
        if telemetry.position_m is not None and telemetry.position_stamp_s > self._last_fix_stamp_s:
            estimator.update_pose(telemetry.position_m, telemetry.position_stamp_s, now)
            self._last_fix_stamp_s = telemetry.position_stamp_s
        if telemetry.range_down_m is not None:
            estimator.update_range_down(telemetry.range_down_m, telemetry.tilt_cos)
        return dt

    def _neighbours(self, now: float):
        """Positions and velocities (N, 3) of the swarm as this drone knows it (own estimate in its own
        row), present (N,) bool, heard (N,) bool (a new message this tick) and the ids that claim to lead."""
        n = self.config.swarm_size
        fresh = self.peers.fresh_peers(self.config.peer_timeout_s, now)
        alive = self.peers.alive_peers()
        heard = np.zeros(n, dtype=bool)
        claims: list[int] = []
        messages = []
        for i, state in fresh.items():
            if i not in self.members or i not in alive or self._last_seq.get(i) == state.seq:
                continue
            self._last_seq[i] = state.seq
            heard[i] = True
            if state.role == "leader":
                claims.append(i)
            stamp_s = self.timebase.to_local(state.stamp_s)  # the sender's stamp, on this drone's clock
            messages.append(PeerMessage(i, stamp_s, state.seq, state.position_m, state.velocity_m_s))
        self.tracks.update_many(messages, now)
        ids, predicted_positions, predicted_velocities, _ = self.tracks.snapshot(now)
        positions = np.zeros((n, 3))
        velocities = np.zeros((n, 3))
        present = np.zeros(n, dtype=bool)
        for row, i in enumerate(cast("tuple[int, ...]", ids)):  # a swarm's tracks are keyed by drone id
            if i in fresh and i in alive:
                positions[i], velocities[i], present[i] = predicted_positions[row], predicted_velocities[row], True
        positions[self.drone_id] = self.estimator.position
        velocities[self.drone_id] = self.estimator.velocity
        present[self.drone_id] = True
        return positions, velocities, present, heard, sorted(claims)

    def _lead(self, now: float, dt: float, positions, present, heard, claims: list[int]) -> None:
        """Keep, reconcile or elect the leader from this drone's peer view (module docstring)."""
        if self._monitor is None:
            return
        me, leader = self.drone_id, self.leader_id
        if leader == me:
            if claims and claims[0] < me:
                self._set_leader(claims[0], now, "a lower id claims to lead", positions)
            return
        if claims and leader not in claims and (leader < 0 or heard[leader]):
            self._set_leader(claims[0], now, "claims to lead", positions)
            return
        lost = leader < 0 or bool(self._monitor.observe(np.array([heard[leader]]), dt)[0])
        if not lost:
            return
        voters = present.copy()
        if leader >= 0:
            voters[leader] = False
        distance = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
        adjacency = voters[:, None] & voters[None, :] & (distance <= self.config.obs_spec.sense_m)
        assert self._guidance is not None  # a monitor exists only on a mission
        progress = route_progress(self._guidance.waypoints_m, positions[None])
        new = int(elect_leader(adjacency[None], voters[None], np.array([NO_LEADER]), progress)[0])
        self._set_leader(new, now, f"leader {leader} silent for {self._monitor.timeout_s} s", positions)

    def _set_leader(self, new: int, now: float, why: str, positions: np.ndarray) -> None:
        """Name `new` the leader; a new one resumes the route from where it stands (`positions` (N, 3) as this
        drone knows them), and every drone's view of the route's progress restarts there with it."""
        if new != self.leader_id:
            if self.log is not None:
                self.log.write({"event": "leader", "t_s": now, "leader": new, "previous": self.leader_id, "why": why})
            if self._guidance is not None and new >= 0:
                self._guidance.resume(positions[new][None], np.ones(1, dtype=bool))
        self.leader_id = new
        assert self._monitor is not None  # leaders change only on a mission
        self._monitor.reset(np.ones(1, dtype=bool))

    def _advance_mission(self, positions: np.ndarray, present: np.ndarray) -> None:
        """Follow the leader's progress along the waypoints from its broadcast position (its own rule)."""
        leader = self.leader_id
        if self._guidance is not None and leader >= 0 and present[leader]:
            self._guidance.advance(positions[leader][None])

    def _ray_directions(self, yaw: float) -> np.ndarray:
        """(R, 3) the world directions of the horizontal rays at this heading."""
        angles = self._ray_angles + yaw
        return np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)

    def _rays(self, telemetry) -> np.ndarray:
        rays = self.config.obs_spec.rays
        if telemetry.rays_m is None:
            return np.full(rays, np.inf)
        values = np.asarray(telemetry.rays_m, dtype=float)
        if values.shape != (rays,):
            raise VehicleError(f"drone {self.drone_id}: {values.shape} rays, the observation expects ({rays},)")
        return np.where(np.isnan(values), np.inf, values)

    def _observe(self, positions, velocities, present, yaw: float, rays: np.ndarray) -> np.ndarray:
        """This drone's observation (spec.size,) from its view of the swarm (one group, its own row)."""
        cfg, me, n = self.config, self.drone_id, self.config.swarm_size
        distance = np.linalg.norm(positions - positions[me], axis=1)
        sensed = int(np.count_nonzero(present & (distance <= cfg.obs_spec.sense_m))) - 1
        counts = self._sensed_counts
        counts[0, me] = [counts[0, me, 1], sensed, max(counts[0, me, 2], sensed)]
        yaws = np.zeros((1, n))
        yaws[0, me] = yaw
        all_rays = np.zeros((1, n, cfg.obs_spec.rays))
        all_rays[0, me] = rays
        role = np.zeros((1, n), dtype=np.int64)
        if self.leader_id >= 0:
            role[0, self.leader_id] = 1
        inputs = ObservationInputs(
            pos_m=positions[None],
            vel_m_s=velocities[None],
            yaw_rad=yaws,
            alive=present[None],
            rays_m=all_rays,
            geofence_m=self._geofence,
            sensed_counts=counts,
            leader=np.array([self.leader_id]),
            leader_waypoint_m=self._guidance.targets() if self._guidance is not None else np.zeros((1, 3)),
            role=role,
        )
        return build_own_observation(cfg.obs_spec, inputs, me, self.rng)

    def _action_ok(self, action: np.ndarray) -> bool:
        dims = self.config.action_spec.dims
        limit = 1.0 + self.config.action_tolerance
        return action.shape == (1, dims) and bool(np.isfinite(action).all()) and bool(np.abs(action).max() <= limit)

    @staticmethod
    def _command(decision: SafetyDecision, candidate: Setpoint | None) -> Setpoint:
        """The setpoint the safety decision asks for; the candidate (policy or guidance) when nominal."""
        command = decision.command
        if command is Command.NONE and candidate is not None:
            return candidate
        if command is Command.LAND:
            return LAND
        if command in (Command.HOLD_POSITION, Command.STOP) and decision.hold_position_m is not None:
            return Setpoint.hold(decision.hold_position_m)
        return HOVER

    def _publish(self, now: float, position, velocity, safety_state: SafetyState) -> None:
        if not self._estimator_started:
            return  # no position of its own yet: nothing worth telling the swarm
        try:
            state = PeerState(
                self.drone_id,
                max(self.timebase.to_reference(now), 0.0),
                self._seq,
                tuple(np.asarray(position, dtype=float).tolist()),  # Python floats: PeerState's fast check
                tuple(np.asarray(velocity, dtype=float).tolist()),
                "leader" if self.is_leader else "follower",
                HEALTH_OF_STATE[safety_state],
            )
        except PeerMessageError:
            return  # a diverged estimate is not broadcast; peers see this drone go stale
        self._seq += 1
        if self.config.peer_sync_timeout_s > 0:
            self._pending = state
        else:
            self.peers.publish(state)


__all__ = [
    "HEALTH_OF_STATE",
    "REALTIME_PRIORITY_RANGE",
    "DroneLoop",
    "LoopConfig",
    "LoopStats",
    "MissionConfig",
    "Policy",
    "TickStages",
    "check_realtime_priority",
    "realtime",
    "settle_heap",
]
