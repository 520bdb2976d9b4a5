"""The world: generated layouts, collisions reported as what they are, crashes, determinism, area isolation.

Distances to footprints are computed here independently of world.py (a box as the polygon of its four
corners), and straight-line tests use PyBullet's own ray casts through `World.cast_rays`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from flightstack.brief import BriefError, make_brief
from flightstack.profile import VehicleProfile
from flightstack.scenario import Scenario, load_scenario, scenario_path
from sim_bullet.geometry import AreaLayout, Box, Cylinder, Shape
from sim_bullet.sim import StepResult, SwarmSim
from sim_bullet.world import (
    BOUNDARY,
    DRONE,
    GROUND,
    NONE,
    OBSTACLE,
    LayoutError,
    area_origins,
    generate_layout,
)

CRASH_ON_ALL = ["ground", "obstacle", "boundary", "drone"]
SEEDS = range(6)


# -- independent footprint geometry -------------------------------------------------------------------
def box_corners(box: Box) -> np.ndarray:
    hx, hy = box.half_extents_m[:2]
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    return local @ np.array([[c, s], [-s, c]]) + np.array(box.center_m[:2])


def footprint_distances(points: np.ndarray, shape: Shape) -> np.ndarray:
    """Horizontal distances (N,) from points (N, 2) to a shape's footprint, 0 inside it."""
    points = np.atleast_2d(points)
    if isinstance(shape, Cylinder):
        return np.maximum(np.linalg.norm(points - np.array(shape.center_m[:2]), axis=1) - shape.radius_m, 0.0)
    a = box_corners(shape)  # counter-clockwise
    ab = np.roll(a, -1, axis=0) - a  # (4, 2) edges
    ap = points[:, None, :] - a[None]  # (N, 4, 2)
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    to_edge = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)
    inside = np.all(ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0] >= 0, axis=1)
    return np.where(inside, 0.0, to_edge)


def footprint_distance(point: np.ndarray, shape: Shape) -> float:
    return float(footprint_distances(point, shape)[0])


def footprint_outline(shape: Shape, count: int = 64) -> np.ndarray:
    """Points along a footprint's boundary."""
    if isinstance(shape, Cylinder):
        angle = np.linspace(0, 2 * np.pi, count, endpoint=False)
        return np.array(shape.center_m[:2]) + shape.radius_m * np.stack([np.cos(angle), np.sin(angle)], 1)
    corners = box_corners(shape)
    t = np.linspace(0, 1, count // 4, endpoint=False)[:, None]
    return np.concatenate([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True)])


def same_layout(a: AreaLayout, b: AreaLayout) -> bool:
    return a.shapes == b.shapes and np.array_equal(a.spawn_m, b.spawn_m)


def layouts_of(scenario: Scenario, seeds=SEEDS) -> list[AreaLayout]:
    origin = area_origins(scenario)[0]
    return [
        generate_layout(make_brief(scenario, seed, origin_m=tuple(origin)), 0, np.random.default_rng(seed))
        for seed in seeds
    ]


# -- generation -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["formation", "obstacles"])
def test_obstacles_keep_clearance_gap_and_stay_inside(name: str) -> None:
    scenario = load_scenario(name)
    gen = scenario.arena.obstacles
    assert gen is not None and gen.count > 0
    for layout in layouts_of(scenario):
        obstacles = [s for s in layout.shapes if s.role == "obstacle"]
        assert len(obstacles) == gen.count
        keep_clear = [np.array(w[:2]) for w in scenario.mission.waypoints_m] + list(layout.spawn_m[:, :2])
        x_min, x_max, y_min, y_max = layout.bounds_m
        for shape in obstacles:
            assert footprint_distances(np.array(keep_clear), shape).min() >= gen.clearance_m - 1e-9
            outline = footprint_outline(shape)
            assert outline[:, 0].min() >= x_min and outline[:, 0].max() <= x_max
            assert outline[:, 1].min() >= y_min and outline[:, 1].max() <= y_max
            assert gen.size_m[0] <= (shape.radius_m if isinstance(shape, Cylinder) else shape.half_extents_m[0])
        for a, b in itertools.permutations(obstacles, 2):
            assert footprint_distances(footprint_outline(a), b).min() >= gen.min_gap_m - 1e-3


@pytest.mark.parametrize("name", ["formation", "obstacles", "narrow_alley"])
def test_spawn_points_are_separated_inside_the_region_and_off_the_walls(name: str) -> None:
    scenario = load_scenario(name)
    spawn = scenario.swarm.spawn
    for layout in layouts_of(scenario):
        points = layout.spawn_m
        assert points.shape == (scenario.swarm.drones, 3)
        assert np.all(points[:, 2] == spawn.altitude_m)
        offset = np.abs(points[:, :2] - np.array(spawn.center_m))
        assert np.all(offset <= np.array(spawn.size_m) / 2 + 1e-9)
        for a, b in itertools.combinations(points[:, :2], 2):
            assert np.linalg.norm(a - b) >= spawn.min_separation_m
        for shape in layout.shapes:
            assert footprint_distances(points[:, :2], shape).min() >= spawn.min_separation_m / 2


OFF_CENTRE_ALLEY = {"center_m": [1.0, 0.7], "gap_m": 0.6, "length_m": 2.0, "wall_thickness_m": 0.08}


@pytest.mark.parametrize("alleys", [None, [OFF_CENTRE_ALLEY]], ids=["shipped", "off_centre"])
def test_block_sides_leave_only_the_alley_open(alleys: list | None) -> None:
    """narrow_alley, one drone placed 1 m west of the alley's west end, level, facing east: its forward ray
    (4 m, reaching past the alley's east end) is a straight west-to-east line at z = 1 m. Outside the gap
    it meets a wall at the alley's west end; inside the gap it meets nothing."""
    changes = {"swarm.drones": 1, "sensors.noise": False, "sensors.ray_max_range_m": 4.0}
    sim = SwarmSim("narrow_alley", **changes, **({} if alleys is None else {"arena.alleys": alleys}))
    alley = sim.scenario.arena.alleys[0]
    assert alley.block_sides
    cx, cy = alley.center_m
    west_end, east_end = cx - alley.length_m / 2, cx + alley.length_m / 2
    start_x = west_end - 1.0
    assert start_x + sim.sensors.ray_max_range_m > east_end + 0.5
    half_y = sim.scenario.arena.size_m[1] / 2
    y = np.linspace(-half_y + 0.1, half_y - 0.1, 97)
    y = y[np.abs(np.abs(y - cy) - alley.gap_m / 2) > 0.01]  # not grazing the gap's edges
    in_gap = np.abs(y - cy) < alley.gap_m / 2
    reading, kind = [], []
    for row in y:
        sim.state.pos[0] = (start_x, row, 1.0)
        sim.state.quat[0] = (0.0, 0.0, 0.0, 1.0)
        frame = sim.sense()
        reading.append(frame.rays_m[0, 0])
        kind.append(frame.ray_hit[0, 0])
    reading, kind = np.array(reading), np.array(kind)
    assert in_gap.sum() >= 5 and (~in_gap).sum() >= 80
    assert np.all(kind[~in_gap] == OBSTACLE)
    assert reading[~in_gap] == pytest.approx(np.full((~in_gap).sum(), 1.0), abs=1e-6)
    assert np.all(kind[in_gap] == NONE)
    assert np.all(reading[in_gap] == sim.sensors.ray_max_range_m)
    sim.close()


def test_impossible_obstacle_count_raises_layout_error_naming_file_and_key(
    write_scenario: Callable[..., str],
) -> None:
    path = write_scenario(**{"arena.size_m": [1.5, 1.5], "arena.obstacles": {"count": 30, "clearance_m": 0.2}})
    with pytest.raises(LayoutError) as raised:
        SwarmSim(path)
    assert path in str(raised.value) and "arena.obstacles.count" in str(raised.value)


def test_an_impossible_spawn_stops_the_simulator_naming_file_and_key(write_scenario: Callable[..., str]) -> None:
    path = write_scenario(**{"swarm.drones": 6, "swarm.spawn.size_m": [0.5, 0.5], "swarm.spawn.min_separation_m": 1.0})
    with pytest.raises(BriefError) as raised:
        SwarmSim(path)
    assert path in str(raised.value) and "swarm.spawn" in str(raised.value)


# -- collisions ----------------------------------------------------------------------------------------
def fly_until_contact(sim: SwarmSim, velocity_sp: np.ndarray, max_s: float = 4.0, altitude: float = 1.0):
    """Step until any drone reports a collision; returns that step's result and the positions before it."""
    for _ in range(round(max_s / sim.tick_s)):
        before = sim.state.pos.copy()
        result = sim.step(velocity_sp, altitude_sp=np.full(sim.count, altitude))
        if np.any(result.collision != NONE):
            return result, before
    raise AssertionError("no collision")


def assert_crashed_for_good(sim: SwarmSim, result: StepResult, drones: np.ndarray, code: int) -> None:
    assert np.all(result.collision[drones] == code)
    assert np.all(result.crashed[drones]) and not np.any(result.active[drones])
    frozen = sim.state.pos[drones].copy()
    for _ in range(20):
        later = sim.step(np.tile([1.0, 0.0, 0.0], (sim.count, 1)))
        assert not np.any(later.active[drones]) and not np.any(sim.active[drones])
        assert np.all(later.collision[drones] == NONE) and not np.any(later.crashed[drones])
        assert np.array_equal(sim.state.pos[drones], frozen)
    sim.motors_on[:] = True
    sim.step(np.zeros((sim.count, 3)))
    assert not np.any(sim.active[drones])
    sim.reset()
    assert sim.active.all()


@pytest.mark.parametrize("kind", ["cylinder", "box"])
def test_flying_into_an_obstacle_is_an_obstacle_collision(
    write_scenario: Callable[..., str], profile: VehicleProfile, kind: str
) -> None:
    sim = SwarmSim(
        write_scenario(
            **{
                "arena.size_m": [4.0, 4.0],
                "physics.crash_on": CRASH_ON_ALL,
                "arena.obstacles": {"count": 1, "kinds": [kind], "size_m": [0.2, 0.2], "clearance_m": 0.5},
            }
        )
    )
    shapes = sim.world.layouts[0].shapes
    (index,) = [i for i, s in enumerate(shapes) if s.role == "obstacle"]
    toward = np.array(shapes[index].center_m[:2]) - sim.state.pos[0, :2]
    toward /= np.linalg.norm(toward)
    result, before = fly_until_contact(sim, np.array([[*toward, 0.0]]))
    assert result.collision_other[0] == index
    radius = profile.airframe.collision_radius_m
    assert footprint_distance(sim.state.pos[0, :2], shapes[index]) <= radius
    assert footprint_distance(before[0, :2], shapes[index]) > radius - 0.002
    assert_crashed_for_good(sim, result, np.array([0]), OBSTACLE)


def test_flying_into_an_alley_wall_is_an_obstacle_collision(write_scenario: Callable[..., str]) -> None:
    """narrow_alley's geometry with one drone spawned 1 m west of the blocking wall, beside the gap."""
    data = yaml.safe_load(Path(scenario_path("narrow_alley")).read_text())
    path = write_scenario(
        data,
        **{
            "swarm.drones": 1,
            "swarm.spawn.center_m": [-2.2, 1.0],
            "swarm.spawn.size_m": [0.0, 0.0],
            "sensors.noise": False,
        },
    )
    sim = SwarmSim(path)
    result, _ = fly_until_contact(sim, np.array([[1.0, 0.0, 0.0]]))
    assert sim.layouts[0].shapes[result.collision_other[0]].role == "alley"
    assert_crashed_for_good(sim, result, np.array([0]), OBSTACLE)


def test_flying_into_the_boundary_is_a_boundary_collision(
    write_scenario: Callable[..., str], profile: VehicleProfile
) -> None:
    sim = SwarmSim(write_scenario(**{"physics.crash_on": CRASH_ON_ALL}))
    result, before = fly_until_contact(sim, np.array([[1.0, 0.0, 0.0]]))
    wall = sim.layouts[0].shapes[result.collision_other[0]]
    assert wall.role == "boundary" and wall.center_m[0] > 1.5  # the east wall
    radius = profile.airframe.collision_radius_m
    assert sim.state.pos[0, 0] >= 1.5 - radius and before[0, 0] < 1.5 - radius + 0.002
    assert_crashed_for_good(sim, result, np.array([0]), BOUNDARY)


def test_two_drones_flying_into_each_other_both_report_the_other(
    write_scenario: Callable[..., str], profile: VehicleProfile
) -> None:
    changes = {"swarm.drones": 2, "swarm.spawn.size_m": [2.0, 0.0], "swarm.spawn.min_separation_m": 0.8}
    sim = SwarmSim(write_scenario(**{"physics.crash_on": CRASH_ON_ALL, **changes}))
    toward = sim.state.pos[::-1, :2] - sim.state.pos[:, :2]
    toward /= np.linalg.norm(toward, axis=1, keepdims=True)
    result, before = fly_until_contact(sim, np.hstack([toward, np.zeros((2, 1))]))
    assert list(result.collision_other) == [1, 0]
    diameter = 2 * profile.airframe.collision_radius_m
    assert np.linalg.norm(sim.state.pos[0] - sim.state.pos[1]) <= diameter
    assert np.linalg.norm(before[0] - before[1]) > diameter - 0.004
    assert_crashed_for_good(sim, result, np.array([0, 1]), DRONE)


def test_motors_off_is_a_ground_collision(write_scenario: Callable[..., str], profile: VehicleProfile) -> None:
    sim = SwarmSim(write_scenario(**{"physics.crash_on": CRASH_ON_ALL}))
    sim.motors_on[:] = False
    result, _ = fly_until_contact(sim, np.zeros((1, 3)))
    assert result.collision_other[0] == -1
    assert sim.state.pos[0, 2] == pytest.approx(profile.airframe.rest_height_m)
    assert_crashed_for_good(sim, result, np.array([0]), GROUND)


def test_contacts_not_in_crash_on_are_reported_but_fly_on(write_scenario: Callable[..., str]) -> None:
    sim = SwarmSim(write_scenario())  # crash_on: []
    result, _ = fly_until_contact(sim, np.array([[1.0, 0.0, 0.0]]))
    assert result.collision[0] == BOUNDARY and not result.crashed[0] and result.active[0]


# -- determinism and area isolation --------------------------------------------------------------------
PHYSICS = ("pos", "vel", "quat", "omega", "rpm", "collision", "active")
READINGS = ("gyro", "accel", "pose_pos", "pose_yaw", "pose_fresh", "range_down", "rays", "uwb")
Snapshot = dict[str, np.ndarray]


def snapshot(sim: SwarmSim, result: StepResult, drones=slice(None)) -> Snapshot:
    s, f = sim.state, result.sensors
    arrays = (
        s.pos,
        s.vel,
        s.quat,
        s.omega,
        s.rpm,
        result.collision,
        result.active,
        f.gyro_rad_s,
        f.accel_m_s2,
        f.pose.pos_m,
        f.pose.yaw_rad,
        f.pose.fresh,
        f.range_down_m,
        f.rays_m,
        f.uwb_m,
    )
    return {name: np.array(a[drones], copy=True) for name, a in zip(PHYSICS + READINGS, arrays, strict=True)}


def setpoints(sim: SwarmSim, tick: int) -> np.ndarray:
    """A smooth, deterministic manoeuvre, different per drone."""
    phase = tick * sim.tick_s + np.arange(sim.count)
    return np.stack([0.4 * np.cos(phase), 0.4 * np.sin(phase), 0.1 * np.sin(2 * phase)], 1)


def run(sim: SwarmSim, ticks: int, drones=slice(None), start: int = 0) -> list[Snapshot]:
    return [snapshot(sim, sim.step(setpoints(sim, start + k)), drones) for k in range(ticks)]


def differences(a: list[Snapshot], b: list[Snapshot], names=PHYSICS + READINGS) -> list[str]:
    """'tick k: name' for every quantity that is not bit-identical (NaN equals NaN)."""
    return [
        f"tick {k}: {name}"
        for k, (ta, tb) in enumerate(zip(a, b, strict=True))
        for name in names
        if not np.array_equal(ta[name], tb[name], equal_nan=True)
    ]


OBSTACLES_2X3 = {"areas": 2, "swarm.drones": 3, "sensors.uwb": True}


@pytest.mark.slow
def test_same_seed_is_bit_identical_and_another_seed_is_not() -> None:
    first = SwarmSim("obstacles", seed=11, **OBSTACLES_2X3)
    second = SwarmSim("obstacles", seed=11, **OBSTACLES_2X3)
    other = SwarmSim("obstacles", seed=12, **OBSTACLES_2X3)
    assert all(same_layout(x, y) for x, y in zip(first.layouts, second.layouts, strict=True))
    assert not any(same_layout(x, y) for x, y in zip(first.layouts, other.layouts, strict=True))
    a, b, c = run(first, 60), run(second, 60), run(other, 60)
    assert differences(a, b) == []
    for name in ("pos", "gyro", "pose_pos", "rays"):
        assert not np.array_equal(a[-1][name], c[-1][name])


@pytest.mark.slow
@pytest.mark.parametrize("new_seed", [11, 12])
def test_reset_with_a_seed_reproduces_a_fresh_simulator_with_that_seed(new_seed: int) -> None:
    """After flying, `reset(seed)` must give the layouts, flight and readings of `SwarmSim(seed=seed)`."""
    used = SwarmSim("obstacles", seed=11, **OBSTACLES_2X3)
    run(used, 30)
    used.reset(new_seed)
    fresh = SwarmSim("obstacles", seed=new_seed, **OBSTACLES_2X3)
    assert all(same_layout(x, y) for x, y in zip(used.layouts, fresh.layouts, strict=True))
    assert differences(run(used, 30), run(fresh, 30)) == []


def test_reset_areas_regenerates_only_that_area() -> None:
    sim = SwarmSim("obstacles", seed=5, **OBSTACLES_2X3)
    run(sim, 40)
    area0, area1 = sim.layouts
    state0 = [a[:3].copy() for a in (sim.state.pos, sim.state.vel, sim.state.quat, sim.state.rpm)]
    sim.reset_areas([1])
    new0, new1 = sim.layouts
    assert same_layout(new0, area0)
    assert [s for s in new1.shapes if s.role == "obstacle"] != [s for s in area1.shapes if s.role == "obstacle"]
    assert [s for s in new1.shapes if s.role != "obstacle"] == [s for s in area1.shapes if s.role != "obstacle"]
    assert not np.array_equal(new1.spawn_m, area1.spawn_m)
    assert np.array_equal(sim.state.pos[3:], new1.spawn_m)
    for before, now in zip(state0, (sim.state.pos, sim.state.vel, sim.state.quat, sim.state.rpm), strict=True):
        assert np.array_equal(before, now[:3])
    # PyBullet holds the new obstacles, not the old ones: a drone put at a new obstacle's centre touches
    # it, a drone put at an old one's centre (clear of the new ones) touches nothing.
    new_index = next(i for i, s in enumerate(new1.shapes) if s.role == "obstacle")
    gone = next(
        s
        for s in area1.shapes
        if s.role == "obstacle"
        and all(footprint_distance(np.array(s.center_m[:2]), t) > 0.2 for t in new1.shapes if t.role == "obstacle")
    )
    sim.state.pos[3] = (*new1.shapes[new_index].center_m[:2], 1.0)
    sim.state.pos[4] = (*gone.center_m[:2], 1.0)
    result = sim.step(np.zeros((sim.count, 3)), altitude_sp=np.full(sim.count, 1.0))
    assert result.collision[3] == OBSTACLE and result.collision_other[3] == new_index
    assert result.collision[4] == NONE


@pytest.mark.slow
def test_reset_areas_leaves_the_other_areas_flight_untouched() -> None:
    """Area 0's physics after area 1 is reset mid-run equals a run without that reset, bit for bit."""
    reset = SwarmSim("obstacles", seed=5, **OBSTACLES_2X3)
    plain = SwarmSim("obstacles", seed=5, **OBSTACLES_2X3)
    run(reset, 40), run(plain, 40)
    reset.reset_areas([1])
    after_reset = run(reset, 40, slice(0, 3), start=40)
    without = run(plain, 40, slice(0, 3), start=40)
    assert differences(after_reset, without, PHYSICS) == []


@pytest.mark.slow
def test_reset_areas_leaves_the_other_areas_sensor_readings_untouched() -> None:
    """sim.py promises that a reset in one area never changes another area's random numbers: area 0's
    sensor readings after area 1 is reset must equal those of a run without the reset, bit for bit."""
    reset = SwarmSim("obstacles", seed=5, **OBSTACLES_2X3)
    plain = SwarmSim("obstacles", seed=5, **OBSTACLES_2X3)
    run(reset, 40), run(plain, 40)
    reset.reset_areas([1])
    assert differences(run(reset, 20, slice(0, 3), start=40), run(plain, 20, slice(0, 3), start=40), READINGS) == []


@pytest.mark.slow
def test_a_crash_in_one_area_does_not_disturb_another() -> None:
    """Two sims, same seed, 2 areas of 3: in one, area 1's drones fly east into the wall and crash."""
    quiet = SwarmSim("formation", seed=2, **{"areas": 2, "swarm.drones": 3, "sensors.uwb": True})
    crash = SwarmSim("formation", seed=2, **{"areas": 2, "swarm.drones": 3, "sensors.uwb": True})
    hover = np.zeros((6, 3))
    east = hover.copy()
    east[3:, 0] = 2.0
    altitude = np.full(6, 1.0)
    a, b = [], []
    for _ in range(round(5.0 / quiet.tick_s)):
        a.append(snapshot(quiet, quiet.step(hover, altitude_sp=altitude), slice(0, 3)))
        b.append(snapshot(crash, crash.step(east, altitude_sp=altitude), slice(0, 3)))
    assert not crash.active[3:].any() and quiet.active.all()
    assert differences(a, b) == []
