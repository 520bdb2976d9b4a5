"""The onboard loop on its own: fake vehicle, fake peer link, a hand-driven clock.

Every safety trigger is driven through the loop and must reach the vehicle as the expected command; the
policy's bad outputs never reach it. Leadership, scheduling on absolute deadlines, the end of a flight
when the vehicle goes down, and the flight log are checked here too; the loop flying a simulated swarm over
real Zenoh is in test_closed_loop.py.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from flightstack.action import ActionSpec, action_to_velocity
from flightstack.flightlog import FlightLog, read_log
from flightstack.guidance import GuidanceConfig
from flightstack.loop import (
    PEER_POLL_S,
    DroneLoop,
    LoopConfig,
    LoopStats,
    MissionConfig,
    TickStages,
    await_tick_states,
    realtime,
    settle_heap,
)
from flightstack.peer import PeerState, awaited_peers
from flightstack.safety import Geofence, SafetyConfig, SafetyMonitor
from flightstack.shield import GAIN_PER_S, STOP_M
from flightstack.vehicle import (
    HOVER,
    LAND,
    PRECISE_WAIT_S,
    Setpoint,
    SetpointKind,
    Telemetry,
    VehicleError,
    WallClock,
)

RATE_HZ = 50.0
PERIOD_S = 1.0 / RATE_HZ
RAYS = 4
FENCE = (-4.0, 4.0, -4.0, 4.0)
ALTITUDE_M = 1.0


class ManualClock:
    """The loop's clock, moved by hand; sleep_until jumps to the deadline plus a chosen overshoot."""

    def __init__(self, t_s: float = 0.0) -> None:
        self.t_s = t_s
        self.overshoot_s: list[float] = []

    def now(self) -> float:
        return self.t_s

    async def sleep_until(self, t_s: float, precise: bool = False) -> None:
        late = self.overshoot_s.pop(0) if self.overshoot_s else 0.0
        self.t_s = max(self.t_s, t_s + late)
        await asyncio.sleep(0)


class FakeVehicle:
    def __init__(self, clock: ManualClock, position=(0.0, 0.0, ALTITUDE_M)) -> None:
        self.rays_m = np.full(RAYS, 2.0)  # the horizontal rays, counter-clockwise from the heading
        self.drone_id = 0
        self.clock = clock
        self.position = np.array(position, dtype=float)
        self.fix_frozen_at: float | None = None  # pose fixes stop arriving after this stamp
        self.has_fix = True
        self.armed = True
        self.sent: list[Setpoint] = []
        self.closed = False

    async def connect(self, timeout_s: float = 10.0) -> None: ...

    async def arm(self) -> None: ...

    async def takeoff(self, altitude_m: float, timeout_s: float = 20.0) -> None: ...

    async def send(self, setpoint: Setpoint) -> None:
        if not self.armed:
            raise VehicleError("down")
        self.sent.append(setpoint)

    def telemetry(self) -> Telemetry:
        now = self.clock.now()
        stamp = now - 0.01 if self.fix_frozen_at is None else self.fix_frozen_at
        return Telemetry(
            stamp_s=now,
            position_m=self.position.copy() if self.has_fix else None,
            position_stamp_s=stamp if self.has_fix else -np.inf,
            accel_world_m_s2=np.zeros(3),
            range_down_m=float(self.position[2]),
            rays_m=self.rays_m.copy(),
            armed=self.armed,
            in_air=self.armed,
        )

    async def land(self, timeout_s: float = 30.0) -> None: ...

    async def close(self) -> None:
        self.closed = True


class FakePeers:
    """The PeerLink surface the loop uses; `hear` delivers a state at the clock's time."""

    def __init__(self, clock: ManualClock) -> None:
        self.clock = clock
        self.states: dict[int, tuple[PeerState, float]] = {}
        self.alive: set[int] = set()
        self.published: list[PeerState] = []
        self.estop_requested = False
        self.closed = False
        self._seq: dict[int, int] = {}

    def hear(self, drone_id: int, position, role: str = "follower") -> None:
        seq = self._seq.get(drone_id, 0)
        self._seq[drone_id] = seq + 1
        state = PeerState(drone_id, self.clock.now(), seq, tuple(position), (0.0, 0.0, 0.0), role)
        self.states[drone_id] = (state, self.clock.now())
        self.alive.add(drone_id)

    def peers(self) -> dict[int, tuple[PeerState, float]]:
        return dict(self.states)

    def fresh_peers(self, max_age_s: float, now_s: float | None = None) -> dict[int, PeerState]:
        now = self.clock.now() if now_s is None else now_s
        return {i: s for i, (s, t) in self.states.items() if now - t <= max_age_s}

    def alive_peers(self) -> frozenset[int]:
        return frozenset(self.alive)

    def awaited_peers(self, tick_s: float, silent_before_s: float) -> list[int]:
        return awaited_peers(self.states, self.alive, tick_s, silent_before_s)

    def publish(self, state: PeerState) -> None:
        self.published.append(state)

    def close(self) -> bool:
        self.closed = True
        return True


class ConstantPolicy:
    def __init__(self, action) -> None:
        self.action = action
        self.calls = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        if isinstance(self.action, Exception):
            raise self.action
        return np.array([self.action], dtype=np.float32).reshape(1, -1)


def make_config(drone_id: int = 1, swarm_size: int = 3, mission: MissionConfig | None = None) -> LoopConfig:
    from flightstack.observation import ObservationSpec

    return LoopConfig(
        drone_id=drone_id,
        swarm_size=swarm_size,
        rate_hz=RATE_HZ,
        obs_spec=ObservationSpec(neighbour_slots=swarm_size - 1, rays=RAYS),
        action_spec=ActionSpec(2, 1.0, 0.5),
        geofence_m=FENCE,
        altitude_hold_m=ALTITUDE_M,
        mission=mission,
    )


def make_loop(config: LoopConfig | None = None, action=(0.5, 0.0), log: FlightLog | None = None, position=None):
    clock = ManualClock()
    vehicle = FakeVehicle(clock, position or (0.0, 0.0, ALTITUDE_M))
    peers = FakePeers(clock)
    safety = SafetyMonitor(SafetyConfig(geofence=Geofence(*FENCE, z_max=2.5)))
    loop = DroneLoop(
        config or make_config(),
        vehicle=vehicle,
        peers=peers,
        policy=ConstantPolicy(action),
        safety=safety,
        clock=clock,
        log=log,
    )
    return loop, clock, vehicle, peers


async def fly_ticks(loop: DroneLoop, clock: ManualClock, ticks: int, neighbours: dict | None = None) -> None:
    """`ticks` ticks one period apart; before each, every neighbour {id: position} is heard."""
    for _ in range(ticks):
        for i, position in (neighbours or {}).items():
            loop.peers.hear(i, position)
        await loop.tick(clock.now())
        clock.t_s += PERIOD_S


NEIGHBOURS = {0: (0.5, 0.0, ALTITUDE_M), 2: (0.0, 0.5, ALTITUDE_M)}


def test_a_nominal_tick_sends_the_policys_velocity_and_publishes_the_estimate():
    loop, clock, vehicle, peers = make_loop(action=(0.5, 0.0))
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    expected = action_to_velocity(loop.config.action_spec, np.array([0.5, 0.0]), 0.0)
    last = vehicle.sent[-1]
    assert last.kind is SetpointKind.VELOCITY
    np.testing.assert_allclose(last.velocity_m_s, expected)
    assert last.altitude_m == ALTITUDE_M
    state = peers.published[-1]
    assert (state.drone_id, state.role, state.health, state.seq) == (1, "follower", "ok", 2)
    np.testing.assert_allclose(state.position_m, vehicle.position, atol=0.05)
    assert loop.policy.calls == 3


def test_every_tick_leaves_its_split_by_stage_which_adds_up_to_its_compute_time():
    loop, clock, vehicle, _ = make_loop()
    assert loop.last_tick is None and loop.stop_reason is None
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    stages = loop.last_tick
    assert isinstance(stages, TickStages)
    assert min(stages.estimate_s, stages.neighbours_s, stages.observe_s, stages.policy_s, stages.output_s) > 0
    assert stages.compute_s == pytest.approx(loop.stats.compute_s[-1], rel=0, abs=1e-9)
    assert loop.sensed_neighbours == len(NEIGHBOURS)  # both within the sensing radius
    # a tick that ends early (the vehicle is down) records nothing and leaves the last split as it was
    vehicle.armed = False
    asyncio.run(fly_ticks(loop, clock, 1))
    assert loop.last_tick is stages and loop.stats.ticks == 3
    assert loop.stop_reason == "vehicle down: disarmed"


@pytest.mark.parametrize(
    "action",
    [(np.nan, 0.0), (1.5, 0.0), (0.2, -3.0), ((0.1, 0.1, 0.1),), RuntimeError("policy crashed")],
    ids=["nan", "above-range", "below-range", "wrong-shape", "raises"],
)
def test_a_bad_policy_output_triggers_the_monitor_and_never_reaches_the_vehicle(action):
    loop, clock, vehicle, _ = make_loop(action=action)
    asyncio.run(fly_ticks(loop, clock, 2, NEIGHBOURS))
    for setpoint in vehicle.sent:
        assert setpoint.kind is SetpointKind.POSITION
        np.testing.assert_allclose(setpoint.position_m, vehicle.position, atol=0.05)
    assert loop.safety.state.value == "hold"


def test_estop_lands_now():
    loop, clock, vehicle, peers = make_loop()
    asyncio.run(fly_ticks(loop, clock, 2, NEIGHBOURS))
    peers.estop_requested = True
    asyncio.run(fly_ticks(loop, clock, 1, NEIGHBOURS))
    assert vehicle.sent[-1] == LAND
    assert peers.published[-1].health == "failsafe"


def test_a_lost_pose_hovers_then_lands():
    loop, clock, vehicle, _ = make_loop()
    asyncio.run(fly_ticks(loop, clock, 5, NEIGHBOURS))
    vehicle.fix_frozen_at = clock.now() - 0.01
    timeout = loop.safety.config.pose_timeout_s
    asyncio.run(fly_ticks(loop, clock, round(timeout / PERIOD_S) - 2, NEIGHBOURS))
    assert vehicle.sent[-1].kind is SetpointKind.VELOCITY
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    assert vehicle.sent[-1] == HOVER
    asyncio.run(fly_ticks(loop, clock, round(loop.safety.config.hover_before_land_s / PERIOD_S) + 1, NEIGHBOURS))
    assert vehicle.sent[-1] == LAND


def test_without_a_first_pose_fix_the_drone_hovers_and_stays_silent():
    loop, clock, vehicle, peers = make_loop()
    vehicle.has_fix = False
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    assert vehicle.sent == [HOVER] * 3 and peers.published == [] and loop.policy.calls == 3
    vehicle.has_fix = True
    asyncio.run(fly_ticks(loop, clock, 1, NEIGHBOURS))
    assert vehicle.sent[-1].kind is SetpointKind.VELOCITY and len(peers.published) == 1


def test_a_diverged_estimator_hovers():
    loop, clock, vehicle, _ = make_loop()
    loop.estimator.diverged = lambda: True
    asyncio.run(fly_ticks(loop, clock, 1, NEIGHBOURS))
    assert vehicle.sent[-1] == HOVER


def test_the_geofence_stops_and_holds_inside_the_fence():
    loop, clock, vehicle, _ = make_loop(position=(3.95, 0.0, ALTITUDE_M))
    asyncio.run(fly_ticks(loop, clock, 3, {0: (3.5, 0.0, ALTITUDE_M), 2: (3.5, 0.4, ALTITUDE_M)}))
    setpoint = vehicle.sent[-1]
    assert setpoint.kind is SetpointKind.POSITION
    margin = loop.safety.config.geofence_margin_m
    assert setpoint.position_m[0] == pytest.approx(FENCE[1] - margin)


def test_silent_peers_hold_position_after_the_timeout():
    loop, clock, vehicle, _ = make_loop()
    timeout = loop.safety.config.peers_lost_timeout_s
    asyncio.run(fly_ticks(loop, clock, round(timeout / PERIOD_S) - 1))
    assert vehicle.sent[-1].kind is SetpointKind.VELOCITY
    asyncio.run(fly_ticks(loop, clock, 2))
    assert vehicle.sent[-1].kind is SetpointKind.POSITION


def test_a_follower_left_alone_takes_the_lead_and_finishes_the_mission_instead_of_holding():
    loop, clock, vehicle, _ = make_loop(make_config(drone_id=1, mission=MISSION))
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    assert not loop.is_leader
    timeout = max(loop.safety.config.peers_lost_timeout_s, MISSION.leader_timeout_s)
    asyncio.run(fly_ticks(loop, clock, round(3 * timeout / PERIOD_S)))  # everyone else gone for good
    assert loop.is_leader and loop.safety.state.value == "nominal"
    setpoint = vehicle.sent[-1]
    assert setpoint.kind is SetpointKind.VELOCITY and setpoint.velocity_m_s[0] > 0.2  # on towards (2, 0)


def test_hold_hovers_where_the_drone_is_until_the_loop_ends_and_the_monitor_still_overrides_it():
    loop, clock, vehicle, peers = make_loop()
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    assert vehicle.sent[-1].kind is SetpointKind.VELOCITY
    loop.hold("ground station lost")
    here = loop.estimator.position.copy()
    asyncio.run(fly_ticks(loop, clock, 5, NEIGHBOURS))
    held = vehicle.sent[-1]
    assert held.kind is SetpointKind.POSITION and np.allclose(held.position_m, here, atol=0.05)
    peers.estop_requested = True  # the safety monitor outranks the hold: an e-stop lands
    asyncio.run(fly_ticks(loop, clock, 1, NEIGHBOURS))
    assert vehicle.sent[-1].kind is SetpointKind.LAND


def test_a_roster_leaves_out_the_drones_that_never_fly():
    loop, clock, _, _ = make_loop(make_config(drone_id=1, swarm_size=4, mission=MISSION))
    loop.set_roster([1, 3], leader=3)
    assert loop.leader_id == 3 and loop.members == {1, 3}
    asyncio.run(fly_ticks(loop, clock, 3, {0: (0.5, 0.0, ALTITUDE_M), 3: (0.0, 0.5, ALTITUDE_M)}))
    assert loop.sensed_neighbours == 1  # drone 3; drone 0, outside the roster, is not taken as a neighbour
    with pytest.raises(ValueError, match="roster"):
        loop.set_roster([0, 2], leader=0)  # without this drone


MISSION = MissionConfig(
    waypoints_m=((2.0, 0.0, ALTITUDE_M), (2.0, 2.0, ALTITUDE_M)),
    guidance=GuidanceConfig(speed_m_s=0.3, accept_radius_m=0.3),
    leader_timeout_s=0.5,
)


def test_the_policys_velocity_towards_a_close_wall_is_held_by_the_wall_shield():
    loop, clock, vehicle, _ = make_loop(action=(1.0, 0.0))  # the policy asks for full speed ahead (east)
    vehicle.rays_m[0] = 0.2  # a wall 0.2 m ahead
    asyncio.run(fly_ticks(loop, clock, 3, NEIGHBOURS))
    assert vehicle.sent[-1].velocity_m_s[0] == pytest.approx(GAIN_PER_S * (0.2 - STOP_M))
    vehicle.rays_m[0] = 2.0  # nothing close: the policy's velocity as it is
    asyncio.run(fly_ticks(loop, clock, 1, NEIGHBOURS))
    expected = action_to_velocity(loop.config.action_spec, np.array([1.0, 0.0]), 0.0)
    np.testing.assert_allclose(vehicle.sent[-1].velocity_m_s, expected)


def test_the_leader_flies_its_waypoints_instead_of_the_policy():
    loop, clock, vehicle, peers = make_loop(make_config(drone_id=0, mission=MISSION))
    asyncio.run(fly_ticks(loop, clock, 2, {1: (-0.5, 0.0, ALTITUDE_M), 2: (0.0, -0.5, ALTITUDE_M)}))
    assert loop.policy.calls == 0
    setpoint = vehicle.sent[-1]
    assert setpoint.kind is SetpointKind.VELOCITY
    assert setpoint.velocity_m_s[0] == pytest.approx(0.3, abs=0.05)  # towards (2, 0) at the mission speed
    assert peers.published[-1].role == "leader"


def test_a_silent_leader_is_replaced_by_the_election_and_its_successor_inherits_the_waypoints():
    config = make_config(drone_id=1, mission=MISSION)
    loop, clock, vehicle, peers = make_loop(config, position=(2.0, 0.5, ALTITUDE_M))
    leader_at_first_waypoint = {0: (2.0, 0.0, ALTITUDE_M), 2: (1.4, 0.5, ALTITUDE_M)}
    asyncio.run(fly_ticks(loop, clock, 5, leader_at_first_waypoint))
    peers.states[0] = (peers.states[0][0], clock.now())  # fresh for now, but no new message
    assert loop.leader_id == 0 and loop.waypoints_reached == 1
    silent = round(MISSION.leader_timeout_s / PERIOD_S)
    asyncio.run(fly_ticks(loop, clock, silent - 1, {2: (1.4, 0.5, ALTITUDE_M)}))
    assert loop.leader_id == 0
    asyncio.run(fly_ticks(loop, clock, 2, {2: (1.4, 0.5, ALTITUDE_M)}))
    assert loop.leader_id == 1 and loop.is_leader  # lowest id of the connected drones left
    assert loop.waypoints_reached == 1
    setpoint = vehicle.sent[-1]
    assert setpoint.velocity_m_s[1] == pytest.approx(0.3, abs=0.05)  # on to the second waypoint (2, 2)
    assert peers.published[-1].role == "leader"


def test_the_successor_is_the_drone_furthest_along_the_route_and_it_resumes_from_where_it_is():
    # Drone 1 is the lowest id left, but 2 is further along the route's second leg: 2 leads on. The failed
    # leader had reached the corner's waypoint; the drones left resume the leg they stand on.
    mission = MissionConfig(
        waypoints_m=((0.0, 0.0, ALTITUDE_M), (2.0, 0.0, ALTITUDE_M), (2.0, 2.0, ALTITUDE_M)),
        guidance=GuidanceConfig(speed_m_s=0.3, accept_radius_m=0.3),
        leader_timeout_s=0.5,
    )
    behind, ahead = (0.4, 0.05, ALTITUDE_M), (1.0, 0.0, ALTITUDE_M)
    for me, position, other in ((1, behind, {2: ahead}), (2, ahead, {1: behind})):
        loop, clock, vehicle, peers = make_loop(make_config(drone_id=me, mission=mission), position=position)
        for leader_at in ((0.0, 0.0, ALTITUDE_M), (2.0, 0.0, ALTITUDE_M)):  # the leader passes both waypoints
            asyncio.run(fly_ticks(loop, clock, 8, {0: leader_at, **other}))
        assert loop.leader_id == 0 and loop.waypoints_reached == 2
        peers.states[0] = (peers.states[0][0], clock.now())  # fresh for now, but no new message
        asyncio.run(fly_ticks(loop, clock, round(mission.leader_timeout_s / PERIOD_S) + 1, other))
        assert loop.leader_id == 2, f"drone {me}'s view"
        assert loop.waypoints_reached == 1  # back on the leg to (2, 0), where the successor stands
        if me == 2:
            setpoint = vehicle.sent[-1]
            assert setpoint.velocity_m_s[0] == pytest.approx(0.3, abs=0.05)  # along the leg, not for (2, 2)
            assert peers.published[-1].role == "leader"


def test_a_follower_adopts_a_claimant_when_its_leader_says_it_follows():
    loop, clock, _, peers = make_loop(make_config(drone_id=2, mission=MISSION))
    loop.leader_id = 1  # this drone's election went another way than the swarm's
    peers.hear(0, (0.5, 0.0, ALTITUDE_M), role="leader")
    peers.hear(1, (0.0, 0.5, ALTITUDE_M), role="follower")
    asyncio.run(loop.tick(clock.now()))
    assert loop.leader_id == 0


def test_of_two_claimants_the_higher_id_steps_down():
    loop, clock, _, peers = make_loop(make_config(drone_id=1, mission=replace(MISSION, initial_leader=1)))
    peers.hear(0, (0.5, 0.0, ALTITUDE_M), role="leader")
    asyncio.run(loop.tick(clock.now()))
    assert loop.leader_id == 0 and not loop.is_leader


def test_ticks_run_on_absolute_deadlines_and_record_lateness_and_missed_ticks():
    loop, clock, _, peers = make_loop()
    for i, position in NEIGHBOURS.items():
        peers.hear(i, position)
    clock.overshoot_s = [0.0, 0.001, 0.0005, 2.5 * PERIOD_S, 0.0, 0.0002]
    stats = asyncio.run(loop.run(start_s=0.0, duration_s=10 * PERIOD_S))
    assert isinstance(stats, LoopStats)
    assert stats.missed_ticks == 2
    assert stats.ticks == 10 - 2
    assert stats.lateness_s[:3] == pytest.approx([0.0, 0.001, 0.0005])
    assert stats.lateness_s[3] == pytest.approx(0.5 * PERIOD_S)  # 2.5 periods late: two ticks skipped
    assert stats.lateness_s[5] == pytest.approx(0.0002)
    summary = stats.summary()
    assert summary["lateness"]["max_ms"] == pytest.approx(0.5 * PERIOD_S * 1e3)
    assert summary["stop_reason"] == "duration reached"
    assert all(c > 0 for c in stats.compute_s)


class GridClock(ManualClock):
    """A ManualClock that records every wake-up, and when the loop first waits to read its neighbours
    (between a deadline and deadline + read offset) lets the other drones publish this tick's states."""

    def __init__(self, t_s: float, peers_publish) -> None:
        super().__init__(t_s)
        self.wakeups: list[float] = []
        self.peers_publish = peers_publish

    async def sleep_until(self, t_s: float, precise: bool = False) -> None:
        if self.wakeups and self.wakeups[-1] < t_s < self.wakeups[-1] + PERIOD_S / 2:  # the read-offset wait
            self.peers_publish(self.wakeups[-1])
        await super().sleep_until(t_s, precise)
        self.wakeups.append(self.t_s)


def test_aligned_ticks_lie_on_the_clock_grid_publish_first_and_use_the_same_ticks_neighbour_states(tmp_path):
    offset = 0.004
    config = replace(make_config(), tick_grid=True, read_offset_s=offset)
    path = tmp_path / "drone_1.jsonl"
    order: list[tuple[str, float]] = []
    heard_seq: list[int] = []  # neighbour 0's state of each tick, published while the loop waits to read
    used_seq: list[int] = []  # neighbour 0's state each tick read
    with FlightLog(path, {"drone_id": 1}) as log:
        loop, _, _, peers = make_loop(config, log=log)

        def neighbours_publish(tick_s: float) -> None:
            for i, position in NEIGHBOURS.items():
                peers.hear(i, position)
            heard_seq.append(peers.states[0][0].seq)

        clock = GridClock(0.0137, neighbours_publish)
        loop.clock = loop.vehicle.clock = peers.clock = clock
        publish, read = peers.publish, peers.fresh_peers

        def fresh_peers(*args):
            order.append(("read", clock.now()))
            fresh = read(*args)
            used_seq.append(fresh[0].seq)
            return fresh

        peers.publish = lambda state: (order.append(("publish", clock.now())), publish(state))[1]
        peers.fresh_peers = fresh_peers
        neighbours_publish(0.0)
        stats = asyncio.run(loop.run(start_s=0.0137, duration_s=6 * PERIOD_S))
    # Deadlines on k / rate_hz, from the first grid point after the start, whatever the start.
    assert [r["deadline_s"] for r in read_log(path).ticks()] == [k / RATE_HZ for k in range(1, 7)]
    assert clock.wakeups[::2][:6] == [k / RATE_HZ for k in range(1, 7)]
    # The neighbours' states of the tick arrive during the first look (PEER_POLL_S), well before the offset:
    # the loop reads then instead of waiting for the offset.
    assert clock.wakeups[1::2][:6] == pytest.approx([k / RATE_HZ + PEER_POLL_S for k in range(1, 7)], abs=1e-12)
    # Each tick publishes its state (stamped with the tick's time) before it reads its neighbours ...
    assert [kind for kind, _ in order] == ["publish", "read"] * 6
    for (_, published_at), (_, read_at), state in zip(order[::2], order[1::2], peers.published, strict=True):
        assert read_at == pytest.approx(published_at + PEER_POLL_S) and state.stamp_s == published_at
    # ... and uses its neighbours' states of the same tick.
    assert used_seq == heard_seq[1:7]
    assert stats.ticks == 6 and stats.missed_ticks == 0
    assert loop.tracks.counters.fused == 2 * 6


def test_aligned_ticks_wait_for_a_late_neighbour_up_to_the_offset_and_not_for_a_silent_one():
    offset = 0.004
    _, clock, _, peers = make_loop(replace(make_config(), tick_grid=True, read_offset_s=offset))
    deadline = 1.0
    for silent_for, waits in ((1, offset), (3, 0.0), (0, 0.0)):  # last heard this many periods before
        clock.t_s = deadline - silent_for * PERIOD_S
        peers.hear(0, (1.0, 0.0, 1.0))
        clock.t_s = deadline
        asyncio.run(await_tick_states(peers, clock, deadline, PERIOD_S, offset))
        assert clock.now() == pytest.approx(deadline + waits), silent_for
        deadline += 1.0


def record_deadlines(loop: DroneLoop) -> list[float]:
    """The deadline of every tick the loop runs from now on, in order (the tick itself runs unchanged)."""
    seen: list[float] = []
    tick = loop.tick

    async def record(deadline_s: float, lateness_s: float = 0.0) -> None:
        seen.append(deadline_s)
        await tick(deadline_s, lateness_s)

    loop.tick = record
    return seen


def test_aligned_ticks_of_separate_loops_agree_without_a_message():
    deadlines = []
    for start in (0.0137, 0.0312):
        loop, clock, _, _ = make_loop(replace(make_config(), tick_grid=True))
        clock.t_s = start
        seen = record_deadlines(loop)
        asyncio.run(loop.run(start_s=start, duration_s=5 * PERIOD_S))
        deadlines.append(seen)
    assert deadlines[0][1:] == deadlines[1][: len(deadlines[0]) - 1]  # the same floats, one tick apart


def test_aligned_tick_options_are_checked():
    with pytest.raises(ValueError, match="read_offset_s"):
        replace(make_config(), tick_grid=True, read_offset_s=PERIOD_S)
    with pytest.raises(ValueError, match="lockstep"):
        replace(make_config(), tick_grid=True, peer_sync_timeout_s=0.1)
    config = make_config()
    assert (config.tick_grid, config.read_offset_s) == (False, 0.005)  # today's behaviour by default


def test_a_tick_phase_shifts_every_deadline_and_the_ticks_record_their_cpu_time():
    phase = 0.4 * PERIOD_S
    deadlines: dict[float, list[float]] = {}
    for shift in (0.0, phase):
        loop, _, _, peers = make_loop(replace(make_config(), tick_phase_s=shift))
        for i, position in NEIGHBOURS.items():
            peers.hear(i, position)
        seen = record_deadlines(loop)
        stats = asyncio.run(loop.run(start_s=0.0, duration_s=5 * PERIOD_S))
        deadlines[shift] = seen
        assert len(stats.cpu_s) == stats.ticks and all(0 < c for c in stats.cpu_s)
        assert stats.summary()["cpu"]["p50_ms"] > 0
    assert deadlines[0.0] == pytest.approx([k * PERIOD_S for k in range(5)])
    assert deadlines[phase] == pytest.approx([phase + k * PERIOD_S for k in range(len(deadlines[phase]))])
    for bad in (-0.001, PERIOD_S, float("nan")):
        with pytest.raises(ValueError, match="tick_phase_s"):
            replace(make_config(), tick_phase_s=bad)


def test_a_vehicle_that_goes_down_ends_the_loop_and_closes_its_links():
    loop, _, vehicle, peers = make_loop()

    async def fly() -> LoopStats:
        task = asyncio.create_task(loop.run(start_s=0.0))
        while len(vehicle.sent) < 5:
            await asyncio.sleep(0)
        vehicle.armed = False
        published_before.append(len(peers.published))
        return await asyncio.wait_for(task, 1.0)

    published_before: list[int] = []
    stats = asyncio.run(fly())
    assert stats.stop_reason == "vehicle down: disarmed"
    assert vehicle.closed and peers.closed
    assert len(peers.published) == published_before[0]  # silent from the moment it is down


def test_every_tick_is_in_the_flight_log(tmp_path):
    path = tmp_path / "drone_1.jsonl"
    with FlightLog(path, {"drone_id": 1}) as log:
        loop, clock, _, _ = make_loop(log=log, action=(0.3, 0.1))
        asyncio.run(fly_ticks(loop, clock, 4, NEIGHBOURS))
        loop.policy.action = (np.nan, 0.0)
        asyncio.run(fly_ticks(loop, clock, 1, NEIGHBOURS))
    contents = read_log(path)
    ticks = contents.ticks()
    assert [r["tick"] for r in ticks] == [0, 1, 2, 3, 4]
    first = ticks[1]
    size = loop.config.obs_spec.size
    assert len(first["observation"]) == size and first["action"] == [pytest.approx([0.3, 0.1])]
    assert first["setpoint"]["kind"] == "velocity" and first["safety"]["state"] == "nominal"
    assert first["peers"] == [0, 2] and len(first["position_m"]) == 3
    assert {"lateness_s", "compute_s", "deadline_s", "pose_age_s", "role", "leader"} <= set(first)
    bad = ticks[-1]
    assert np.isnan(bad["action"][0][0]) and bad["safety"]["causes"] == ["policy"]
    assert bad["setpoint"]["kind"] == "position"


def test_settle_heap_freezes_what_start_up_left_and_still_collects_the_flight() -> None:
    import gc

    gc.unfreeze()
    try:
        start_up = [[i] for i in range(5000)]  # tracked containers alive at the end of start-up
        assert gc.get_freeze_count() == 0
        settle_heap()
        assert gc.get_freeze_count() >= len(start_up) and gc.isenabled()
        cycle: list = []
        cycle.append(cycle)  # garbage made in flight: still found and freed
        del cycle
        assert gc.collect() >= 1
    finally:
        gc.unfreeze()


# ---------------------------------------------------------------------------------------------- wall clock


def _wait_beside_a_beat(monkeypatch, delay_s: float, precise: bool) -> tuple[float, float, list[float], list[float]]:
    """WallClock.sleep_until(now + delay_s) while another task beats every millisecond on the same event
    loop; (target, wake-up, beat times, the seconds each blocking time.sleep was asked for)."""
    blocking: list[float] = []
    real_sleep = time.sleep

    def recorded_sleep(seconds: float) -> None:
        blocking.append(seconds)
        real_sleep(seconds)

    monkeypatch.setattr(time, "sleep", recorded_sleep)

    async def main() -> tuple[float, float, list[float]]:
        beats: list[float] = []

        async def beat() -> None:
            while True:
                beats.append(time.monotonic())
                await asyncio.sleep(0.001)

        task = asyncio.create_task(beat())
        await asyncio.sleep(0)
        target = time.monotonic() + delay_s
        await WallClock().sleep_until(target, precise=precise)
        woke = time.monotonic()
        task.cancel()
        return target, woke, beats

    target, woke, beats = asyncio.run(main())
    return target, woke, beats, blocking


def test_a_precise_wait_never_wakes_early_and_blocks_only_its_last_moments(monkeypatch) -> None:
    target, woke, beats, blocking = _wait_beside_a_beat(monkeypatch, 0.03, precise=True)
    assert woke >= target
    assert len(blocking) <= 1 and all(0.0 < s <= PRECISE_WAIT_S for s in blocking)
    # The event loop kept running the other task through the asyncio part of the wait.
    assert len([b for b in beats if b < target - PRECISE_WAIT_S]) >= 5


def test_a_plain_wait_never_blocks_and_a_passed_deadline_still_yields(monkeypatch) -> None:
    target, woke, _, blocking = _wait_beside_a_beat(monkeypatch, 0.01, precise=False)
    assert woke >= target and blocking == []

    async def passed_deadline() -> list[str]:
        ran: list[str] = []
        asyncio.get_running_loop().call_soon(ran.append, "other")
        await WallClock().sleep_until(time.monotonic() - 1.0, precise=True)
        ran.append("waiter")
        return ran

    assert asyncio.run(passed_deadline()) == ["other", "waiter"]  # a late tick lets the others run first


# ---------------------------------------------------------------------------------------------- real time


def test_realtime_runs_the_thread_at_the_priority_inside_the_block_only() -> None:
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    with realtime(None) as scheduling:
        assert scheduling == "normal" and os.sched_getscheduler(0) == before[0]
    with realtime(10) as scheduling:
        inside = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    if scheduling == "SCHED_FIFO 10":
        assert inside == (os.SCHED_FIFO, 10)
    else:  # a system that refuses real-time scheduling: the block ran at the old priority and said why
        assert scheduling.startswith("normal (SCHED_FIFO 10 refused") and inside == before


@pytest.mark.parametrize("bad", [0, 99, -3, 2.5, True, "50"])
def test_realtime_refuses_a_priority_outside_its_range_by_name(bad) -> None:
    with pytest.raises(ValueError, match=r"realtime_priority: must be an integer in \[1, 98\]"), realtime(bad):
        pass


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to an unprivileged user needs root")
def test_realtime_refused_says_so_and_the_block_still_runs() -> None:
    # A real refusal: the child gives up root (and with it CAP_SYS_NICE) before asking (after its imports:
    # the interpreter's files need not be readable by the unprivileged user).
    code = (
        "import os\n"
        "from flightstack.loop import realtime\n"
        "os.setgid(65534); os.setuid(65534)\n"
        "with realtime(10) as s: print(s, os.sched_getscheduler(0) == os.SCHED_OTHER)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "normal (SCHED_FIFO 10 refused: Operation not permitted) True"
