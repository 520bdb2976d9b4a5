"""`flightstack bench`: what one drone's control tick costs, how old its neighbours' states are when it uses
them, and how punctually fixed-rate loops wake, at 50 Hz (issue 5, item 8).

Every measurement uses the real onboard parts: the own-state filter and neighbour tracks, the observation
builder (`build_own_observation`, the drone's own row), the ONNX policy on one onnxruntime thread, real
Zenoh sessions.

- **compute**: one drone's tick (estimators + observation + policy, with the action mapping), back to back
  on a simulated 50 Hz clock, with 5 and 15 neighbours. Inputs are simulated and noisy, from the vehicle
  profile: accelerometer, pose fixes at the profile's rate with its latency (jittered) and dropout (the
  tick fuses the newest one that has arrived, as `DroneLoop` fuses the fix its vehicle's telemetry holds),
  the downward range, and one peer message per neighbour per tick (tuples of floats, as the peer link
  hands them over) with a transport delay and losses.
  Generating the inputs is not timed. A policy with fewer slots than neighbours observes the nearest.
- **scheduler floor**: six empty loops on the same scheduler, how punctually this machine wakes a process
  at all; the jitter below cannot be better than this.
- **swarm**: N drones, each with its own `PeerLink` (loopback peer mode, explicit endpoints on free ports
  chosen at run time, full mesh), each in its own 50 Hz loop with absolute deadlines, all in one process
  or spread over spawned processes (`run_swarm_processes`; one per drone as on real drones, where each
  process handles only its own drone's messages). Per tick: the wake-up lateness against the deadline (the
  jitter; a loop woken a whole period late skips to the newest due deadline and counts the skipped ones,
  as `DroneLoop` does, so a stall shows as one late tick plus missed deadlines), and for every neighbour
  the age of its newest state when the tick uses it: use time minus publish time, both `time.monotonic()`,
  one clock for every process of the machine. "Full" ticks are the project's `flightstack.loop.DroneLoop`
  (estimators, tracks, observation, policy, safety, publish) on a bench vehicle with simulated noisy
  telemetry; the ages are taken where the loop reads its fresh neighbours. "Link" ticks (`link_drone`)
  only publish the true state and read the neighbours' newest states: all the age depends on besides the
  CPU the ticks take, and light enough for 16 drones in one interpreter.
  Two schedules: "independent" (ticks evenly spread over the period, as drones without a common clock
  are; a state waits for its reader's next tick, on average half a period, so the age is bounded below by
  the phase difference whatever the transport does) and "aligned" (every drone ticks on one grid of the
  shared clock, publishes at the tick's start and uses its neighbours' states as soon as every live
  neighbour's state of the tick is in, at the latest `ALIGNED_USE_OFFSET_S` later:
  `LoopConfig(tick_grid=True)` for DroneLoops). Each spawned process freezes its start-up objects
  out of the garbage collector (`gc.freeze()`) and switches the collector off while its loops run.
  Every loop waits for its deadlines as `DroneLoop` does (`WallClock.sleep_until(..., precise=True)`);
  with `realtime_priority` (`--realtime-priority N`) the floor's and the swarms' loops run at SCHED_FIFO N,
  as `OnboardConfig.realtime_priority` runs a drone's loop, and each row says what its processes got.

- **host pauses** (`flightstack.hostprobe`, on unless `host_probe=False`): one real-time probe process
  per CPU runs through the whole bench and records when every CPU stood still (a virtual machine whose
  host deschedules it, a long non-preemptible kernel section; on the development VM the long ones fall
  on the 500 ms grid of the kernel's DAMON memory monitor, `machine.memory_monitor`). Each row then also
  gives its numbers over the samples no host pause overlapped (`outside_host_pauses`, with the share
  left out: a tick whose wake-up or compute, a state whose way from publish to use, a pause overlapped);
  each target row says whether it is met on all samples (`met`, what the targets are judged on) and
  outside the pauses. A late tick just after a pause
  (the loops catching up) stays in: the pause caused it, but it is the design's catching up that shows.
  `--plot` draws the samples over time with the pauses shaded (`plot_timelines`).

In one process, everything shares one interpreter and one GIL: the numbers include the other drones'
ticks and every Zenoh callback of the process. Spread over processes, every drone still shares this
machine's cores with the others and with whatever else runs: 16 drones on a machine with fewer cores
than drones measure the machine as much as the design (see the load and CPU pressure in `machine`).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import os
import platform
import queue
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from .action import action_to_velocity
from .estimation import (
    NeighbourConfig,
    NeighbourTracks,
    OwnStateConfig,
    OwnStateEstimator,
    PeerMessage,
)
from .hostprobe import PauseProbe, overlapping
from .loop import check_realtime_priority, realtime, settle_heap
from .observation import ObservationInputs, build_own_observation, update_sensed_counts
from .peer import PeerLink, PeerState, zenoh_config
from .policy_runtime import SHIPPED_POLICY, OnnxPolicy
from .ports import free_ports
from .profile import DEFAULT_PROFILE, VehicleProfile, load_profile
from .vehicle import Setpoint, Telemetry, WallClock, sleep_until_monotonic

RATE_HZ = 50.0
NEIGHBOUR_COUNTS = (5, 15)
JITTER_DRONES = 6
SCHEDULES = ("independent", "aligned")
TICKS = ("full", "link")
ALIGNED_USE_OFFSET_S = 0.012
"""Aligned schedule: how long after the common tick start a drone uses its neighbours' states at the latest
(it reads them as soon as every live neighbour's state of the tick is in, woken by the peer link). Sized
for the largest swarm measured: 16 drones exchange 240 messages a tick, and on the 2-CPU development VM
delivering them took 4-5 ms at the median and 7-7.5 ms at p99 (at 5 ms more than half the states were
used a tick old); 12 ms leaves room for that and the drones' estimators, inside the 20 ms period."""
DEFAULT_POLICY = SHIPPED_POLICY
QUICK_SECONDS = 1.0
FULL_SECONDS = 10.0
WARMUP_S = 0.5  # swarm runs: ticks before this are not recorded (routes, tracks and caches settle)
COMPUTE_WARMUP_TICKS = 50
LINK_WAIT_S = 10.0
PROCESS_START_TIMEOUT_S = 60.0  # swarm processes: spawn, imports, links and mesh, on a loaded machine
PROCESS_GO_MARGIN_S = 0.5  # from the parent's go to the common start: every process builds its loops
SWARM = "bench"

# Simulated inputs. Assumptions, not profile values: the profile has no peer-link or ray figures.
PEER_DELAY_S = (0.3e-3, 3.0e-3)  # transport delay of a simulated peer message, uniform
PEER_LOSS = 0.02  # share of simulated peer messages lost
PEER_VELOCITY_SIGMA_M_S = 0.05  # error of a peer's broadcast velocity, NeighbourConfig's assumption
POSE_LATENCY_JITTER = 0.5  # a fix's latency is the profile's times uniform(1 -/+ this)
RAY_MISS = 0.3  # share of rays that see nothing (+inf)
FORMATION_RADIUS_M = 0.8  # drones on a ring: every pair within the 2 m sensing radius
GEOFENCE_M = (-5.0, 5.0, -5.0, 5.0)

TARGETS_MS = {
    "compute_p99_15_neighbours": 1.0,
    "age_p99_16_drones": 10.0,
    "jitter_p99_6_loops": 2.0,
}


def percentiles_ms(samples_s: Sequence[float]) -> dict[str, float | int | None]:
    """count, p50, p99, max and mean of durations given in seconds, reported in milliseconds (None for no
    samples, so that the JSON stays JSON)."""
    values = np.asarray(samples_s, dtype=float) * 1e3
    if values.size == 0:
        return {"count": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "mean_ms": None}
    p50, p99 = np.percentile(values, [50, 99])
    return {
        "count": int(values.size),
        "p50_ms": round(float(p50), 4),
        "p99_ms": round(float(p99), 4),
        "max_ms": round(float(values.max()), 4),
        "mean_ms": round(float(values.mean()), 4),
    }


Pauses = Callable[[], np.ndarray]
"""The host pauses recorded so far, (n, 2) [start, end] rows on time.monotonic (`PauseProbe.pauses`)."""
Timelines = dict[str, np.ndarray]
"""Where a measurement leaves its samples for the plot: name -> (n, 2) rows [end, length] of each sample's
interval (a wake-up and its lateness, a use and the state's age), seconds on time.monotonic."""


def outside_pauses(values_s, starts_s, ends_s, pauses_s: np.ndarray) -> dict:
    """`percentiles_ms` of the samples whose interval [start, end] no host pause overlaps, and the share of
    samples left out."""
    hit = overlapping(pauses_s, starts_s, ends_s)
    stats = percentiles_ms(np.asarray(values_s, dtype=float)[~hit])
    stats["excluded_share"] = round(float(hit.mean()), 4) if hit.size else 0.0
    return stats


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
        """`state` of one drone at one time on Python floats: a bench vehicle's telemetry is read inside the
        loop's tick, and a real link's telemetry is a snapshot that costs microseconds, not the 30 us of
        numpy's broadcasting (equal to the array path to the last bits of the trigonometry)."""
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


@dataclass
class TickTimes:
    """Seconds spent in each part of one tick."""

    own_state: float
    tracks: float
    observation: float
    policy: float

    @property
    def estimators(self) -> float:
        return self.own_state + self.tracks

    @property
    def total(self) -> float:
        return self.own_state + self.tracks + self.observation + self.policy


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


class SimulatedPeers:
    """Peer messages from the formation's other drones as a peer link would deliver them: each neighbour
    broadcasts its (noisy) estimate once per tick at its own phase, each message arrives after a random
    transport delay or is lost, and a tick reads the newest state of each peer (`PeerLink` keeps one per
    peer and drops one older than it holds), as `DroneLoop` does."""

    def __init__(self, formation: Formation, ids: Sequence[int], profile: VehicleProfile, rng: np.random.Generator):
        self.formation, self.ids, self.rng = formation, list(ids), rng
        self.sigma_m = profile.sensors.pose.sigma_position_m
        self.phase_s = rng.uniform(0.0, 1.0 / RATE_HZ, len(self.ids))
        self._next_k = 0
        self._pending: list[tuple[float, PeerMessage]] = []
        self._read_seq: dict[int, int] = {}

    def arrived(self, t: float) -> list[PeerMessage]:
        """The newest state of each peer that has arrived by t since the last read, in arrival order."""
        period = 1.0 / RATE_HZ
        ids = np.asarray(self.ids)
        while self._next_k * period <= t:
            stamps = self._next_k * period + self.phase_s - period
            pos, vel, _ = self.formation.state(stamps, ids)
            pos = pos + self.rng.normal(0.0, self.sigma_m, pos.shape)
            vel = vel + self.rng.normal(0.0, PEER_VELOCITY_SIGMA_M_S, vel.shape)
            arrivals = stamps + self.rng.uniform(*PEER_DELAY_S, len(ids))
            pos, vel = pos.tolist(), vel.tolist()  # tuples of Python floats, as PeerState hands them over
            for j in np.flatnonzero(self.rng.random(len(ids)) >= PEER_LOSS):
                message = PeerMessage(int(ids[j]), float(stamps[j]), self._next_k, tuple(pos[j]), tuple(vel[j]))
                self._pending.append((float(arrivals[j]), message))
            self._next_k += 1
        self._pending.sort(key=lambda p: p[0])
        count = next((i for i, (arrival, _) in enumerate(self._pending) if arrival > t), len(self._pending))
        ready, self._pending = self._pending[:count], self._pending[count:]
        newest = {}
        for _, message in ready:
            if message.seq > self._read_seq.get(message.peer_id, -1):
                newest[message.peer_id] = message
                self._read_seq[message.peer_id] = message.seq
        return [message for _, message in ready if newest.get(message.peer_id) is message]


class DroneTick:
    """One drone's onboard parts composed as a drone composes them, and its tick: fuse own sensors, fuse
    neighbour messages and predict the tracks to now, build the drone's own observation (a group of one
    drone with its tracked neighbours), run the policy, map the action to a velocity setpoint."""

    def __init__(self, policy_path: str | Path, profile: VehicleProfile, start: np.ndarray, seed: int) -> None:
        self.policy = OnnxPolicy(policy_path)
        self.spec = self.policy.obs_spec
        self.own = OwnStateEstimator(OwnStateConfig.from_profile(profile), position=start)
        self.tracks = NeighbourTracks(NeighbourConfig.from_profile(profile))
        self.rng = np.random.default_rng(seed)
        self.sensed_counts = np.zeros((1, 1, 3), dtype=np.int64)
        self.setpoint = np.zeros(3)
        self.policy_s = 0.0
        self.neighbours_observed = 0
        self._last_fix_stamp_s = -math.inf

    def estimate(
        self, dt: float, accel: np.ndarray, fixes: list[tuple[np.ndarray, float]], range_m: float, now_s: float
    ) -> None:
        """As `DroneLoop` estimates from a vehicle's telemetry: predict, fuse the newest pose fix that has
        arrived (the one the telemetry holds) if it is new, then the downward range."""
        self.own.predict(dt, accel)
        if fixes and fixes[-1][1] > self._last_fix_stamp_s:
            position, self._last_fix_stamp_s = fixes[-1]
            self.own.update_pose(position, self._last_fix_stamp_s, now_s)
        self.own.update_range_down(range_m, 1.0)

    def decide(self, messages: list[PeerMessage], now_s: float, yaw: float, rays: np.ndarray) -> tuple[float, float]:
        """Fuse `messages`, observe, act; (seconds in the tracks, seconds in the observation); the policy's
        own time is `policy_s` afterwards."""
        started = time.perf_counter()
        self.tracks.update_many(messages, now_s)
        ids, positions, velocities, _ = self.tracks.snapshot(now_s)
        tracked = time.perf_counter()
        drones = 1 + len(ids)
        pos = np.concatenate([self.own.position[None], positions])[None]
        vel = np.concatenate([self.own.velocity[None], velocities])[None]
        alive = np.ones((1, drones), dtype=bool)
        # As DroneLoop and the training env count: every neighbour within the sensing radius, in 3-D.
        sensed = int(np.count_nonzero(np.linalg.norm(pos[0, 1:] - pos[0, 0], axis=1) <= self.spec.sense_m))
        current = np.array([[sensed]])
        self.sensed_counts = update_sensed_counts(self.sensed_counts, current)
        counts = np.zeros((1, drones, 3), dtype=np.int64)
        counts[:, :1] = self.sensed_counts
        yaws = np.zeros((1, drones))
        yaws[0, 0] = yaw
        all_rays = np.full((1, drones, self.spec.rays), np.inf)
        all_rays[0, 0] = rays
        inputs = ObservationInputs(
            pos_m=pos,
            vel_m_s=vel,
            yaw_rad=yaws,
            alive=alive,
            rays_m=all_rays,
            geofence_m=np.array([GEOFENCE_M]),
            sensed_counts=counts,
            leader=np.array([1 if drones > 1 else -1]),
            leader_waypoint_m=np.array([[2.0, 1.0, 1.0]]),
            role=np.zeros((1, drones), dtype=np.int64),
        )
        obs = build_own_observation(self.spec, inputs, 0, self.rng)[None]
        observed = time.perf_counter()
        action = self.policy(obs)
        self.setpoint = action_to_velocity(self.policy.action_spec, action[0], yaw)
        self.policy_s = time.perf_counter() - observed
        self.neighbours_observed = int(min(current[0, 0], self.spec.neighbour_slots))
        return tracked - started, observed - tracked


# --------------------------------------------------------------------------------------------- compute


def run_compute(
    policy_path: str | Path,
    neighbours: int,
    seconds: float,
    profile: VehicleProfile,
    seed: int = 0,
    pauses: Pauses | None = None,
) -> dict:
    """Ticks back to back on a simulated 50 Hz clock for `seconds` of wall time. Per tick and part: wall
    time (what the loop waits for); per tick also the thread's CPU time, which leaves out the time the
    process was preempted by others of the machine (not the time the machine itself stood still). With
    `pauses`, also the ticks no host pause overlapped."""
    formation = Formation(neighbours + 1)
    rng = np.random.default_rng(seed)
    drone = DroneTick(policy_path, profile, formation.state(0.0, 0)[0], seed)
    sensors = OwnSensors(formation, 0, profile, rng)
    peers = SimulatedPeers(formation, range(1, neighbours + 1), profile, rng)
    dt = 1.0 / RATE_HZ
    times: list[TickTimes] = []
    cpu: list[float] = []
    spans: list[tuple[float, float]] = []  # each recorded tick's start and end on time.monotonic
    observed: list[int] = []
    tick = 0
    wall_end = None
    while True:
        t = (tick + 1) * dt
        accel, fixes, range_m = sensors.accel(t, dt), sensors.fixes(t), sensors.range_down(t)
        messages, yaw, rays = peers.arrived(t), sensors.yaw(t), sensors.rays(drone.spec.rays)
        cpu_started, span_started = time.thread_time(), time.monotonic()
        started = time.perf_counter()
        drone.estimate(dt, accel, fixes, range_m, t)
        estimated = time.perf_counter()
        tracks_s, observation_s = drone.decide(messages, t, yaw, rays)
        cpu_s = time.thread_time() - cpu_started
        span = (span_started, time.monotonic())
        tick += 1
        if tick == COMPUTE_WARMUP_TICKS:
            wall_end = time.perf_counter() + seconds
        elif tick > COMPUTE_WARMUP_TICKS:
            times.append(TickTimes(estimated - started, tracks_s, observation_s, drone.policy_s))
            cpu.append(cpu_s)
            spans.append(span)
            observed.append(drone.neighbours_observed)
            if time.perf_counter() >= wall_end:
                break
    row = {
        "neighbours": neighbours,
        "policy_neighbour_slots": drone.spec.neighbour_slots,
        "neighbours_observed_median": int(np.median(observed)),
        "neighbours_tracked": len(drone.tracks),
        "ticks": len(times),
        "pose_fixes_fused": drone.own.counters.fixes_fused,
        "peer_messages_fused": drone.tracks.counters.fused,
        "tick": percentiles_ms([t.total for t in times]),
        "tick_cpu": percentiles_ms(cpu),
        "estimators": percentiles_ms([t.estimators for t in times]),
        "own_state": percentiles_ms([t.own_state for t in times]),
        "neighbour_tracks": percentiles_ms([t.tracks for t in times]),
        "observation": percentiles_ms([t.observation for t in times]),
        "policy": percentiles_ms([t.policy for t in times]),
    }
    if pauses is not None:
        starts, ends = zip(*spans, strict=True)
        row["outside_host_pauses"] = {"tick": outside_pauses([t.total for t in times], starts, ends, pauses())}
    return row


# ----------------------------------------------------------------------------------------------- swarm


def open_mesh(count: int) -> list[PeerLink]:
    """`count` started PeerLinks, drone i listening on its own free port and connecting to every earlier
    one (a full mesh, explicit endpoints, no multicast), returned once each sees every other alive."""
    ports = free_ports(count)
    endpoints = [f"tcp/127.0.0.1:{port}" for port in ports]
    links: list[PeerLink] = []
    try:
        for i in range(count):
            link = PeerLink(SWARM, i, zenoh_config([endpoints[i]], endpoints[:i], lease_ms=1000))
            link.start()
            links.append(link)
        deadline = time.monotonic() + LINK_WAIT_S
        while any(len(link.alive_peers()) < count - 1 for link in links):
            if time.monotonic() > deadline:
                seen = [len(link.alive_peers()) for link in links]
                raise TimeoutError(f"Zenoh mesh of {count} not complete after {LINK_WAIT_S} s (peers seen {seen})")
            time.sleep(0.01)
    except BaseException:
        close_mesh(links)
        raise
    return links


def close_mesh(links: list[PeerLink]) -> None:
    for link in reversed(links):
        link.close()


@dataclass
class LoopRecord:
    """What one drone's loop measured over the recorded window; per tick also its deadline and end, per
    neighbour-state use the state's publish time (time.monotonic), to place them against host pauses."""

    lateness_s: list[float] = field(default_factory=list)
    ages_s: list[float] = field(default_factory=list)
    transport_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    deadlines_s: list[float] = field(default_factory=list)
    tick_ends_s: list[float] = field(default_factory=list)
    sent_s: list[float] = field(default_factory=list)
    missed_deadlines: int = 0
    reused_states: int = 0  # uses of a neighbour state an earlier tick had already used
    last_used_seq: dict[int, int] = field(default_factory=dict)

    def use(self, peer_id: int, seq: int, age_s: float, transport_s: float, sent_s: float) -> bool:
        """Record one use of a neighbour's newest state (published at sent_s); True where no earlier tick
        had used it."""
        fresh = self.last_used_seq.get(peer_id) != seq
        self.last_used_seq[peer_id] = seq
        self.ages_s.append(age_s)
        self.sent_s.append(sent_s)
        if fresh:
            self.transport_s.append(transport_s)
        else:
            self.reused_states += 1
        return fresh


async def _next_tick(base_s: float, k: int, period_s: float) -> tuple[int, float, float, int]:
    """Sleep until tick k's deadline base_s + k period_s; (tick, its deadline, wake-up time, ticks skipped).
    A wake-up a whole period or more late skips to the newest due deadline, as `DroneLoop` does, so one
    stall makes one late tick (its lateness below a period) and a count of skipped ones, not a burst."""
    deadline = base_s + k * period_s
    await sleep_until_monotonic(deadline, precise=True)  # as DroneLoop waits for its deadlines
    woke = time.monotonic()
    skipped = int((woke - deadline) // period_s)
    if skipped:
        k += skipped
        deadline = base_s + k * period_s
    return k, deadline, woke, skipped


async def link_drone(
    index: int,
    link: PeerLink,
    formation: Formation,
    phase_s: float,
    use_offset_s: float,
    start_s: float,
    record_from_s: float,
    stop_s: float,
    timeout_s: float,
) -> LoopRecord:
    """A link-only loop: at each absolute deadline start + phase + k / rate, publish the drone's true
    state stamped with the publish time, (aligned schedule: wait use_offset_s,) then use every neighbour's
    newest state (read it from the link, as the tracks would be fed). No filters, observation or policy,
    which do not change the age and would not fit 16 drones into one interpreter."""
    from .loop import await_tick_states

    record = LoopRecord()
    clock = WallClock()
    period = 1.0 / RATE_HZ
    seq = k = 0
    while True:
        k, deadline, woke, skipped = await _next_tick(start_s + phase_s, k, period)
        if deadline > stop_s:
            return record
        recording = deadline >= record_from_s
        position, velocity, _ = formation.state(woke - start_s, index)
        link.publish(PeerState(index, time.monotonic(), seq, tuple(position.tolist()), tuple(velocity.tolist())))
        seq += 1
        published = time.monotonic()
        if use_offset_s > 0.0:  # as DroneLoop's aligned ticks: until this tick's states are in, at most the offset
            await await_tick_states(link, clock, deadline, period, use_offset_s)
        use_s = time.monotonic()
        for peer_id, (state, arrived_s) in link.peers().items():
            if recording and use_s - state.stamp_s <= timeout_s:
                record.use(peer_id, state.seq, use_s - state.stamp_s, arrived_s - state.stamp_s, state.stamp_s)
        if recording:
            ended = time.monotonic()
            record.lateness_s.append(woke - deadline)
            record.compute_s.append(published - woke + ended - use_s)
            record.deadlines_s.append(deadline)
            record.tick_ends_s.append(ended)
            record.missed_deadlines += skipped
        k += 1


class RecordingPeers:
    """A PeerLink as `DroneLoop` sees it, recording when each of this drone's states was published
    (`published`, shared by the drones of one process) and, each time the loop reads its fresh neighbours,
    which state of each neighbour it got (`uses`: peer id, seq, use time, arrival time). Ages are resolved
    afterwards (`resolve_uses`), so that drones in other processes can be joined in by their publish times
    (`time.monotonic()`, one clock for every process of the machine)."""

    def __init__(self, link: PeerLink, published: dict[tuple[int, int], float], record_from_s: float) -> None:
        self.link, self.published, self.record_from_s = link, published, record_from_s
        self.uses: list[tuple[int, int, float, float]] = []
        self.recorded_ticks = 0  # the loop reads its fresh neighbours once per tick

    def __getattr__(self, name: str):
        return getattr(self.link, name)

    def publish(self, state: PeerState) -> None:
        self.published[state.drone_id, state.seq] = time.monotonic()
        self.link.publish(state)

    def fresh_peers(self, max_age_s: float, now_s: float | None = None) -> dict[int, PeerState]:
        use_s = time.monotonic()
        now = use_s if now_s is None else now_s
        recording = use_s >= self.record_from_s
        self.recorded_ticks += recording
        fresh = {}
        for peer_id, (state, arrived_s) in self.link.peers().items():
            if now - arrived_s > max_age_s:
                continue
            fresh[peer_id] = state
            if recording:
                self.uses.append((peer_id, state.seq, use_s, arrived_s))
        return fresh


def resolve_uses(uses: list[tuple[int, int, float, float]], published: dict[tuple[int, int], float]) -> LoopRecord:
    """One reader's neighbour-state uses as ages (use minus publish time) and transport times (arrival minus
    publish time); a use whose publish time is unknown (published before the bench recorded) is left out."""
    record = LoopRecord()
    for peer_id, seq, use_s, arrived_s in uses:
        sent_s = published.get((peer_id, seq))
        if sent_s is not None:
            record.use(peer_id, seq, use_s - sent_s, arrived_s - sent_s, sent_s)
    return record


class BenchVehicle:
    """A `VehicleLink` whose telemetry is the formation's truth for drone `index` seen through
    `OwnSensors` (accelerometer, the newest pose fix with its latency and dropout, downward range, yaw,
    rays); setpoints are accepted and dropped, the formation flies its script."""

    def __init__(self, index: int, formation: Formation, profile: VehicleProfile, start_s: float, rays: int) -> None:
        self.drone_id = index
        self.formation, self.start_s, self.rays = formation, start_s, rays
        self.sensors = OwnSensors(formation, index, profile, np.random.default_rng(1000 + index))
        self._fix = (formation.state(0.0, index)[0], start_s)
        self._last_s = start_s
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

    def telemetry(self) -> Telemetry:
        now = time.monotonic()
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


def _bench_drone_loop(
    index: int,
    count: int,
    link: PeerLink,
    policy: OnnxPolicy,
    formation: Formation,
    profile: VehicleProfile,
    start_s: float,
    published: dict[tuple[int, int], float],
    record_from_s: float,
    aligned: bool,
):
    """`flightstack.loop.DroneLoop` for drone `index` with its own policy, estimators, safety monitor, bench
    vehicle and recording peer link, on the wall clock; aligned: on the clock's tick grid, neighbours read
    once the tick's states are in, at the latest `ALIGNED_USE_OFFSET_S` after the deadline. (loop, its
    RecordingPeers)."""
    from .loop import DroneLoop, LoopConfig
    from .safety import Geofence, SafetyConfig, SafetyMonitor

    config = LoopConfig(
        drone_id=index,
        swarm_size=count,
        rate_hz=RATE_HZ,
        obs_spec=policy.obs_spec,
        action_spec=policy.action_spec,
        geofence_m=GEOFENCE_M,
        altitude_hold_m=1.0,
        seed=index,
        tick_grid=aligned,
        read_offset_s=ALIGNED_USE_OFFSET_S,
    )
    peers = RecordingPeers(link, published, record_from_s)
    loop = DroneLoop(
        config,
        vehicle=BenchVehicle(index, formation, profile, start_s, policy.obs_spec.rays),
        peers=peers,
        policy=policy,
        safety=SafetyMonitor(SafetyConfig(geofence=Geofence(*GEOFENCE_M, z_max=3.0))),
        clock=WallClock(),
        estimator=OwnStateEstimator(OwnStateConfig.from_profile(profile)),
        tracks=NeighbourTracks(NeighbourConfig.from_profile(profile)),
    )
    return loop, peers


async def _run_drone_loops(loops: list, peers: list[RecordingPeers], starts: list[float], seconds: float) -> list[dict]:
    """Run the loops together; per loop its recorded lateness and compute (the ticks its peer link recorded,
    the last ones), missed deadlines (warm-up included) and raw neighbour-state uses."""
    stats = await asyncio.gather(
        *(loop.run(start_s=start, duration_s=WARMUP_S + seconds) for loop, start in zip(loops, starts, strict=True))
    )
    out = []
    for stat, peer in zip(stats, peers, strict=True):
        first = max(stat.ticks - peer.recorded_ticks, 0)
        out.append(
            {
                "lateness_s": stat.lateness_s[first:],
                "compute_s": stat.compute_s[first:],
                "deadline_s": stat.deadline_s[first:],
                "ended_s": stat.ended_s[first:],
                "missed_deadlines": stat.missed_ticks,
                "uses": peer.uses,
            }
        )
    return out


def _records(loops: list[dict], published: dict[tuple[int, int], float]) -> list[LoopRecord]:
    records = []
    for loop in loops:
        record = resolve_uses(loop["uses"], published)
        record.lateness_s, record.compute_s = loop["lateness_s"], loop["compute_s"]
        record.deadlines_s, record.tick_ends_s = loop["deadline_s"], loop["ended_s"]
        record.missed_deadlines = loop["missed_deadlines"]
        records.append(record)
    return records


def _drops(links: list[PeerLink]) -> dict[str, int]:
    drops: dict[str, int] = {}
    for link in links:
        for reason, count in link.drops().items():
            drops[reason] = drops.get(reason, 0) + count
    return drops


def _swarm_row(
    drones: int,
    schedule: str,
    tick: str,
    processes: int,
    seconds: float,
    records,
    drops,
    pauses: Pauses | None,
    timelines: Timelines | None,
) -> dict:
    if timelines is not None:
        name = f"{drones} {schedule} {tick} x{processes}"
        deadlines, lateness = _joined(records, "deadlines_s"), _joined(records, "lateness_s")
        sent, ages = _joined(records, "sent_s"), _joined(records, "ages_s")
        timelines[f"{name} jitter"] = np.stack([deadlines + lateness, lateness], axis=-1)
        timelines[f"{name} age"] = np.stack([sent + ages, ages], axis=-1)
    row = {
        "drones": drones,
        "schedule": schedule,
        "tick": tick,
        "processes": processes,
        "loop": "flightstack.loop.DroneLoop" if tick == "full" else "flightstack.bench.link_drone",
        "use_offset_ms": ALIGNED_USE_OFFSET_S * 1e3 if schedule == "aligned" else 0.0,
        "rate_hz": RATE_HZ,
        "seconds": seconds,
        "ticks": sum(len(r.lateness_s) for r in records),
        "missed_deadlines": sum(r.missed_deadlines for r in records),
        "neighbour_state_uses": sum(len(r.ages_s) for r in records),
        "reused_states": sum(r.reused_states for r in records),
        "link_drops": drops,
        "age": percentiles_ms([x for r in records for x in r.ages_s]),
        "transport": percentiles_ms([x for r in records for x in r.transport_s]),
        "jitter": percentiles_ms([x for r in records for x in r.lateness_s]),
        "tick_compute": percentiles_ms([x for r in records for x in r.compute_s]),
    }
    if pauses is not None:
        row["outside_host_pauses"] = _swarm_outside_pauses(records, pauses())
    return row


def _joined(records: list[LoopRecord], name: str) -> np.ndarray:
    """Every record's list `name`, one after the other."""
    return np.asarray([x for r in records for x in getattr(r, name)], dtype=float)


def _swarm_outside_pauses(records: list[LoopRecord], pauses_s: np.ndarray) -> dict:
    """Age (publish to use), jitter (deadline to wake-up) and tick compute (wake-up to end) over the samples
    no host pause overlapped."""
    ages, sent = _joined(records, "ages_s"), _joined(records, "sent_s")
    lateness, deadlines = _joined(records, "lateness_s"), _joined(records, "deadlines_s")
    woke, ends = deadlines + lateness, _joined(records, "tick_ends_s")
    return {
        "age": outside_pauses(ages, sent, sent + ages, pauses_s),
        "jitter": outside_pauses(lateness, deadlines, woke, pauses_s),
        "tick_compute": outside_pauses(_joined(records, "compute_s"), woke, ends, pauses_s),
    }


def run_swarm(
    policy_path: str | Path,
    drones: int,
    seconds: float,
    schedule: str,
    tick: str,
    profile: VehicleProfile,
    processes: int = 1,
    pauses: Pauses | None = None,
    timelines: Timelines | None = None,
    realtime_priority: int | None = None,
) -> dict:
    """`drones` drones with their own Zenoh PeerLink and 50 Hz loop, in one asyncio event loop (processes
    1) or spread over `processes` processes (`run_swarm_processes`). With `pauses`, the row also has the
    numbers over the samples no host pause overlapped; with `timelines`, the jitter and age samples go there.
    realtime_priority: the loops' thread runs at that SCHED_FIFO priority (`flightstack.loop.realtime`);
    the row's "scheduling" says what each process got.

    schedule: "independent" or "aligned" (module docstring). tick: "full", the project's `DroneLoop`
    (aligned: `LoopConfig.tick_grid`), or "link", this module's link-only loop (`link_drone`)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if tick not in TICKS:
        raise ValueError(f"tick must be one of {TICKS}, got {tick!r}")
    if processes > 1:
        return run_swarm_processes(
            policy_path,
            drones,
            seconds,
            schedule,
            tick,
            profile,
            processes,
            pauses=pauses,
            timelines=timelines,
            realtime_priority=realtime_priority,
        )
    formation = Formation(drones)
    period = 1.0 / RATE_HZ
    aligned = schedule == "aligned"
    phases = [0.0] * drones if aligned else [period * i / drones for i in range(drones)]
    use_offset = ALIGNED_USE_OFFSET_S if aligned else 0.0
    timeout_s = NeighbourConfig.from_profile(profile).timeout_s
    links = open_mesh(drones)
    try:
        start = time.monotonic() + 0.05
        record_from, stop = start + WARMUP_S, start + WARMUP_S + seconds

        async def fly_all() -> list[LoopRecord]:
            if tick == "link":
                return await asyncio.gather(
                    *(
                        link_drone(i, links[i], formation, phases[i], use_offset, start, record_from, stop, timeout_s)
                        for i in range(drones)
                    )
                )
            published: dict[tuple[int, int], float] = {}
            made = [
                _bench_drone_loop(
                    i, drones, link, OnnxPolicy(policy_path), formation, profile, start, published, record_from, aligned
                )
                for i, link in enumerate(links)
            ]
            loops = [loop for loop, _ in made]
            peers = [peer for _, peer in made]
            starts = [start + phase for phase in phases]
            settle_heap()  # as the runners do before the first tick (within the warm-up)
            return _records(await _run_drone_loops(loops, peers, starts, seconds), published)

        with realtime(realtime_priority) as scheduling:
            records = asyncio.run(fly_all())
        drops = _drops(links)
    finally:
        close_mesh(links)
    row = _swarm_row(drones, schedule, tick, 1, seconds, records, drops, pauses, timelines)
    row["scheduling"] = [scheduling]
    return row


def _swarm_process(
    group: int,
    drone_ids: list[int],
    count: int,
    endpoints: list[str],
    policy_path: str,
    profile: VehicleProfile,
    schedule: str,
    tick: str,
    seconds: float,
    gc_off: bool,
    realtime_priority: int | None,
    turns: list,
    go,
    start_value,
    messages,
) -> None:
    """One process of `run_swarm_processes`: its drones' PeerLinks (opened after the previous group's, so
    that every endpoint it connects to already listens), then, once the parent says go, their loops (full:
    DroneLoops, link: `link_drone`) in one event loop. Reports ("ready", group), then ("done", group,
    result) or ("error", group, text)."""
    links: list[PeerLink] = []
    try:
        policies = [OnnxPolicy(policy_path) for _ in drone_ids] if tick == "full" else []
        if group and not turns[group - 1].wait(PROCESS_START_TIMEOUT_S):
            raise TimeoutError(f"group {group - 1} did not open its links within {PROCESS_START_TIMEOUT_S} s")
        for i in drone_ids:
            links.append(PeerLink(SWARM, i, zenoh_config([endpoints[i]], endpoints[:i], lease_ms=1000)))
            links[-1].start()
        turns[group].set()
        deadline = time.monotonic() + PROCESS_START_TIMEOUT_S
        while any(len(link.alive_peers()) < count - 1 for link in links):
            if time.monotonic() > deadline:
                raise TimeoutError(f"mesh of {count} incomplete: peers seen {[len(x.alive_peers()) for x in links]}")
            time.sleep(0.01)
        messages.put(("ready", group))
        if not go.wait(PROCESS_START_TIMEOUT_S):
            raise TimeoutError("no go from the parent")
        start = start_value.value
        record_from, stop = start + WARMUP_S, start + WARMUP_S + seconds
        formation, published = Formation(count), {}
        aligned = schedule == "aligned"
        phases = [0.0 if aligned else i / (RATE_HZ * count) for i in drone_ids]
        timeout_s = NeighbourConfig.from_profile(profile).timeout_s
        offset = ALIGNED_USE_OFFSET_S if aligned else 0.0
        made = [
            _bench_drone_loop(i, count, link, policy, formation, profile, start, published, record_from, aligned)
            for i, link, policy in zip(drone_ids, links, policies, strict=False)  # no policies: link ticks
        ]

        async def fly() -> dict:
            if tick == "full":
                loops, peers = [m for m, _ in made], [p for _, p in made]
                starts = [start + phase for phase in phases]
                return {"loops": await _run_drone_loops(loops, peers, starts, seconds), "published": published}
            flights = (
                link_drone(i, link, formation, phase, offset, start, record_from, stop, timeout_s)
                for i, link, phase in zip(drone_ids, links, phases, strict=True)
            )
            return {"records": await asyncio.gather(*flights)}

        settle_heap()  # the start-up objects are never walked again, so a collection has little to walk
        if gc_off:
            gc.disable()
        try:
            with realtime(realtime_priority) as scheduling:
                result = asyncio.run(fly())
        finally:
            gc.enable()
        messages.put(("done", group, result | {"drops": _drops(links), "scheduling": scheduling}))
    except BaseException as exc:
        messages.put(("error", group, f"{type(exc).__name__}: {exc}"))
    finally:
        close_mesh(links)


def run_swarm_processes(
    policy_path: str | Path,
    drones: int,
    seconds: float,
    schedule: str,
    tick: str,
    profile: VehicleProfile,
    processes: int,
    gc_off: bool = True,
    pauses: Pauses | None = None,
    timelines: Timelines | None = None,
    realtime_priority: int | None = None,
) -> dict:
    """`drones` drones spread over `processes` spawned processes (one per drone when equal), each drone with
    its own Zenoh session on loopback (full mesh, explicit endpoints) and its own loop (tick "full": a
    DroneLoop, "link": `link_drone`), all ticking on the shared monotonic clock. Each process freezes the
    start-up objects out of the garbage collector and, gc_off, switches the collector off while its loops
    run (their allocations are short-lived and freed by reference counting). Ages join each use with its
    publisher's publish time, whichever process it ran in."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    groups = [[int(i) for i in chunk] for chunk in np.array_split(np.arange(drones), processes) if len(chunk)]
    endpoints = [f"tcp/127.0.0.1:{port}" for port in free_ports(drones)]
    turns = [ctx.Event() for _ in groups]
    go, start_value, messages = ctx.Event(), ctx.Value("d", 0.0), ctx.Queue()
    workers = [
        ctx.Process(
            target=_swarm_process,
            args=(g, ids, drones, endpoints, str(policy_path), profile, schedule, tick, seconds, gc_off)
            + (realtime_priority, turns, go, start_value, messages),
            name=f"bench-swarm-{g}",
            daemon=True,
        )
        for g, ids in enumerate(groups)
    ]
    for worker in workers:
        worker.start()
    try:

        def receive(kind: str, timeout_s: float) -> dict[int, object]:
            got: dict[int, object] = {}
            deadline = time.monotonic() + timeout_s
            while len(got) < len(groups):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{len(groups) - len(got)} swarm processes not {kind} within {timeout_s} s")
                try:
                    message = messages.get(timeout=min(left, 1.0))
                except queue.Empty:
                    if any(not w.is_alive() and w.exitcode not in (0, None) for w in workers):
                        raise RuntimeError("a swarm process died") from None
                    continue
                if message[0] == "error":
                    raise RuntimeError(f"swarm process {message[1]}: {message[2]}")
                got[message[1]] = message[2] if len(message) > 2 else None
            return got

        receive("ready", PROCESS_START_TIMEOUT_S * 2)
        start_value.value = time.monotonic() + PROCESS_GO_MARGIN_S
        go.set()
        results = receive("done", PROCESS_GO_MARGIN_S + WARMUP_S + seconds + PROCESS_START_TIMEOUT_S)
    finally:
        go.set()
        for worker in workers:
            worker.join(timeout=10.0)
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
                worker.join(timeout=5.0)
    if tick == "full":
        published: dict[tuple[int, int], float] = {}
        for result in results.values():
            published.update(result["published"])
        records = _records([loop for g in sorted(results) for loop in results[g]["loops"]], published)
    else:
        records = [record for g in sorted(results) for record in results[g]["records"]]
    drops: dict[str, int] = {}
    for result in results.values():
        for reason, count in result["drops"].items():
            drops[reason] = drops.get(reason, 0) + count
    row = _swarm_row(drones, schedule, tick, len(groups), seconds, records, drops, pauses, timelines)
    row["gc"] = "frozen after start-up, " + ("disabled" if gc_off else "enabled") + " during the loops"
    row["scheduling"] = sorted({results[g]["scheduling"] for g in results})
    return row


# ----------------------------------------------------------------------------------------------- bench


def machine() -> dict:
    """What ran the bench, and how busy the machine was when it started."""
    from importlib.metadata import PackageNotFoundError, version

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": installed("numpy"),
        "onnxruntime": installed("onnxruntime"),
        "zenoh": installed("eclipse-zenoh"),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "cpu_pressure_start": cpu_pressure(),
        "memory_monitor": memory_monitor(),
    }


DAMON_ADMIN = Path("/sys/kernel/mm/damon/admin/kdamonds")


def memory_monitor(root: Path = DAMON_ADMIN) -> list[dict] | None:
    """The kernel's DAMON memory monitors that are on (Linux), None where the kernel has none: on the
    development VM a physical-memory monitor sampling every 500 ms with a pageout scheme, and the long host
    pauses fall on that 500 ms grid. Each: its operations, sampling and aggregation intervals, actions."""

    def read(path: Path) -> str:
        try:
            return path.read_text().strip()
        except OSError:
            return ""

    if not root.is_dir():
        return None
    monitors = []
    for kdamond in sorted(p for p in root.iterdir() if p.name.isdigit()):
        if read(kdamond / "state") != "on":
            continue
        for context in sorted(p for p in (kdamond / "contexts").glob("[0-9]*")):
            intervals = context / "monitoring_attrs" / "intervals"
            sample, aggregate = read(intervals / "sample_us"), read(intervals / "aggr_us")
            monitors.append(
                {
                    "kdamond": int(kdamond.name),
                    "operations": read(context / "operations"),
                    "sample_ms": int(sample) / 1e3 if sample.isdigit() else None,
                    "aggregation_ms": int(aggregate) / 1e3 if aggregate.isdigit() else None,
                    "actions": [read(scheme / "action") for scheme in sorted(context.glob("schemes/[0-9]*"))],
                }
            )
    return monitors


def cpu_pressure() -> float | None:
    """Linux PSI: share (%) of the last 10 s in which some runnable task waited for a CPU; None elsewhere."""
    try:
        line = Path("/proc/pressure/cpu").read_text().splitlines()[0]
        return float(dict(item.split("=") for item in line.split()[1:])["avg10"])
    except (OSError, IndexError, KeyError, ValueError):
        return None


def _target(name: str, what: str, measured: dict, outside: dict | None, **extra) -> dict:
    """One target row: `measured` the percentiles of all samples, `outside` those of the samples no host
    pause overlapped (None without the probe); `met` is judged on all samples."""
    target = TARGETS_MS[name]
    row = {
        "target": name,
        "what": what,
        "target_ms": target,
        "measured_ms": measured["p99_ms"],
        "met": measured["p99_ms"] is not None and measured["p99_ms"] <= target,
    }
    if outside is not None:
        p99 = outside["p99_ms"]
        row["measured_outside_host_pauses_ms"] = p99
        row["met_outside_host_pauses"] = p99 is not None and p99 <= target
        row["excluded_share"] = outside["excluded_share"]
    return row | extra


def _targets(compute: list[dict], swarm: list[dict], floor: dict) -> list[dict]:
    """One row per issue target and configuration it names, each comparing the measured p99 with it."""
    rows = []
    for c in compute:
        if c["neighbours"] == 15:
            extra = {"policy_neighbour_slots": c["policy_neighbour_slots"]}
            if c["policy_neighbour_slots"] < 15:
                extra["note"] = (
                    f"the policy has {c['policy_neighbour_slots']} neighbour slots: 15 neighbours are tracked and "
                    "the nearest fill the slots; pass --policy with a 15-slot export for the full case"
                )
            outside = c.get("outside_host_pauses", {}).get("tick")
            rows.append(
                _target("compute_p99_15_neighbours", "per-tick compute p99, 15 neighbours", c["tick"], outside, **extra)
            )
    for s in swarm:
        if s["drones"] == 16:
            rows.append(
                _target(
                    "age_p99_16_drones",
                    f"neighbour-state age p99, 16 drones, {s['schedule']} {s['tick']} ticks, {_placement(s)}",
                    s["age"],
                    s.get("outside_host_pauses", {}).get("age"),
                    schedule=s["schedule"],
                    tick=s["tick"],
                    processes=s["processes"],
                )
            )
    for s in swarm:
        if s["drones"] == JITTER_DRONES and s["tick"] == "full":
            rows.append(
                _target(
                    "jitter_p99_6_loops",
                    f"loop wake-up lateness p99, {JITTER_DRONES} DroneLoops, {s['schedule']} ticks, {_placement(s)}",
                    s["jitter"],
                    s.get("outside_host_pauses", {}).get("jitter"),
                    schedule=s["schedule"],
                    processes=s["processes"],
                    scheduler_floor_p99_ms=floor["lateness"]["p99_ms"],
                )
            )
    return rows


def _placement(row: dict) -> str:
    if row["processes"] == 1:
        return "one process"
    if row["processes"] == row["drones"]:
        return "one process per drone"
    return f"{row['processes']} processes"


def run_floor(loops: int, seconds: float, pauses: Pauses | None = None, timelines: Timelines | None = None) -> dict:
    """The same loops and scheduler with empty ticks: how punctually this machine wakes a process at all."""
    period = 1.0 / RATE_HZ
    lateness: list[float] = []
    deadlines: list[float] = []
    missed = 0

    async def idle(phase_s: float, start_s: float, record_from_s: float, stop_s: float) -> None:
        nonlocal missed
        k = 0
        while True:
            k, deadline, woke, skipped = await _next_tick(start_s + phase_s, k, period)
            if deadline > stop_s:
                return
            if deadline >= record_from_s:
                lateness.append(woke - deadline)
                deadlines.append(deadline)
                missed += skipped
            k += 1

    async def run_all() -> None:
        start = time.monotonic() + 0.05
        await asyncio.gather(
            *(idle(period * i / loops, start, start + WARMUP_S, start + WARMUP_S + seconds) for i in range(loops))
        )

    asyncio.run(run_all())
    row = {
        "loops": loops,
        "rate_hz": RATE_HZ,
        "seconds": seconds,
        "missed_deadlines": missed,
        "lateness": percentiles_ms(lateness),
    }
    ends = np.add(deadlines, lateness)
    if pauses is not None:
        row["outside_host_pauses"] = {"lateness": outside_pauses(lateness, deadlines, ends, pauses())}
    if timelines is not None:
        timelines["floor lateness"] = np.stack([ends, np.asarray(lateness)], axis=-1)
    return row


# (drones, schedule, tick, processes) of the swarm runs: six DroneLoops with independent phases in one
# process and in one process each (as drones without a common clock run), and aligned, one process each;
# at 16 drones the link tick in one process and one per drone, to tell the transport from the compute, and
# the DroneLoops.
SWARM_PLAN = (
    (JITTER_DRONES, "independent", "full", 1),
    (JITTER_DRONES, "independent", "full", JITTER_DRONES),
    (JITTER_DRONES, "aligned", "full", JITTER_DRONES),
    (16, "independent", "link", 1),
    (16, "aligned", "link", 1),
    (16, "aligned", "link", 16),
    (16, "aligned", "full", 16),
)


def run_bench(
    policy: str | Path | None = None,
    quick: bool = False,
    duration_s: float | None = None,
    profile: str | Path = DEFAULT_PROFILE,
    progress: TextIO | None = None,
    host_probe: bool = True,
    plot: str | Path | None = None,
    realtime_priority: int | None = None,
) -> dict:
    """Every measurement of the module docstring, `duration_s` each (QUICK_SECONDS with quick, else
    FULL_SECONDS); progress lines go to `progress` (stderr). host_probe: run a `PauseProbe` throughout, and
    give every timing also over the samples no host pause overlapped. plot: write `plot_timelines` there.
    realtime_priority: the scheduler floor's and the swarms' loops run at that SCHED_FIFO priority, as a
    drone's loop does with `OnboardConfig.realtime_priority` (the compute rows measure ticks back to back
    and stay at normal priority)."""
    check_realtime_priority(realtime_priority)
    progress = progress or sys.stderr
    seconds = duration_s if duration_s is not None else (QUICK_SECONDS if quick else FULL_SECONDS)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"duration must be > 0 s, got {seconds}")
    policy_path = Path(policy) if policy is not None else DEFAULT_POLICY
    OnnxPolicy(policy_path)  # refuse a foreign or unreadable policy before anything runs
    vehicle = load_profile(profile)
    info = machine()
    steps = len(NEIGHBOUR_COUNTS) + 1 + len(SWARM_PLAN)

    def say(step: int, text: str) -> None:
        print(f"[bench {step}/{steps}] {text}", file=progress, flush=True)

    probe = PauseProbe().start() if host_probe else None
    timelines: Timelines | None = {} if plot is not None else None
    try:
        compute, floor, swarm = _measure_all(
            policy_path, seconds, vehicle, say, probe.pauses if probe else None, timelines, realtime_priority
        )
    except BaseException:
        if probe is not None:
            with contextlib.suppress(Exception):  # the measurement's error is the one to see
                probe.stop()
        raise
    probed = probe.stop() if probe is not None else None
    host = probed.summary() if probed is not None else None
    if plot is not None and timelines is not None:
        plot_timelines(timelines, probed.pauses_s if probed is not None else None, plot)
        say(steps, f"timelines plotted to {plot}")
    if host is not None:
        say(steps, host_pauses_line(host))
    info["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    info["cpu_pressure_end"] = cpu_pressure()
    return {
        "benchmark": "flightstack.tick",
        "quick": quick,
        "seconds_per_config": seconds,
        "rate_hz": RATE_HZ,
        "policy": str(policy_path),
        "profile": vehicle.name,
        "scheduler": "absolute-deadline asyncio loops: flightstack.loop.DroneLoop (full ticks), flightstack.bench "
        "(link ticks, scheduler floor)",
        "realtime_priority": realtime_priority,
        "machine": info,
        "host_pauses": host,
        "compute": compute,
        "scheduler_floor": floor,
        "swarm": swarm,
        "targets": _targets(compute, swarm, floor),
    }


def _measure_all(
    policy_path: Path,
    seconds: float,
    vehicle: VehicleProfile,
    say: Callable[[int, str], None],
    pauses: Pauses | None,
    timelines: Timelines | None,
    realtime_priority: int | None = None,
) -> tuple[list[dict], dict, list[dict]]:
    """The compute rows, the scheduler floor and the swarm rows of `run_bench`; say(step, text) reports."""
    step = 0
    compute = []
    for n in NEIGHBOUR_COUNTS:
        step += 1
        say(step, f"compute, {n} neighbours, {seconds:g} s ...")
        row = run_compute(policy_path, n, seconds, vehicle, seed=step, pauses=pauses)
        compute.append(row)
        say(step, f"tick p50 {row['tick']['p50_ms']:.3f} ms, p99 {row['tick']['p99_ms']:.3f} ms ({row['ticks']} ticks)")
    step += 1
    say(step, f"scheduler floor, {JITTER_DRONES} empty loops, {seconds:g} s ...")
    with realtime(realtime_priority) as scheduling:
        floor = run_floor(JITTER_DRONES, seconds, pauses=pauses, timelines=timelines)
    floor["scheduling"] = scheduling
    say(step, f"lateness p50 {floor['lateness']['p50_ms']:.2f} ms, p99 {floor['lateness']['p99_ms']:.2f} ms")
    swarm = []
    for drones, schedule, tick, processes in SWARM_PLAN:
        step += 1
        placement = f"{schedule} {tick} ticks, {processes} processes"
        say(step, f"swarm, {drones} drones over Zenoh, {placement}, {seconds:g} s ...")
        gc.collect()
        row = run_swarm(
            policy_path,
            drones,
            seconds,
            schedule,
            tick,
            vehicle,
            processes,
            pauses=pauses,
            timelines=timelines,
            realtime_priority=realtime_priority,
        )
        swarm.append(row)
        say(
            step,
            f"age p50 {row['age']['p50_ms']:.2f} ms, p99 {row['age']['p99_ms']:.2f} ms; "
            f"jitter p99 {row['jitter']['p99_ms']:.2f} ms, {row['missed_deadlines']} deadlines missed",
        )
    return compute, floor, swarm


def run_hostcheck(seconds: float = 10.0) -> dict:
    """`flightstack hostcheck`: is this machine punctual enough for 50 Hz loops at all? The host pause probe
    and the scheduler floor (`JITTER_DRONES` empty loops) for `seconds`, no Zenoh, no policy; a verdict
    against the jitter target."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be > 0, got {seconds}")
    info = machine()
    with PauseProbe() as probe:
        floor = run_floor(JITTER_DRONES, seconds, pauses=probe.pauses)
    host = probe.result.summary()
    target = TARGETS_MS["jitter_p99_6_loops"]
    raw, outside = floor["lateness"]["p99_ms"], floor["outside_host_pauses"]["lateness"]["p99_ms"]
    return {
        "benchmark": "flightstack.hostcheck",
        "seconds": seconds,
        "machine": info,
        "host_pauses": host,
        "scheduler_floor": floor,
        "target_ms": target,
        "fit": raw <= target,
        "verdict": hostcheck_verdict(raw, outside, host, target),
    }


def hostcheck_verdict(raw_ms: float, outside_ms: float | None, host: dict, target_ms: float) -> str:
    """One line: fit (empty loops' p99 lateness within the target), not fit because the machine stops
    (within the target between its pauses), or not fit even between pauses."""
    if raw_ms <= target_ms:
        return f"fit: empty loops wake within {raw_ms:.2f} ms p99 (target {target_ms:g} ms)"
    if outside_ms is not None and outside_ms <= target_ms:
        return (
            f"not fit: the machine itself stops ({100 * host['paused_share']:.1f} % of the time, longest "
            f"{host['pause_max_ms'] or 0:.0f} ms); between its pauses loops wake within {outside_ms:.2f} ms p99"
        )
    late = raw_ms if outside_ms is None else outside_ms
    return f"not fit: loops wake {late:.2f} ms late p99 even between the machine's pauses (target {target_ms:g} ms)"


def hostcheck_text(result: dict) -> str:
    """`run_hostcheck`'s result as a few lines."""
    host, floor = result["host_pauses"], result["scheduler_floor"]
    lines = [
        f"{floor['loops']} empty {floor['rate_hz']:g} Hz loops for {result['seconds']:g} s: lateness p50 "
        f"{floor['lateness']['p50_ms']:.2f} ms, p99 {floor['lateness']['p99_ms']:.2f} ms "
        f"({floor['outside_host_pauses']['lateness']['p99_ms'] or 0:.2f} ms outside host pauses)",
        host_pauses_line(host),
        *(memory_monitor_line(monitor) for monitor in result["machine"].get("memory_monitor") or []),
        result["verdict"],
    ]
    return "\n".join(lines)


def host_pauses_line(host: dict) -> str:
    """A `ProbeResult.summary` as one line."""
    return (
        f"host pauses (every CPU stopped; {host['priority']} probes on CPUs {host['cpus']}): {host['pauses']} "
        f"pauses, {100 * host['paused_share']:.1f} % of {host['window_s']:.0f} s, median "
        f"{host['pause_median_ms'] or 0:.1f} ms, longest {host['pause_max_ms'] or 0:.1f} ms; each CPU stopped "
        + ", ".join(f"{100 * share:.1f} %" for share in host["cpu_stopped_share"])
    )


def memory_monitor_line(monitor: dict) -> str:
    """One of `memory_monitor`'s monitors as one line."""
    sample = "?" if monitor["sample_ms"] is None else f"{monitor['sample_ms']:g}"
    actions = ", ".join(monitor["actions"]) or "none"
    return f"kernel memory monitor: DAMON {monitor['operations']}, sampling every {sample} ms, actions {actions}"


# The panels of `plot_timelines`: (timeline name, target in ms, what it shows).
PLOT_PANELS = (
    ("floor lateness", TARGETS_MS["jitter_p99_6_loops"], f"{JITTER_DRONES} empty loops: wake-up lateness"),
    (
        f"{JITTER_DRONES} independent full x1 jitter",
        TARGETS_MS["jitter_p99_6_loops"],
        f"{JITTER_DRONES} DroneLoops, one process: wake-up lateness",
    ),
    (
        f"{JITTER_DRONES} independent full x{JITTER_DRONES} jitter",
        TARGETS_MS["jitter_p99_6_loops"],
        f"{JITTER_DRONES} DroneLoops, one process each, independent phases: wake-up lateness",
    ),
    (
        f"{JITTER_DRONES} aligned full x{JITTER_DRONES} jitter",
        TARGETS_MS["jitter_p99_6_loops"],
        f"{JITTER_DRONES} DroneLoops, one process each, aligned: wake-up lateness",
    ),
    ("16 aligned link x16 age", TARGETS_MS["age_p99_16_drones"], "16 drones, one process each: neighbour-state age"),
)


def plot_timelines(timelines: Timelines, pauses_s: np.ndarray | None, out_png: str | Path) -> Path:
    """One panel per `PLOT_PANELS` entry present in `timelines`: each sample (ms, log scale) over the
    seconds of its run, the host pauses shaded, the target dashed, p99 with and without the paused samples
    in the title. A PNG at out_png."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [panel for panel in PLOT_PANELS if panel[0] in timelines and len(timelines[panel[0]])]
    figure = Figure(figsize=(10, 2.4 * max(len(panels), 1)), constrained_layout=True)
    FigureCanvasAgg(figure)
    pauses = np.zeros((0, 2)) if pauses_s is None else np.asarray(pauses_s, dtype=float).reshape(-1, 2)
    for i, (name, target_ms, what) in enumerate(panels):
        ax = figure.add_subplot(len(panels), 1, i + 1)
        samples = timelines[name]
        t0, t1 = float(samples[:, 0].min()), float(samples[:, 0].max())
        values_ms = samples[:, 1] * 1e3
        shown = np.maximum(values_ms, 1e-3)  # a log axis: a zero lateness drawn at 1 us
        ax.scatter(samples[:, 0] - t0, shown, s=3, color="tab:blue", label="sample")
        for start, end in pauses[(pauses[:, 1] > t0) & (pauses[:, 0] < t1)]:
            ax.axvspan(start - t0, end - t0, color="tab:red", alpha=0.25, lw=0)
        ax.axhline(target_ms, color="k", ls="--", lw=1, label=f"target {target_ms:g} ms")
        ax.set_yscale("log")
        ax.set_ylabel("ms")
        hit = overlapping(pauses, samples[:, 0] - samples[:, 1], samples[:, 0]) if len(pauses) else None
        p99 = np.percentile(values_ms, 99)
        title = f"{what}: p99 {p99:.2f} ms"
        if hit is not None and (~hit).any():
            title += f", {np.percentile(values_ms[~hit], 99):.2f} ms outside host pauses (shaded)"
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
    if panels:
        figure.axes[-1].set_xlabel("seconds into the run")
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    return out


def table(result: dict) -> str:
    """The result as a short human-readable table."""
    lines = [
        f"flightstack bench at {result['rate_hz']:g} Hz, {result['seconds_per_config']:g} s per config, "
        f"policy {Path(result['policy']).name}, load average {result['machine']['load_average_start']}, "
        f"CPU pressure {result['machine']['cpu_pressure_start']} %",
        "compute per tick (ms)          p50      p99      max  cpu p50  cpu p99    ticks  slots",
    ]
    for c in result["compute"]:
        t, cpu = c["tick"], c["tick_cpu"]
        lines.append(
            f"  {c['neighbours']:>2} neighbours           {t['p50_ms']:>8.3f} {t['p99_ms']:>8.3f} {t['max_ms']:>8.3f} "
            f"{cpu['p50_ms']:>8.3f} {cpu['p99_ms']:>8.3f} {c['ticks']:>8} {c['policy_neighbour_slots']:>6}"
        )
    f = result["scheduler_floor"]["lateness"]
    lines.append(
        f"scheduler floor, empty loops: lateness p50 {f['p50_ms']:.2f} ms, p99 {f['p99_ms']:.2f} ms, "
        f"{result['scheduler_floor']['missed_deadlines']} deadlines missed; loops scheduled "
        f"{result['scheduler_floor'].get('scheduling', 'normal')}"
    )
    lines += [memory_monitor_line(monitor) for monitor in result["machine"].get("memory_monitor") or []]
    if result.get("host_pauses") is not None:
        lines.append(host_pauses_line(result["host_pauses"]))
    lines.append("swarm over Zenoh (ms)           age p50  age p99  jit p50  jit p99  cmp p50  missed")
    for s in result["swarm"]:
        a, j, c = s["age"], s["jitter"], s["tick_compute"]
        name = f"{s['drones']} {s['schedule']} {s['tick']} x{s['processes']}"
        lines.append(
            f"  {name:<28} {a['p50_ms']:>8.2f} {a['p99_ms']:>8.2f} {j['p50_ms']:>8.2f} {j['p99_ms']:>8.2f} "
            f"{c['p50_ms']:>8.2f} {s['missed_deadlines']:>7}"
        )
    lines.append("targets")
    for row in result["targets"]:
        verdict = "met" if row["met"] else "NOT met"
        lines.append(f"  {row['what']}: {row['measured_ms']:.3f} ms (<= {row['target_ms']:g} ms) {verdict}")
        if "measured_outside_host_pauses_ms" in row:
            outside = row["measured_outside_host_pauses_ms"]
            lines.append(
                f"    outside host pauses ({100 * row['excluded_share']:.1f} % of samples left out): "
                + (f"{outside:.3f} ms, " + ("met" if row["met_outside_host_pauses"] else "NOT met"))
                if outside is not None
                else "no sample left"
            )
        if "note" in row:
            lines.append(f"    {row['note']}")
    return "\n".join(lines)
