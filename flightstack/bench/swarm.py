"""The swarm rows: how old a neighbour's state is when a drone uses it, and how punctually the drones' loops
wake, with N drones talking over real Zenoh.

Each drone has its own `PeerLink` (loopback peer mode, explicit endpoints on free ports chosen at run time,
full mesh) and its own 50 Hz loop with absolute deadlines, all in one process or spread over spawned
processes (`run_swarm_processes`; one per drone as on real drones, where each process handles only its
own drone's messages). Per tick: the wake-up lateness against the deadline (the jitter; a loop woken a
whole period late skips to the newest due deadline and counts the skipped ones, as `DroneLoop` does, so a
stall shows as one late tick plus missed deadlines), and for every neighbour the age of its newest state
when the tick uses it: use time minus publish time, both `time.monotonic()`, one clock for every process
of the machine.

"Full" ticks are `flightstack.loop.DroneLoop` itself (estimators, tracks, observation, policy, safety,
publish) on a bench vehicle with simulated noisy telemetry; the ages are taken where the loop reads its
fresh neighbours (`RecordingPeers`). "Link" ticks (`link_drone`) only publish the true state and read the
neighbours' newest states: all the age depends on besides the CPU the ticks take, and light enough for
16 drones in one interpreter.

Two schedules: "independent" (ticks evenly spread over the period, as drones without a common clock are; a
state waits for its reader's next tick, on average half a period, so the age is bounded below by the phase
difference whatever the transport does) and "aligned" (every drone ticks on one grid of the shared clock,
publishes at the tick's start and uses its neighbours' states as soon as every live neighbour's state of
the tick is in, at the latest `ALIGNED_USE_OFFSET_S` later: `LoopConfig(tick_grid=True)` for DroneLoops).
Each spawned process freezes its start-up objects out of the garbage collector and switches the collector
off while its loops run. With `realtime_priority` the loops run at SCHED_FIFO N, as
`OnboardConfig.realtime_priority` runs a drone's loop, and each row says what its processes got.

In one process, everything shares one interpreter and one GIL: the numbers include the other drones'
ticks and every Zenoh callback of the process. Spread over processes, every drone still shares this
machine's cores with the others and with whatever else runs: more drones than cores measure the machine as
much as the design (the load and CPU pressure are in the result's `machine`).

A row that could not measure (a process failed, the mesh did not form, no state arrived) keeps its shape:
its figures have no samples and say why, and `error` holds the failure.
"""

from __future__ import annotations

import asyncio
import gc
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..estimation import NeighbourConfig, NeighbourTracks, OwnStateConfig, OwnStateEstimator
from ..loop import DroneLoop, LoopConfig, await_tick_states, realtime, settle_heap
from ..peer import PeerLink, PeerState, zenoh_config
from ..policy_runtime import OnnxPolicy
from ..ports import free_ports
from ..profile import VehicleProfile
from ..safety import Geofence, SafetyConfig, SafetyMonitor
from ..vehicle import WallClock
from .common import (
    GEOFENCE_M,
    RATE_HZ,
    SWARM,
    WARMUP_S,
    Pauses,
    Timelines,
    close_mesh,
    failure,
    open_mesh,
    outside_pauses,
    percentiles_ms,
    read_pauses,
)
from .inputs import BenchVehicle, Formation
from .jitter import JITTER_DRONES, next_tick

SCHEDULES = ("independent", "aligned")
TICKS = ("full", "link")
ALIGNED_USE_OFFSET_S = 0.012
"""Aligned schedule: how long after the common tick start a drone uses its neighbours' states at the latest
(it reads them as soon as every live neighbour's state of the tick is in, woken by the peer link). Sized
for the largest swarm measured, 16 drones exchanging 240 messages a tick: on a small machine delivering
them takes several milliseconds (the 16-drone aligned rows' `transport` figures in the results files
under calibration/bench/), and the offset leaves room for that and the drones' estimators inside the
20 ms period. Too short an offset shows as states used a tick old (`reused_states`)."""
PROCESS_START_TIMEOUT_S = 60.0  # swarm processes: spawn, imports, links and mesh, on a loaded machine
PROCESS_GO_MARGIN_S = 0.5  # from the parent's go to the common start: every process builds its loops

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
    woke_after_window: bool = False  # the loop first woke when its recording window had already ended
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
    state stamped with the publish time, (aligned schedule: wait as DroneLoop's aligned ticks wait, at most
    use_offset_s,) then use every neighbour's newest state (read it from the link, as the tracks would be
    fed). No filters, observation or policy, which do not change the age and would not fit 16 drones into
    one interpreter."""
    record = LoopRecord()
    clock = WallClock()
    period = 1.0 / RATE_HZ
    seq = k = 0
    while True:
        k, deadline, woke, skipped = await next_tick(start_s + phase_s, k, period)
        if deadline > stop_s:
            record.woke_after_window = seq == 0
            return record
        recording = deadline >= record_from_s
        position, velocity, _ = formation.state(woke - start_s, index)
        link.publish(PeerState(index, time.monotonic(), seq, tuple(position.tolist()), tuple(velocity.tolist())))
        seq += 1
        published = time.monotonic()
        if use_offset_s > 0.0:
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


def bench_drone_loop(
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
) -> tuple[DroneLoop, RecordingPeers]:
    """`flightstack.loop.DroneLoop` for drone `index` with its own policy, estimators, safety monitor, bench
    vehicle and recording peer link, on the wall clock; aligned: on the clock's tick grid, neighbours read
    once the tick's states are in, at the latest `ALIGNED_USE_OFFSET_S` after the deadline."""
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
        vehicle=BenchVehicle(index, formation, profile, policy.obs_spec.rays, start_s=start_s),
        peers=peers,  # type: ignore[arg-type]  # a PeerLink with its reads recorded
        policy=policy,
        safety=SafetyMonitor(SafetyConfig(geofence=Geofence(*GEOFENCE_M, z_max=3.0))),
        clock=WallClock(),
        estimator=OwnStateEstimator(OwnStateConfig.from_profile(profile)),
        tracks=NeighbourTracks(NeighbourConfig.from_profile(profile)),
    )
    return loop, peers


async def _run_drone_loops(
    loops: list[DroneLoop], peers: list[RecordingPeers], starts: list[float], seconds: float
) -> list[dict]:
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


def _add_drops(total: dict[str, int], drops: dict[str, int]) -> dict[str, int]:
    for reason, count in drops.items():
        total[reason] = total.get(reason, 0) + count
    return total


def _joined(records: list[LoopRecord], name: str) -> np.ndarray:
    """Every record's list `name`, one after the other."""
    return np.asarray([x for r in records for x in getattr(r, name)], dtype=float)


def empty_reasons(records: list[LoopRecord], drops: dict[str, int], error: str = "") -> dict[str, str]:
    """Why each of a swarm row's figures would have no samples, from what the row did record."""
    if error:
        return dict.fromkeys(("age", "transport", "jitter", "tick_compute"), f"not measured: {error}")
    ticks = sum(len(r.lateness_s) for r in records)
    missed = sum(r.missed_deadlines for r in records)
    late = sum(r.woke_after_window for r in records)
    no_ticks = f"no tick was recorded ({missed} deadlines missed)"
    if late:
        no_ticks = (
            f"no tick was recorded: {late} of {len(records)} loops first woke after their window had ended "
            "(the machine was too busy to start them in time; a longer --duration leaves more room)"
        )
    unused = no_ticks if not ticks else f"no neighbour state was used in {ticks} ticks (link drops {drops or 'none'})"
    return {"age": unused, "transport": unused, "jitter": no_ticks, "tick_compute": no_ticks}


def swarm_row(
    drones: int,
    schedule: str,
    tick: str,
    processes: int,
    seconds: float,
    records: list[LoopRecord],
    drops: dict[str, int],
    pauses: Pauses | None,
    timelines: Timelines | None,
    error: str = "",
) -> dict:
    """The JSON row of a swarm run; every figure without samples says why (`empty_reasons`)."""
    why = empty_reasons(records, drops, error)
    if timelines is not None:
        name = f"{drones} {schedule} {tick} x{processes}"
        deadlines, lateness = _joined(records, "deadlines_s"), _joined(records, "lateness_s")
        sent, ages = _joined(records, "sent_s"), _joined(records, "ages_s")
        timelines[f"{name} jitter"] = np.stack([deadlines + lateness, lateness], axis=-1).reshape(-1, 2)
        timelines[f"{name} age"] = np.stack([sent + ages, ages], axis=-1).reshape(-1, 2)
    row = {
        "drones": drones,
        "schedule": schedule,
        "tick": tick,
        "processes": processes,
        "loop": "flightstack.loop.DroneLoop" if tick == "full" else "flightstack.bench.swarm.link_drone",
        "use_offset_ms": ALIGNED_USE_OFFSET_S * 1e3 if schedule == "aligned" else 0.0,
        "rate_hz": RATE_HZ,
        "seconds": seconds,
        "ticks": sum(len(r.lateness_s) for r in records),
        "loops_without_ticks": sum(not r.lateness_s for r in records),
        "missed_deadlines": sum(r.missed_deadlines for r in records),
        "neighbour_state_uses": sum(len(r.ages_s) for r in records),
        "reused_states": sum(r.reused_states for r in records),
        "link_drops": drops,
        "age": percentiles_ms(_joined(records, "ages_s"), why["age"]),
        "transport": percentiles_ms(_joined(records, "transport_s"), why["transport"]),
        "jitter": percentiles_ms(_joined(records, "lateness_s"), why["jitter"]),
        "tick_compute": percentiles_ms(_joined(records, "compute_s"), why["tick_compute"]),
    }
    if error:
        row["error"] = error
    if pauses is not None:
        row["outside_host_pauses"] = swarm_outside_pauses(records, read_pauses(pauses), why)
    return row


def swarm_outside_pauses(
    records: list[LoopRecord], pauses_s: np.ndarray | str, why: dict[str, str] | None = None
) -> dict:
    """Age (publish to use), jitter (deadline to wake-up) and tick compute (wake-up to end) over the samples
    no host pause overlapped; why: the reasons for figures with no samples at all."""
    why = why or {}
    ages, sent = _joined(records, "ages_s"), _joined(records, "sent_s")
    lateness, deadlines = _joined(records, "lateness_s"), _joined(records, "deadlines_s")
    woke, ends = deadlines + lateness, _joined(records, "tick_ends_s")
    compute = _joined(records, "compute_s")
    return {
        "age": outside_pauses(ages, sent, sent + ages, pauses_s, why.get("age", "no samples")),
        "jitter": outside_pauses(lateness, deadlines, woke, pauses_s, why.get("jitter", "no samples")),
        "tick_compute": outside_pauses(compute, woke, ends, pauses_s, why.get("tick_compute", "no samples")),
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
    the row's "scheduling" says what each process got. A run that fails gives a row with its `error`.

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
    try:
        records, drops, scheduling = _fly_in_one_process(
            policy_path, drones, seconds, schedule, tick, profile, realtime_priority
        )
    except Exception as exc:  # the row says why it has no numbers; the bench's other rows still run
        return swarm_row(drones, schedule, tick, 1, seconds, [], {}, pauses, timelines, error=failure(exc))
    row = swarm_row(drones, schedule, tick, 1, seconds, records, drops, pauses, timelines)
    row["scheduling"] = [scheduling]
    return row


def _fly_in_one_process(
    policy_path: str | Path,
    drones: int,
    seconds: float,
    schedule: str,
    tick: str,
    profile: VehicleProfile,
    realtime_priority: int | None,
) -> tuple[list[LoopRecord], dict[str, int], str]:
    """`run_swarm` in this process: the records, the links' drops and what the loops were scheduled at."""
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
                return list(
                    await asyncio.gather(
                        *(
                            link_drone(
                                i, links[i], formation, phases[i], use_offset, start, record_from, stop, timeout_s
                            )
                            for i in range(drones)
                        )
                    )
                )
            published: dict[tuple[int, int], float] = {}
            made = [
                bench_drone_loop(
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
        drops: dict[str, int] = {}
        for link in links:
            _add_drops(drops, link.drops())
    finally:
        close_mesh(links)
    return records, drops, scheduling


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
        formation = Formation(count)
        published: dict[tuple[int, int], float] = {}
        aligned = schedule == "aligned"
        phases = [0.0 if aligned else i / (RATE_HZ * count) for i in drone_ids]
        timeout_s = NeighbourConfig.from_profile(profile).timeout_s
        offset = ALIGNED_USE_OFFSET_S if aligned else 0.0
        made = [
            bench_drone_loop(i, count, link, policy, formation, profile, start, published, record_from, aligned)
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
        drops: dict[str, int] = {}
        for link in links:
            _add_drops(drops, link.drops())
        messages.put(("done", group, result | {"drops": drops, "scheduling": scheduling}))
    except BaseException as exc:
        messages.put(("error", group, failure(exc)))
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
    publisher's publish time, whichever process it ran in. A process that fails, dies or does not report
    in time makes the row's `error` (the other processes are stopped)."""
    groups = [[int(i) for i in chunk] for chunk in np.array_split(np.arange(drones), processes) if len(chunk)]
    try:
        results = _fly_processes(
            groups, policy_path, drones, seconds, schedule, tick, profile, gc_off, realtime_priority
        )
    except Exception as exc:  # the row says why it has no numbers; the bench's other rows still run
        error = failure(exc) if not isinstance(exc, SwarmProcessError) else str(exc)
        row = swarm_row(drones, schedule, tick, len(groups), seconds, [], {}, pauses, timelines, error=error)
        row["gc"] = _gc_text(gc_off)
        return row
    if tick == "full":
        published: dict[tuple[int, int], float] = {}
        for result in results.values():
            published.update(result["published"])
        records = _records([loop for g in sorted(results) for loop in results[g]["loops"]], published)
    else:
        records = [record for g in sorted(results) for record in results[g]["records"]]
    drops: dict[str, int] = {}
    for result in results.values():
        _add_drops(drops, result["drops"])
    row = swarm_row(drones, schedule, tick, len(groups), seconds, records, drops, pauses, timelines)
    row["gc"] = _gc_text(gc_off)
    row["scheduling"] = sorted({results[g]["scheduling"] for g in results})
    return row


class SwarmProcessError(RuntimeError):
    """A swarm process reported an error, died or did not report in time; the message says which and why."""


def _gc_text(gc_off: bool) -> str:
    return "frozen after start-up, " + ("disabled" if gc_off else "enabled") + " during the loops"


def _fly_processes(
    groups: list[list[int]],
    policy_path: str | Path,
    drones: int,
    seconds: float,
    schedule: str,
    tick: str,
    profile: VehicleProfile,
    gc_off: bool,
    realtime_priority: int | None,
) -> dict[int, dict]:
    """Spawn one `_swarm_process` per group, start them together, and return each group's result."""
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    # Every worker forks from one server that has imported this module (numpy, onnxruntime, Zenoh) once,
    # instead of importing it again: a 16-process row then starts in a fraction of the time.
    ctx.set_forkserver_preload([__name__])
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

    def receive(kind: str, timeout_s: float) -> dict[int, dict]:
        got: dict[int, dict] = {}
        deadline = time.monotonic() + timeout_s
        while len(got) < len(groups):
            left = deadline - time.monotonic()
            if left <= 0:
                raise SwarmProcessError(f"{len(groups) - len(got)} swarm processes not {kind} within {timeout_s} s")
            try:
                message = messages.get(timeout=min(left, 1.0))
            except queue.Empty:
                dead = [w.name for w in workers if not w.is_alive() and w.exitcode not in (0, None)]
                if dead:
                    codes = ", ".join(f"{w.name} exit code {w.exitcode}" for w in workers if w.name in dead)
                    raise SwarmProcessError(f"swarm process died: {codes}") from None
                continue
            if message[0] == "error":
                raise SwarmProcessError(f"swarm process {message[1]} failed: {message[2]}")
            got[message[1]] = message[2] if len(message) > 2 else {}
        return got

    finished = False
    try:
        receive("ready", PROCESS_START_TIMEOUT_S * 2)
        start_value.value = time.monotonic() + PROCESS_GO_MARGIN_S
        go.set()
        results = receive("done", PROCESS_GO_MARGIN_S + WARMUP_S + seconds + PROCESS_START_TIMEOUT_S)
        finished = True
        return results
    finally:
        go.set()
        for worker in workers if finished else ():  # after a failure the others are not waited for
            worker.join(timeout=10.0)
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
                worker.join(timeout=5.0)
