"""The in-process simulator backend: the VehicleLink contract, lockstep and real time, telemetry from the
sensor frame, the backend's handling of every setpoint kind, and the scripted leader failure."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from flightstack.vehicle import HOVER, Setpoint, VehicleError, VehicleLink
from sim_bullet.sim_vehicles import LOCKSTEP, REALTIME, LockstepClock, SimWorld

SMALL = {"swarm.drones": 3, "episode_s": 10.0}


@pytest.fixture
def world():
    w = SimWorld("waypoints", seed=7, **SMALL)
    yield w
    w.close()


async def connect_all(world: SimWorld) -> None:
    for vehicle in world.vehicles:
        await vehicle.connect()
        await vehicle.arm()


async def fly(world: SimWorld, setpoints: dict[int, Setpoint], seconds: float) -> None:
    """Every connected vehicle sends its setpoint each tick for `seconds` of simulated time."""

    await asyncio.wait_for(
        asyncio.gather(*(pilot(world, i, setpoints.get(i, HOVER), seconds) for i in range(world.n))), 60.0
    )


async def pilot(world: SimWorld, i: int, setpoint: Setpoint, seconds: float) -> None:
    vehicle = world.vehicle(i)
    for _ in range(round(seconds / world.tick_s)):
        if vehicle.telemetry().armed:
            await vehicle.send(setpoint)
        await world.clock.sleep_until(world.clock.now() + world.tick_s)


def test_sim_vehicle_links_satisfy_the_contract(world):
    assert isinstance(world.clock, LockstepClock) and world.mode == LOCKSTEP
    for i, vehicle in enumerate(world.vehicles):
        assert isinstance(vehicle, VehicleLink) and vehicle.drone_id == i


def test_lockstep_steps_only_when_every_connected_vehicle_waits(world):
    async def scenario() -> None:
        await connect_all(world)
        clock = world.clock
        early = [asyncio.create_task(clock.sleep_until(world.tick_s)) for _ in range(world.n - 1)]
        for _ in range(10):
            await asyncio.sleep(0)
        assert world.ticks == 0 and not any(t.done() for t in early)
        await clock.sleep_until(world.tick_s)  # the last participant: the world steps, everyone wakes
        await asyncio.gather(*early)
        assert world.ticks == 1 and clock.now() == pytest.approx(world.tick_s)
        await world.vehicle(0).close()  # one fewer participant: the others alone drive the world
        await asyncio.gather(*(clock.sleep_until(3 * world.tick_s) for _ in range(world.n - 1)))
        assert world.ticks == 3

    asyncio.run(scenario())


def test_telemetry_is_the_sensor_frame_not_ground_truth(world):
    asyncio.run(connect_all(world))
    asyncio.run(fly(world, {}, 0.5))
    frame = world.sim.sensors_frame
    for i, vehicle in enumerate(world.vehicles):
        t = vehicle.telemetry()
        np.testing.assert_array_equal(t.position_m, frame.pose.pos_m[i])
        assert t.stamp_s == pytest.approx(world.clock.now())
        assert t.position_stamp_s == pytest.approx(t.stamp_s - frame.pose.age_s[i])
        assert t.position_stamp_s < t.stamp_s  # the fix arrives late
        np.testing.assert_array_equal(t.rays_m, frame.rays_m[i])
        assert t.range_down_m == frame.range_down_m[i]
        assert not np.array_equal(t.position_m, world.sim.state.pos[i])  # noisy, not the truth
        np.testing.assert_allclose(t.accel_world_m_s2, 0.0, atol=0.5)  # hovering: gravity removed
        assert t.tilt_cos == pytest.approx(1.0, abs=0.01) and t.armed and t.in_air


def test_velocity_position_hover_and_land_setpoints_fly_the_vehicle(world):
    asyncio.run(connect_all(world))
    start = [v.telemetry().position_m.copy() for v in world.vehicles]
    target = start[1] + [0.4, -0.3, 0.2]
    setpoints = {
        0: Setpoint.velocity([0.3, 0.0, 0.0], altitude_m=start[0][2]),
        1: Setpoint.hold(target),
        2: HOVER,
    }
    asyncio.run(fly(world, setpoints, 3.0))
    moved = world.vehicle(0).telemetry().position_m - start[0]
    assert moved[0] == pytest.approx(0.9, abs=0.15) and abs(moved[1]) < 0.1
    np.testing.assert_allclose(world.vehicle(1).telemetry().position_m, target, atol=0.08)
    np.testing.assert_allclose(world.vehicle(2).telemetry().position_m, start[2], atol=0.1)

    async def land() -> None:
        hovering = {i: HOVER for i in (0, 1)}

        async def others() -> None:  # the other two keep flying (and stepping the world) meanwhile
            await asyncio.gather(*(pilot(world, i, hovering[i], 6.0) for i in hovering))

        async def land_and_close() -> None:  # a vehicle that no longer waits on the clock leaves lockstep
            await world.vehicle(2).land(timeout_s=5.0)
            down.append(world.vehicle(2).telemetry())
            with pytest.raises(VehicleError, match="down"):
                await world.vehicle(2).send(HOVER)
            await world.vehicle(2).close()

        await asyncio.gather(land_and_close(), others())

    down = []
    asyncio.run(asyncio.wait_for(land(), 30.0))
    assert not down[0].armed and down[0].position_m[2] < 0.1
    assert world.core.tracker.areas[0].drones_lost == 0  # a landing is not a loss


def test_the_leader_failure_cuts_the_leaders_motors_at_the_scenarios_time():
    world = SimWorld("leader_failure", seed=11, **SMALL | {"events.leader_failure_s": [1.0, 1.5]})
    try:
        failure_tick = int(world.core.failure_tick[0])
        assert failure_tick > 0
        asyncio.run(connect_all(world))
        asyncio.run(fly(world, {}, (failure_tick - 2) * world.tick_s))
        assert world.vehicle(0).telemetry().armed
        asyncio.run(fly(world, {}, 3 * world.tick_s))
        assert not world.vehicle(0).telemetry().armed
        assert all(world.vehicle(i).telemetry().armed for i in (1, 2))
        assert world.core.tracker.areas[0].leader_failed_s == pytest.approx((failure_tick - 1) * world.tick_s)
    finally:
        world.close()


def test_the_episode_ends_with_the_environments_metrics(world):
    world = SimWorld("waypoints", seed=7, **SMALL | {"episode_s": 1.0})
    try:
        asyncio.run(connect_all(world))
        asyncio.run(fly(world, {}, 1.5))
        assert world.finished.is_set() and world.ticks >= world.episode_ticks
        metrics = world.metrics
        assert metrics["episode_s"] == pytest.approx(1.0)
        assert metrics["drones_lost"] == 0 and metrics["waypoints_total"] == 3
        assert {"formation_success", "followers_in_good_region_fraction", "min_inter_drone_m"} <= set(metrics)
    finally:
        world.close()


def test_real_time_steps_on_the_wall_clock():
    world = SimWorld("waypoints", seed=7, mode=REALTIME, **SMALL | {"episode_s": 0.5})
    try:
        world.restart_clock()
        started = time.monotonic()
        asyncio.run(asyncio.wait_for(world.run_realtime(), 5.0))
        elapsed = time.monotonic() - started
        assert world.ticks == world.episode_ticks == 24
        assert 0.45 < elapsed < 1.5
        assert world.vehicle(0).telemetry().stamp_s == pytest.approx(world.start_s + 0.5)
    finally:
        world.close()


def test_a_world_needs_a_known_mode():
    with pytest.raises(ValueError, match="mode"):
        SimWorld("waypoints", mode="fast")
