"""What one drone's control tick costs: `flightstack.loop.DroneLoop.tick`, the tick that flies, run back to
back on a simulated 50 Hz clock with 5 and 15 neighbours.

The loop is built as a drone builds it: the policy on onnxruntime, the own-state filter and neighbour
tracks from the vehicle profile, the safety monitor, a mission whose leader is a neighbour (so the tick
follows the leader's progress and fills the observation's leader block, as in a swarm mission), and a
real Zenoh PeerLink that its own states are published on. What it reads is simulated (`inputs`): the
vehicle's telemetry (accelerometer, the newest pose fix with the profile's latency and dropout, the
downward range, yaw and rays) and the neighbours' states as the peer link keeps them (newest per peer,
after a transport delay, some lost). Inputs are made before each tick and are not timed.

Each tick's compute time is what the loop itself records (`LoopStats.compute_s`), split by stage as the
loop reports it (`DroneLoop.last_tick`, a `TickStages`): the numbers are the production code's, not a
copy's. A policy with fewer slots than neighbours observes the nearest. The rows run at normal priority:
ticks back to back measure compute, not wake-ups.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..estimation import NeighbourConfig, NeighbourTracks, OwnStateConfig, OwnStateEstimator
from ..loop import DroneLoop, LoopConfig, MissionConfig, TickStages
from ..peer import PeerLink
from ..policy_runtime import OnnxPolicy
from ..profile import VehicleProfile
from ..safety import Geofence, SafetyConfig, SafetyMonitor
from .common import (
    GEOFENCE_M,
    RATE_HZ,
    Pauses,
    close_mesh,
    failure,
    open_mesh,
    outside_pauses,
    percentiles_ms,
    read_pauses,
)
from .inputs import BenchVehicle, Formation, SimulatedPeers, SteppedClock

NEIGHBOUR_COUNTS = (5, 15)
COMPUTE_WARMUP_TICKS = 50
LEADER = 1  # the compute drone (0) follows neighbour 1
WAYPOINTS_M = ((2.0, 1.0, 1.0), (-2.0, -1.0, 1.0), (2.0, -1.0, 1.0))
ALTITUDE_M = 1.0
STAGES = {  # JSON name -> TickStages field
    "own_state": "estimate_s",
    "neighbour_tracks": "neighbours_s",
    "observation": "observe_s",
    "policy": "policy_s",
    "safety_and_output": "output_s",
}


@dataclass
class ComputeSamples:
    """What the recorded ticks of one compute row measured."""

    tick_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    stages: list[TickStages] = field(default_factory=list)
    spans_s: list[tuple[float, float]] = field(default_factory=list)  # each tick's start and end, time.monotonic
    observed: list[int] = field(default_factory=list)
    safety_states: dict[str, int] = field(default_factory=dict)


def compute_loop(
    policy: OnnxPolicy, neighbours: int, profile: VehicleProfile, seed: int, link: PeerLink
) -> tuple[DroneLoop, SteppedClock, BenchVehicle, SimulatedPeers]:
    """Drone 0 of a formation of neighbours + 1 as `DroneLoop` with its parts, on a stepped clock; its own
    states go out on `link`."""
    formation = Formation(neighbours + 1)
    clock = SteppedClock()
    config = LoopConfig(
        drone_id=0,
        swarm_size=neighbours + 1,
        rate_hz=RATE_HZ,
        obs_spec=policy.obs_spec,
        action_spec=policy.action_spec,
        geofence_m=GEOFENCE_M,
        altitude_hold_m=ALTITUDE_M,
        mission=MissionConfig(WAYPOINTS_M, initial_leader=LEADER),
        seed=seed,
    )
    vehicle = BenchVehicle(0, formation, profile, policy.obs_spec.rays, clock=clock.now)
    peers = SimulatedPeers(
        formation, range(1, neighbours + 1), profile, np.random.default_rng(seed), link, clock.now, leader=LEADER
    )
    loop = DroneLoop(
        config,
        vehicle=vehicle,
        peers=peers,  # type: ignore[arg-type]  # the PeerLink surface DroneLoop reads
        policy=policy,
        safety=SafetyMonitor(SafetyConfig(geofence=Geofence(*GEOFENCE_M, z_max=3.0))),
        clock=clock,
        estimator=OwnStateEstimator(OwnStateConfig.from_profile(profile)),
        tracks=NeighbourTracks(NeighbourConfig.from_profile(profile)),
    )
    return loop, clock, vehicle, peers


async def _fly(loop: DroneLoop, clock: SteppedClock, vehicle, peers, seconds: float, out: ComputeSamples) -> str:
    """Tick back to back, one simulated period apart, recording after the warm-up for `seconds` of wall
    time; returns why the loop stopped early, "" when it did not."""
    slots = loop.config.obs_spec.neighbour_slots
    period = 1.0 / RATE_HZ
    tick = 0
    wall_end = math.inf
    while time.perf_counter() < wall_end:
        tick += 1
        clock.t_s = tick * period
        vehicle.hold()
        peers.deliver(clock.t_s)
        recorded = len(loop.stats.compute_s)
        cpu_started, span_started = time.thread_time(), time.monotonic()
        await loop.tick(clock.t_s)
        cpu_s, span = time.thread_time() - cpu_started, (span_started, time.monotonic())
        if loop.stop_reason is not None or len(loop.stats.compute_s) == recorded:
            return loop.stop_reason or "a tick recorded nothing"
        if tick == COMPUTE_WARMUP_TICKS:
            wall_end = time.perf_counter() + seconds
        elif tick > COMPUTE_WARMUP_TICKS:
            out.tick_s.append(loop.stats.compute_s[-1])
            out.cpu_s.append(cpu_s)
            out.stages.append(loop.last_tick)  # type: ignore[arg-type]  # set by every tick that recorded
            out.spans_s.append(span)
            out.observed.append(min(loop.sensed_neighbours, slots))
            state = loop.safety.state.value
            out.safety_states[state] = out.safety_states.get(state, 0) + 1
    return ""


def run_compute(
    policy_path: str | Path,
    neighbours: int,
    seconds: float,
    profile: VehicleProfile,
    seed: int = 0,
    pauses: Pauses | None = None,
) -> dict:
    """One compute row: `DroneLoop.tick` back to back for `seconds` of wall time after a warm-up. Per tick
    and stage: wall time (what the loop waits for); per tick also the thread's CPU time, which leaves out
    the time the process was preempted by others of the machine (not the time the machine itself stood
    still). With `pauses`, also the ticks no host pause overlapped. A row that could not measure (the
    policy or the link failed, the loop stopped) has no samples and says why (`error`, `stop_reason`)."""
    if neighbours < LEADER:
        raise ValueError(f"neighbours must be >= {LEADER} (the leader is a neighbour), got {neighbours}")
    samples = ComputeSamples()
    facts: dict = {"policy_neighbour_slots": None}
    error = stopped = ""
    links = []
    try:
        policy = OnnxPolicy(policy_path)
        facts["policy_neighbour_slots"] = policy.obs_spec.neighbour_slots
        links = open_mesh(1)
        loop, clock, vehicle, peers = compute_loop(policy, neighbours, profile, seed, links[0])
        stopped = asyncio.run(_fly(loop, clock, vehicle, peers, seconds, samples))
        facts |= {
            "neighbours_tracked": len(loop.tracks),
            "pose_fixes_fused": loop.estimator.counters.fixes_fused,
            "peer_messages_fused": loop.tracks.counters.fused,
        }
    except Exception as exc:  # the row says why it has no numbers; the bench's other rows still run
        error = failure(exc)
    finally:
        close_mesh(links)
    return compute_row(neighbours, samples, facts, pauses, error=error, stopped=stopped)


def compute_row(
    neighbours: int, samples: ComputeSamples, facts: dict, pauses: Pauses | None, error: str = "", stopped: str = ""
) -> dict:
    """The JSON row of `run_compute`; with no samples every figure says why (the error, the stop reason)."""
    if error:
        empty = f"not measured: {error}"
    elif stopped:
        empty = f"the loop stopped before a tick was recorded: {stopped}"
    else:
        empty = "no tick was recorded"
    stages = {name: [getattr(s, attr) for s in samples.stages] for name, attr in STAGES.items()}
    estimators = [a + b for a, b in zip(stages["own_state"], stages["neighbour_tracks"], strict=True)]
    row = {
        "neighbours": neighbours,
        "loop": "flightstack.loop.DroneLoop.tick",
        "policy_neighbour_slots": facts.get("policy_neighbour_slots"),
        "neighbours_observed_median": int(np.median(samples.observed)) if samples.observed else None,
        "neighbours_tracked": facts.get("neighbours_tracked", 0),
        "ticks": len(samples.tick_s),
        "pose_fixes_fused": facts.get("pose_fixes_fused", 0),
        "peer_messages_fused": facts.get("peer_messages_fused", 0),
        "safety_states": dict(samples.safety_states),
        "tick": percentiles_ms(samples.tick_s, empty),
        "tick_cpu": percentiles_ms(samples.cpu_s, empty),
        "estimators": percentiles_ms(estimators, empty),
        **{name: percentiles_ms(values, empty) for name, values in stages.items()},
    }
    if error:
        row["error"] = error
    if stopped:
        row["stop_reason"] = stopped
    if pauses is not None:
        starts = [start for start, _ in samples.spans_s]
        ends = [end for _, end in samples.spans_s]
        outside = outside_pauses(samples.tick_s, starts, ends, read_pauses(pauses), empty)
        row["outside_host_pauses"] = {"tick": outside}
    return row
