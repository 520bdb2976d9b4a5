"""Time across machines: the clock estimator on its own, the test clock with an offset and a drift, and drones
whose clocks differ by seconds and 100 ppm measuring them over real Zenoh sessions on loopback, then flying
aligned loops that start together and see their neighbours' states as old as drones on one clock do."""

from __future__ import annotations

import asyncio
import statistics
import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from flightstack.estimation import NeighbourTracks
from flightstack.ground.station import GroundStation
from flightstack.loop import DroneLoop
from flightstack.onboard import ControlLink
from flightstack.peer import PeerLink, zenoh_config
from flightstack.ports import free_ports
from flightstack.safety import Geofence, SafetyConfig, SafetyMonitor
from flightstack.timesync import LOCK_SAMPLES, SHARED, ClockSync, TimeSample
from flightstack.vehicle import WallClock
from tests.flightstack.test_loop import FENCE, ConstantPolicy, FakeVehicle, make_config
from tests.support import wait_for

SWARM = "timesync"
SKEWS = ((5.0, 100.0), (-3.0, -100.0))
"""(offset s, drift ppm) of drone 0's and drone 1's clocks against the ground station's."""


def exchange(offset_s: float, drift: float, at_s: float, out_s: float, back_s: float, busy_s: float = 2e-5):
    """One clock exchange started at true time at_s by a drone whose clock reads offset + (1 + drift) * true,
    the query taking out_s and the reply back_s; the ground station's clock is the true time."""

    def local(true_s: float) -> float:
        return offset_s + (1.0 + drift) * true_s

    t2 = at_s + out_s
    return TimeSample(local(at_s), t2, t2 + busy_s, local(t2 + busy_s + back_s))


def true_offset(offset_s: float, drift: float, local_s: float) -> float:
    """Timebase minus drone clock at local_s."""
    return (local_s - offset_s) / (1.0 + drift) - local_s


def test_the_estimate_finds_offset_and_drift_through_asymmetric_and_queued_exchanges_and_bounds_its_error():
    rng = np.random.default_rng(3)
    offset_s, drift = 7.25, 100e-6
    sync = ClockSync()
    for k in range(60):  # 30 s at the onboard period, a few exchanges queued for 20 ms one way
        out_s, back_s = rng.uniform(5e-5, 1e-3, 2)
        if k % 7 == 3:
            out_s += 0.02
        assert sync.add(exchange(offset_s, drift, 100.0 + 0.5 * k, out_s, back_s))
    estimate = sync.estimate
    assert estimate is not None and sync.locked
    for local_s in (estimate.at_local_s, estimate.at_local_s + 5.0):
        error_s = abs(sync.to_reference(local_s) - local_s - true_offset(offset_s, drift, local_s))
        assert error_s <= sync.bound_s(local_s)  # the bound holds ...
        assert sync.bound_s(local_s) < 1e-3  # ... and is tight
    assert abs(estimate.drift + drift / (1.0 + drift)) < 20e-6  # the timebase runs 100 ppm slow against it
    assert abs(sync.to_local(sync.to_reference(123.0)) - 123.0) < 1e-9


def test_before_the_first_exchange_nothing_converts():
    with pytest.raises(RuntimeError, match="not been measured"):
        ClockSync().to_reference(1.0)


def test_a_locked_estimate_refuses_a_shifted_answer_and_a_slow_one():
    sync = ClockSync()
    for k in range(LOCK_SAMPLES + 3):
        sync.add(exchange(-40.0, 0.0, 10.0 + 0.1 * k, 2e-4, 2e-4))
    before = sync.to_reference(20.0)
    forged = exchange(-40.0, 0.0, 12.0, 2e-4, 2e-4)
    forged = replace(forged, t2=forged.t2 + 0.5, t3=forged.t3 + 0.5)  # a forger half a second ahead
    assert not sync.add(forged)
    assert not sync.add(exchange(-40.0, 0.0, 12.1, 0.2, 2e-4))
    assert sync.refused() == {"inconsistent": 1, "slow": 1}
    assert sync.to_reference(20.0) == before


def test_the_test_clock_runs_offset_and_drifted_and_sleeps_until_its_own_time():
    clock = WallClock(offset_s=5.0, drift_ppm=1000.0)
    base = time.monotonic()
    assert abs(clock.now() - (5.0 + 1.001 * base)) < 1e-3
    target = clock.now() + 0.02
    asyncio.run(clock.sleep_until(target, precise=True))
    assert clock.now() >= target
    assert WallClock().now() <= time.monotonic()


# ---------------------------------------------------------------- over real Zenoh sessions
@pytest.fixture
def ground() -> Iterator[tuple[GroundStation, str]]:
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    station = GroundStation(endpoint, SWARM)
    yield station, endpoint
    station.close()


def measured(endpoint: str, drone_id: int, clock: WallClock) -> ControlLink:
    link = ControlLink(SWARM, drone_id, endpoint, clock=clock.now)

    def locked() -> bool:
        link.exchange()
        time.sleep(0.01)
        return link.sync.locked

    wait_for(locked, timeout_s=5.0)
    return link


def test_drones_with_clocks_of_their_own_measure_the_ground_stations_clock_within_their_bound(ground):
    _, endpoint = ground
    clocks = [WallClock(offset, ppm) for offset, ppm in SKEWS]
    links = [measured(endpoint, i, clock) for i, clock in enumerate(clocks)]
    try:
        for link, clock in zip(links, clocks, strict=True):
            local_s = clock.now()
            error_s = abs(link.sync.to_reference(local_s) - time.monotonic())
            assert error_s <= link.sync.bound_s(local_s) + 1e-4  # the reading itself took a moment
            assert link.sync.bound_s(local_s) < 0.005
            assert link.sync.refused() == {}
    finally:
        for link in links:
            link.close()


def test_a_round_whose_replies_disagree_is_refused_and_moves_nothing(ground):
    # A second replier answers a query only where it is routed to (a router between the drone and the
    # ground station); the round's bookkeeping is driven here directly, with the ground station's answer
    # and a forger's two seconds ahead.
    from flightstack.control import TimeReply

    _, endpoint = ground
    clock = WallClock(*SKEWS[0])
    link = measured(endpoint, 0, clock)
    try:
        before = link.sync.estimate
        sent_s = clock.now()
        truth_s = time.monotonic()
        replies = [(clock.now(), TimeReply(7, truth_s, truth_s)), (clock.now(), TimeReply(7, truth_s + 2, truth_s + 2))]
        link._rounds[7] = (sent_s, replies)
        link._end_round(7)
        assert link.sync.refused() == {"conflict": 1} and link.sync.estimate is before
    finally:
        link.close()


class RecordingTracks(NeighbourTracks):
    """The loop's neighbour tracks, recording each fused message's age on the receiving drone's clock."""

    def __init__(self) -> None:
        super().__init__()
        self.ages_s: list[float] = []

    def update_many(self, messages, now_s: float) -> int:
        messages = list(messages)
        self.ages_s += [now_s - m.stamp_s for m in messages]
        return super().update_many(messages, now_s)


async def fly_aligned(endpoint: str, skews) -> tuple[list[list[float]], list[list[float]]]:
    """Two drones' aligned loops for 1 s from a common start 0.3 s ahead on the ground station's clock:
    each drone's tick deadlines on the true (monotonic) clock, and the neighbour ages each recorded."""
    clocks = [WallClock(offset, ppm) for offset, ppm in skews]
    controls = [measured(endpoint, i, clock) for i, clock in enumerate(clocks)]
    ports = free_ports(2)
    endpoints = [f"tcp/127.0.0.1:{port}" for port in ports]
    configs = [zenoh_config(endpoints[i : i + 1], endpoints[:i], lease_ms=500) for i in range(2)]
    links = [PeerLink(SWARM, i, configs[i], clock=clocks[i].now) for i in range(2)]
    for link in links:
        link.start()
    wait_for(lambda: all(link.alive_peers() for link in links))
    tracks = [RecordingTracks() for _ in range(2)]
    loops = [
        DroneLoop(
            replace(make_config(i, 2), tick_grid=True),
            vehicle=FakeVehicle(clocks[i]),  # type: ignore[arg-type]
            peers=links[i],
            policy=ConstantPolicy((0.0, 0.0)),
            safety=SafetyMonitor(SafetyConfig(geofence=Geofence(*FENCE, z_max=2.5))),
            clock=clocks[i],
            tracks=tracks[i],
            timebase=controls[i].sync,
        )
        for i in range(2)
    ]
    deadlines: list[list[float]] = [[], []]
    for i, loop in enumerate(loops):
        tick, clock = loop.tick, clocks[i]

        async def record(deadline_s: float, lateness_s: float = 0.0, tick=tick, clock=clock, i=i) -> None:
            deadlines[i].append((deadline_s - clock.offset_s) / (1.0 + clock.drift_ppm * 1e-6))
            await tick(deadline_s, lateness_s)

        loop.tick = record  # type: ignore[method-assign]

    async def keep_measuring() -> None:
        while True:
            for control in controls:
                control.exchange()
            await asyncio.sleep(0.1)

    measuring = asyncio.create_task(keep_measuring())
    start_s = time.monotonic() + 0.3  # the go's start, on the ground station's clock
    try:
        await asyncio.gather(*(loop.run(start_s=start_s, duration_s=1.0) for loop in loops))
    finally:
        measuring.cancel()
        await asyncio.gather(measuring, return_exceptions=True)
        for control in controls:
            control.close()
    return deadlines, [t.ages_s for t in tracks]


@pytest.mark.slow
def test_drones_on_clocks_seconds_and_100_ppm_apart_tick_together_and_age_their_neighbours_as_on_one_clock(ground):
    _, endpoint = ground
    skewed_deadlines, skewed_ages = asyncio.run(fly_aligned(endpoint, SKEWS))
    _, shared_ages = asyncio.run(fly_aligned(endpoint, ((0.0, 0.0), (0.0, 0.0))))
    first, second = skewed_deadlines
    assert len(first) == len(second) >= 45  # the same ticks, 50 Hz for 1 s
    assert max(abs(a - b) for a, b in zip(first, second, strict=True)) < 1e-3  # the same instants
    for skewed, shared in zip(skewed_ages, shared_ages, strict=True):
        assert len(skewed) > 30 and len(shared) > 30
        assert abs(statistics.median(skewed)) < 0.02  # a tick start against the neighbour's tick start
        assert abs(statistics.median(skewed) - statistics.median(shared)) < 0.002
    assert SHARED.to_local(1.5) == 1.5
