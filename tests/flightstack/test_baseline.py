"""The flocking baseline on hand-built situations, observed through `flightstack.observation` exactly as a
policy would see them. Expected actions are worked out from the FlockingGains defaults (separation 0.4 m/s,
cohesion 0.8 /s, obstacle and boundary 0.4 m/s with 0.3 m margins, leader 0.8 /s to 0.6 m, feed-forward
0.3 m/s, limit 0.8 m/s), zones 0.15 / 0.3 / 0.6 / 2 m (desired spacing 0.45 m) and a 1 m/s action."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.action import ActionSpec, action_to_velocity
from flightstack.baseline import FlockingBaseline, FlockingGains
from flightstack.observation import ObservationInputs, ObservationSpec, build_observations, decode
from flightstack.zones import ZoneRadii

ZONES = ZoneRadii(too_close_m=0.15, good_inner_m=0.3, good_outer_m=0.6, sense_m=2.0)
SPEC = ObservationSpec(neighbour_slots=3, rays=8, slot_policy="random-slots", sense_m=ZONES.sense_m)
ACTION = ActionSpec()
# The hand-computed numbers below use these gains; the rendezvous term is tested on its own.
GAINS = FlockingGains(obstacle_gain_m_s=0.4, obstacle_margin_m=0.3, rendezvous_gain_per_s=0.0, search_speed_m_s=0.0)
BASELINE = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, GAINS)
FAR_FENCE = (-50.0, 50.0, -50.0, 50.0)  # geofence sides farther than sensing: boundary reads 1


def observe(
    positions,
    velocities=None,
    yaw=None,
    rays_m=None,
    leader: int = -1,
    waypoint=(0.0, 0.0, 1.0),
    geofence=FAR_FENCE,
    spec: ObservationSpec = SPEC,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Observations (N, size) of one group of drones at these positions (N, 2 or 3), and their yaws (N,)."""
    positions = np.asarray(positions, dtype=float)
    drones = len(positions)
    pos = np.zeros((1, drones, 3))
    pos[0, :, : positions.shape[1]] = positions
    if positions.shape[1] == 2:
        pos[0, :, 2] = 1.0
    vel = np.zeros((1, drones, 3))
    if velocities is not None:
        velocities = np.asarray(velocities, dtype=float)
        vel[0, :, : velocities.shape[1]] = velocities
    yaw_rad = np.zeros(drones) if yaw is None else np.broadcast_to(np.asarray(yaw, dtype=float), (drones,))
    rays = np.full((1, drones, spec.rays), np.inf) if rays_m is None else np.asarray(rays_m, dtype=float)[None]
    role = np.zeros((1, drones), dtype=int)
    if leader >= 0:
        role[0, leader] = 1
    inputs = ObservationInputs(
        pos_m=pos,
        vel_m_s=vel,
        yaw_rad=yaw_rad[None].copy(),
        alive=np.ones((1, drones), dtype=bool),
        rays_m=rays,
        geofence_m=np.array([geofence], dtype=float),
        sensed_counts=np.zeros((1, drones, 3), dtype=int),
        leader=np.array([leader]),
        leader_waypoint_m=np.array([waypoint], dtype=float),
        role=role,
    )
    return build_observations(spec, inputs, np.random.default_rng(seed))[0], yaw_rad


def test_desired_spacing_is_the_middle_of_the_good_region() -> None:
    assert BASELINE.desired_spacing_m == pytest.approx(0.45)
    assert BASELINE.too_close_m == 0.15
    with pytest.raises(ValueError, match="too_close_m"):
        FlockingBaseline(SPEC, ACTION, desired_spacing_m=0.1, too_close_m=0.15)
    with pytest.raises(ValueError, match="separation_gain_m_s"):
        FlockingGains(separation_gain_m_s=-1.0)
    short_rays = ObservationSpec(neighbour_slots=3, rays=8, ray_range_m=0.3)  # a margin ray would read "nothing"
    with pytest.raises(ValueError, match="obstacle_margin_m"):
        FlockingBaseline.from_zones(short_rays, ACTION, ZONES)
    with pytest.raises(ValueError, match="boundary_margin_m"):
        FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(boundary_margin_m=2.0))


def test_drones_too_close_are_pushed_apart_more_steeply_as_they_close_in() -> None:
    # 0.35 m apart: clearance 0.2 of 0.3 -> 0.4 * (0.3 / 0.2 - 1) = 0.2 m/s; at 0.30 m: 0.4 m/s; at 0.25 m:
    # 0.8 m/s, the limit. Faster than linear: each 5 cm closer doubles the push.
    for gap_m, push in ((0.35, 0.2), (0.30, 0.4), (0.25, 0.8)):
        obs, _ = observe([[0.0, 0.0], [gap_m, 0.0]])
        np.testing.assert_allclose(BASELINE(obs), [[-push, 0.0], [push, 0.0]], atol=1e-5)


def test_drones_far_apart_are_pulled_together() -> None:
    # 1.2 m apart: 0.8 /s * (1.2 - 0.45) m = 0.6 m/s towards each other, along the diagonal.
    offset = 1.2 * np.array([0.6, 0.8])
    obs, _ = observe([[0.0, 0.0], offset])
    np.testing.assert_allclose(BASELINE(obs), [0.6 * np.array([0.6, 0.8]), -0.6 * np.array([0.6, 0.8])], atol=1e-5)


def test_cohesion_is_averaged_and_separation_summed_over_neighbours() -> None:
    # Two neighbours 1.2 m ahead on either side of the x axis pull with the mean of their pulls: 0.6 m/s
    # times cos(angle) along x. Two neighbours 0.30 m away on both sides push 0.4 m/s each, and cancel.
    half_angle = np.arctan2(0.3, 1.2)
    spots = 1.2 * np.array([[np.cos(half_angle), np.sin(half_angle)], [np.cos(half_angle), -np.sin(half_angle)]])
    obs, _ = observe([[0.0, 0.0], *spots])
    np.testing.assert_allclose(BASELINE(obs)[0], [0.6 * np.cos(half_angle), 0.0], atol=1e-5)
    obs, _ = observe([[0.0, 0.0], [0.0, 0.3], [0.3, 0.0]])
    np.testing.assert_allclose(BASELINE(obs)[0], [-0.4, -0.4], atol=1e-5)


def test_at_the_desired_spacing_the_pair_term_vanishes() -> None:
    obs, _ = observe([[0.0, 0.0], [0.45, 0.0], [0.0, -0.45]])
    np.testing.assert_allclose(BASELINE(obs)[0], [0.0, 0.0], atol=1e-5)
    obs, _ = observe([[0.0, 0.0], [0.45 * np.cos(1.0), 0.45 * np.sin(1.0)]], yaw=0.7)
    np.testing.assert_allclose(BASELINE(obs), np.zeros((2, 2)), atol=1e-5)


def test_alignment_matches_a_share_of_the_neighbours_velocity() -> None:
    # At the desired spacing, the neighbour flies 0.5 m/s north and this drone hovers: 0.3 * 0.5 m/s north.
    obs, _ = observe([[0.0, 0.0], [0.45, 0.0]], velocities=[[0.0, 0.0], [0.0, 0.5]])
    np.testing.assert_allclose(BASELINE(obs)[0], [0.0, 0.15], atol=1e-5)
    # The drone flying north is told its neighbour's velocity, times 0.3: zero, slow down.
    np.testing.assert_allclose(BASELINE(obs)[1], [0.0, 0.0], atol=1e-5)


def test_an_obstacle_ray_close_in_front_pushes_backwards() -> None:
    rays = np.full((1, SPEC.rays), np.inf)
    rays[0, 0] = 0.1  # ray 0 is forward: 0.4 * (0.3 / 0.1 - 1) = 0.8 m/s back
    for yaw in (0.0, 2.0):
        obs, yaws = observe([[0.0, 0.0]], yaw=yaw, rays_m=rays)
        action = BASELINE(obs)
        np.testing.assert_allclose(action, [[-0.8, 0.0]], atol=1e-5)
        world = action_to_velocity(ACTION, action, yaws)
        np.testing.assert_allclose(world[0, :2], [-0.8 * np.cos(yaw), -0.8 * np.sin(yaw)], atol=1e-5)
    rays[0, 0] = 0.2  # farther: 0.4 * (1.5 - 1) = 0.2 m/s; beyond the margin nothing
    np.testing.assert_allclose(BASELINE(observe([[0.0, 0.0]], rays_m=rays)[0]), [[-0.2, 0.0]], atol=1e-5)
    rays[0, 0] = 0.35
    np.testing.assert_allclose(BASELINE(observe([[0.0, 0.0]], rays_m=rays)[0]), [[0.0, 0.0]], atol=1e-6)


def test_walls_on_both_sides_of_an_alley_cancel_and_a_corner_pushes_out_of_it() -> None:
    rays = np.full((1, SPEC.rays), np.inf)
    rays[0, [2, 6]] = 0.2  # left and right (90 and 270 degrees) at the same range
    np.testing.assert_allclose(BASELINE(observe([[0.0, 0.0]], rays_m=rays)[0]), [[0.0, 0.0]], atol=1e-6)
    rays[0, 6] = np.inf
    rays[0, 0] = 0.2  # front and left: back and to the right, each half of 0.2 m/s (mean over the two rays)
    np.testing.assert_allclose(BASELINE(observe([[0.0, 0.0]], rays_m=rays)[0]), [[-0.1, -0.1]], atol=1e-5)


def test_the_geofence_pushes_inwards_in_world_axes_whatever_the_heading() -> None:
    fence = (-1.0, 1.0, -1.0, 1.0)
    for yaw in (0.0, np.pi / 2, 2.5):
        # 0.1 m from the east side: 0.4 * (0.3 / 0.1 - 1) = 0.8 m/s west.
        obs, yaws = observe([[0.9, 0.0]], yaw=yaw, geofence=fence)
        world = action_to_velocity(ACTION, BASELINE(obs), yaws)
        np.testing.assert_allclose(world[0, :2], [-0.8, 0.0], atol=1e-5)
        # In the south-west corner, 0.2 m from both sides: 0.2 m/s north and 0.2 m/s east.
        obs, yaws = observe([[-0.8, -0.8]], yaw=yaw, geofence=fence)
        world = action_to_velocity(ACTION, BASELINE(obs), yaws)
        np.testing.assert_allclose(world[0, :2], [0.2, 0.2], atol=1e-5)


def test_a_follower_far_from_the_leader_moves_towards_it() -> None:
    # Leader 3 m away (beyond sensing: not a neighbour, its vector saturates at 2 m): pull 0.8 * (2 - 0.6)
    # plus feed-forward 0.3 towards its waypoint (at the leader), over the 0.8 m/s limit.
    direction = np.array([0.8, -0.6])
    obs, _ = observe([[0.0, 0.0], 3.0 * direction], leader=1, waypoint=(2.4, -1.8, 1.0))
    action = BASELINE(obs)
    np.testing.assert_allclose(action[0], 0.8 * direction, atol=1e-5)
    # The leader itself knows no leader: its (overridden) action has no leader term, and a follower
    # without a known leader has none either.
    np.testing.assert_allclose(action[1], [0.0, 0.0], atol=1e-6)
    obs, _ = observe([[0.0, 0.0], 3.0 * direction], leader=-1)
    np.testing.assert_allclose(BASELINE(obs), np.zeros((2, 2)), atol=1e-6)
    # Hand-edited: the same leader vector with the flag cleared, or read by a drone whose role is leader.
    obs, _ = observe([[0.0, 0.0], 3.0 * direction], leader=1, waypoint=(2.4, -1.8, 1.0))
    unknown, as_leader = obs[:1].copy(), obs[:1].copy()
    decode(SPEC, unknown)["leader_known"][...] = 0.0  # decode's blocks are views: this writes `unknown`
    decode(SPEC, as_leader)["role"][...] = [0.0, 1.0]
    np.testing.assert_allclose(BASELINE(unknown), [[0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(BASELINE(as_leader), [[0.0, 0.0]], atol=1e-6)


def test_within_the_standoff_a_follower_only_feeds_forward_along_the_leader_course() -> None:
    # Leader 0.45 m east (desired spacing, inside the 0.6 m standoff), its waypoint 2 m north of the
    # follower: feed-forward 0.3 m/s along the leader's course (waypoint minus leader), the same for every
    # follower; when the leader is within the 0.5 m fade of its waypoint the speed falls linearly.
    obs, _ = observe([[0.0, 0.0], [0.45, 0.0]], leader=1, waypoint=(0.0, 2.0, 1.0))
    course = np.array([-0.45, 2.0])
    np.testing.assert_allclose(BASELINE(obs)[0], 0.3 * course / np.linalg.norm(course), atol=1e-5)
    obs, _ = observe([[0.0, 0.0], [0.45, 0.0]], leader=1, waypoint=(0.45, 0.25, 1.0))
    np.testing.assert_allclose(BASELINE(obs)[0], [0.0, 0.3 * 0.25 / 0.5], atol=1e-5)


def test_without_a_leader_drones_are_drawn_towards_the_geofence_centre() -> None:
    """Groups out of each other's sensing range meet at the centre; a follower of a leader is not drawn."""
    baseline = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(rendezvous_gain_per_s=0.25))
    fence = (-1.5, 1.5, -1.5, 1.5)  # 3 m square: every side within sensing, none within the margin
    lone, _ = observe([[-0.5, 0.4]], geofence=fence)
    world = action_to_velocity(ACTION, baseline(lone), np.zeros(1))
    assert world[0, 0] > 0 and world[0, 1] < 0  # towards the centre, from the west-north quadrant
    obs, _ = observe([[-0.5, 0.4], [-0.05, 0.4]], leader=1, waypoint=(-0.05, 0.4, 1.0), geofence=fence)
    follower = baseline(obs)[0]
    reference = BASELINE(obs)[0]
    np.testing.assert_allclose(follower, reference, atol=1e-6)


def test_empty_slots_contribute_nothing_whatever_they_hold() -> None:
    obs, _ = observe([[0.0, 0.0], [0.3, 0.0]], velocities=[[0.1, 0.0], [0.0, 0.2]])
    expected = BASELINE(obs)
    blocks = decode(SPEC, obs)  # views into obs: writing them writes the observation
    empty = blocks["neighbour_mask"] < 0.5
    assert empty.sum() == 4  # two drones, one neighbour each in three slots
    rng = np.random.default_rng(5)
    blocks["neighbour_position"][empty] = rng.uniform(-1.0, 1.0, (4, 2))
    blocks["neighbour_velocity"][empty] = rng.uniform(-1.0, 1.0, (4, 2))
    np.testing.assert_array_equal(BASELINE(obs), expected)
    blocks["neighbour_position"][empty] = np.nan  # an onboard assembler may mark unknowns so
    blocks["neighbour_velocity"][empty] = np.nan
    np.testing.assert_array_equal(BASELINE(obs), expected)
    lone, _ = observe([[0.0, 0.0]])
    blocks = decode(SPEC, lone)
    blocks["neighbour_position"][...] = 0.05  # garbage at 0.1 m in every (empty) slot
    np.testing.assert_array_equal(BASELINE(lone), [[0.0, 0.0]])


def test_actions_are_float32_in_range_for_any_observation() -> None:
    rng = np.random.default_rng(0)
    for dims, max_speed in ((2, 1.0), (3, 0.5)):
        spec = ObservationSpec(neighbour_slots=5, rays=12, dims=dims)
        baseline = FlockingBaseline.from_zones(spec, ActionSpec(dims=dims, max_speed_xy_m_s=max_speed), ZONES)
        obs = rng.uniform(-1.0, 1.0, (2000, spec.size))
        blocks = decode(spec, obs)
        for name in ("neighbour_mask", "leader_known", "role"):
            blocks[name][...] = rng.integers(0, 2, blocks[name].shape)
        blocks["rays"][...] = rng.uniform(0.0, 1.0, blocks["rays"].shape) ** 4  # many close, some zero
        blocks["boundary"][...] = rng.uniform(0.0, 1.0, blocks["boundary"].shape) ** 4
        blocks["rays"][:50] = 0.0
        blocks["neighbour_position"][:50] = 0.0  # contact: neighbours at zero distance
        action = baseline(obs)
        assert action.dtype == np.float32 and action.shape == (2000, dims)
        assert np.isfinite(action).all() and np.abs(action).max() <= 1.0
        # The horizontal speed limit is 0.8 m/s or the action's maximum speed, whichever is lower, and the
        # random pile reaches it somewhere.
        speed = np.linalg.norm(action[:, :2], axis=1) * max_speed
        assert speed.max() == pytest.approx(min(0.8, max_speed), rel=1e-6)


def test_the_world_velocity_does_not_depend_on_the_headings() -> None:
    # A group near the geofence's north-east corner, with a leader, walls seen by rays and velocities:
    # everything the baseline reads. Turning every drone by a multiple of the ray spacing turns its
    # observation (rays rotate by whole indices) and must leave its world velocity unchanged.
    positions = np.array([[0.6, 0.5], [0.95, 0.75], [0.2, 0.1], [0.55, 0.25], [-0.9, 0.6]])
    velocities = np.array([[0.1, 0.0], [-0.2, 0.1], [0.0, 0.3], [0.4, -0.1], [0.0, 0.0]])
    rays_world = np.full((5, SPEC.rays), np.inf)  # ray r of a drone with yaw 0 looks at 2 pi r / R
    rays_world[0, [1, 2]] = [0.12, 0.25]
    rays_world[3, 5] = 0.18
    fence = (-1.0, 1.1, -1.0, 0.9)
    args = {"velocities": velocities, "leader": 4, "waypoint": (1.5, -0.5, 1.0), "geofence": fence}
    obs, yaws = observe(positions, rays_m=rays_world, **args, seed=1)
    reference = action_to_velocity(ACTION, BASELINE(obs), yaws)
    assert np.abs(reference[:4]).max() > 0.1  # the followers do move
    turns = np.array([1, 3, 6, 2, 7])  # in units of the ray spacing
    rays_body = np.stack([np.roll(row, -k) for row, k in zip(rays_world, turns, strict=True)])
    obs, yaws = observe(positions, yaw=2.0 * np.pi * turns / SPEC.rays, rays_m=rays_body, **args, seed=2)
    np.testing.assert_allclose(action_to_velocity(ACTION, BASELINE(obs), yaws), reference, atol=1e-5)


def test_with_altitude_a_neighbour_right_above_pushes_down() -> None:
    spec = ObservationSpec(neighbour_slots=2, rays=4, dims=3, slot_policy="nearest-first")
    action_spec = ActionSpec(dims=3)
    baseline = FlockingBaseline.from_zones(spec, action_spec, ZONES)
    obs, _ = observe([[0.0, 0.0, 1.0], [0.0, 0.0, 1.3]], spec=spec)
    # 0.3 m below: 0.4 m/s down, i.e. 0.8 of the 0.5 m/s vertical range; the one above goes up.
    np.testing.assert_allclose(baseline(obs), [[0.0, 0.0, -0.8], [0.0, 0.0, 0.8]], atol=1e-5)
    with pytest.raises(ValueError, match="dims"):
        FlockingBaseline.from_zones(spec, ActionSpec(dims=2), ZONES)


def test_pulls_towards_a_close_wall_are_cut_in_proportion_to_closeness() -> None:
    # Leader 3 m east (pull 0.8 * (2 - 0.6) = 1.12 m/s east), its waypoint at the leader (no feed-forward).
    leader = dict(leader=1, waypoint=(3.0, 0.0, 1.0))
    rays = np.full((2, SPEC.rays), np.inf)
    rays[0, 0] = 0.15  # a wall ahead, half the 0.3 m margin: half the pull stays, the push is 0.4 m/s back
    obs, _ = observe([[0.0, 0.0], [3.0, 0.0]], rays_m=rays, **leader)
    np.testing.assert_allclose(BASELINE(obs)[0], [1.12 * 0.5 - 0.4, 0.0], atol=1e-5)
    without = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(**{**vars(GAINS), "obstacle_slide": 0.0}))
    np.testing.assert_allclose(without(obs)[0], [1.12 - 0.4, 0.0], atol=1e-5)
    # a wall beside the drone leaves the pull along it alone and only pushes sideways
    rays[0] = np.inf
    rays[0, 2] = 0.15  # left
    pull_and_push = np.array([1.12, -0.4])
    np.testing.assert_allclose(BASELINE(observe([[0.0, 0.0], [3.0, 0.0]], rays_m=rays, **leader)[0])[0],
                               0.8 * pull_and_push / np.linalg.norm(pull_and_push), atol=1e-5)  # fmt: skip


def test_separation_is_not_cut_by_a_wall() -> None:
    # A neighbour 0.3 m behind pushes 0.4 * (0.3 / 0.15 - 1) = 0.4 m/s ahead, where a wall 0.15 m away pushes
    # 0.4 m/s back: the two balance; cutting the separation as a pull would drive the drone backwards.
    rays = np.full((2, SPEC.rays), np.inf)
    rays[0, 0] = 0.15
    obs, _ = observe([[0.0, 0.0], [-0.3, 0.0]], rays_m=rays)
    np.testing.assert_allclose(BASELINE(obs)[0], [0.0, 0.0], atol=1e-5)


def test_a_drone_slows_down_for_a_neighbour_ahead_and_not_for_one_beside() -> None:
    # Leader 3 m east pulls 1.12 m/s; a neighbour 0.3 m ahead leaves room (0.3 - 0.15) / (0.5 - 0.15) of it,
    # and its separation pushes 0.4 m/s back.
    leader = dict(leader=2, waypoint=(3.0, 0.0, 1.0))
    obs, _ = observe([[0.0, 0.0], [0.3, 0.0], [3.0, 0.0]], **leader)
    np.testing.assert_allclose(BASELINE(obs)[0], [1.12 * 0.15 / 0.35 - 0.4, 0.0], atol=1e-5)
    no_yield = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(**{**vars(GAINS), "yield_m": 0.0}))
    np.testing.assert_allclose(no_yield(obs)[0], [1.12 - 0.4, 0.0], atol=1e-5)
    # 60 degrees off the direction of travel: beside, not ahead; only its separation acts
    beside = 0.3 * np.array([np.cos(np.pi / 3), np.sin(np.pi / 3)])
    obs, _ = observe([[0.0, 0.0], beside, [3.0, 0.0]], **leader)
    np.testing.assert_allclose(BASELINE(obs)[0], no_yield(obs)[0], atol=1e-6)


SEARCH = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(**{**vars(GAINS), "search_speed_m_s": 0.6}))
ARENA = (-3.0, 3.0, -3.0, 3.0)  # 6 m square: its middle (2 m square) reads every side saturated


def world_velocity(baseline: FlockingBaseline, obs: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    return action_to_velocity(ACTION, baseline(obs), yaw)[:, :2]


def test_a_drone_that_senses_nobody_leaves_the_middle_east_and_circles_counter_clockwise() -> None:
    yaw = 0.7  # world axes, whatever the heading
    obs, yaws = observe([[0.3, -0.2]], yaw=yaw, geofence=ARENA)
    np.testing.assert_allclose(world_velocity(SEARCH, obs, yaws)[0], [0.6, 0.0], atol=1e-5)
    obs, yaws = observe([[1.8, 0.0]], yaw=yaw, geofence=ARENA)  # on the ring, 1.2 m inside the east side
    np.testing.assert_allclose(world_velocity(SEARCH, obs, yaws)[0], [0.0, 0.6], atol=1e-5)
    obs, yaws = observe([[0.0, -1.8]], yaw=yaw, geofence=ARENA)  # south side: counter-clockwise is east
    np.testing.assert_allclose(world_velocity(SEARCH, obs, yaws)[0], [0.6, 0.0], atol=1e-5)
    obs, yaws = observe([[1.4, 0.0]], yaw=yaw, geofence=ARENA)  # 0.4 m inside the ring: outwards a third
    direction = np.array([0.4 / 1.2, 1.0])
    np.testing.assert_allclose(
        world_velocity(SEARCH, obs, yaws)[0], 0.6 * direction / np.linalg.norm(direction), atol=1e-5
    )
    obs, yaws = observe([[-2.4, 0.0]], yaw=yaw, geofence=ARENA)  # 0.6 m from the west side: back in, south
    direction = np.array([0.5, -1.0])
    np.testing.assert_allclose(
        world_velocity(SEARCH, obs, yaws)[0], 0.6 * direction / np.linalg.norm(direction), atol=1e-5
    )


def test_a_drone_with_a_neighbour_or_a_leader_does_not_search() -> None:
    still = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, GAINS)
    obs, _ = observe([[1.8, 0.0], [1.8, 0.45]], geofence=ARENA)
    np.testing.assert_allclose(SEARCH(obs), still(obs), atol=1e-6)
    obs, _ = observe([[1.8, 0.0], [1.8, 0.45]], leader=1, waypoint=(1.8, 0.45, 1.0), geofence=ARENA)
    np.testing.assert_allclose(SEARCH(obs), still(obs), atol=1e-6)


CORNER_GAINS = {"search_speed_m_s": 0.6, "rendezvous_corner_m": 1.5, "rendezvous_gain_per_s": 0.25, "yield_m": 0.0}
CORNER = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(**{**vars(GAINS), **CORNER_GAINS}))


def test_without_a_leader_drones_meet_inside_the_north_east_corner() -> None:
    # The point 1.5 m inside the north-east corner of the 6 m arena is (1.5, 1.5).
    yaw = -1.1  # world axes, whatever the heading
    obs, yaws = observe([[0.3, -0.2]], yaw=yaw, geofence=ARENA)  # the middle reads saturated: 0.5 m east and north
    np.testing.assert_allclose(world_velocity(CORNER, obs, yaws)[0], 0.6 * np.array([1.0, 1.0]) / np.sqrt(2), atol=1e-5)
    obs, yaws = observe([[1.5, 1.3]], yaw=yaw, geofence=ARENA)  # 0.2 m short: within the 0.5 m fade, 0.6 * 0.2 / 0.5
    np.testing.assert_allclose(world_velocity(CORNER, obs, yaws)[0], [0.0, 0.24], atol=1e-5)
    obs, yaws = observe([[1.5, 1.5]], yaw=yaw, geofence=ARENA)
    np.testing.assert_allclose(world_velocity(CORNER, obs, yaws)[0], [0.0, 0.0], atol=1e-5)
    # A pair steers its centroid (1.5, 1.5 + 0.225) with 0.25 /s per metre: both drones move south together,
    # 0.056 m/s, instead of both being squeezed onto the point.
    obs, yaws = observe([[1.5, 1.5], [1.5, 1.95]], yaw=yaw, geofence=ARENA)
    np.testing.assert_allclose(world_velocity(CORNER, obs, yaws), [[0.0, -0.05625]] * 2, atol=1e-5)
    # A follower of a leader ignores the corner (the leader flies its waypoints, not the policy).
    leader = dict(leader=1, waypoint=(1.5, 1.95, 1.0), geofence=ARENA)
    obs, _ = observe([[1.5, 1.5], [1.5, 1.95]], **leader)
    no_yield = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(**{**vars(GAINS), "yield_m": 0.0}))
    np.testing.assert_allclose(CORNER(obs)[0], no_yield(obs)[0], atol=1e-6)


def test_the_corner_must_lie_within_the_sensing_radius() -> None:
    with pytest.raises(ValueError, match=r"rendezvous_corner_m 2\.5 must be below the sensing radius"):
        FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(rendezvous_corner_m=2.5))


CHAIN_GAINS = FlockingGains(**{**vars(GAINS), "cohesion_gain_per_s": 0.0, "alignment_gain": 0.0, "chain": True})


def test_a_chain_follower_is_pulled_to_its_predecessor_not_to_the_leader() -> None:
    # Leader 3 m east (its waypoint where it is: no feed-forward). Neighbour 1 (1, 1) is closer to the leader
    # than drone 0, neighbour 2 (-1, 0) is not: drone 0 follows neighbour 1 to the desired spacing, with
    # 0.8 /s * (sqrt(2) - 0.45) m, not the leader (which the plain baseline chases at the speed limit).
    chain = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, CHAIN_GAINS)
    obs, _ = observe([[0.0, 0.0], [1.0, 1.0], [-1.0, 0.0], [3.0, 0.0]], leader=3, waypoint=(3.0, 0.0, 1.0))
    expected = 0.8 * (np.sqrt(2.0) - 0.45) * np.array([1.0, 1.0]) / np.sqrt(2.0)
    np.testing.assert_allclose(chain(obs)[0], expected, atol=1e-5)
    plain = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FlockingGains(**{**vars(CHAIN_GAINS), "chain": False}))
    np.testing.assert_allclose(plain(obs)[0], [0.8, 0.0], atol=1e-5)
    # The first of the file (nobody between it and the leader) follows the leader itself.
    np.testing.assert_allclose(chain(obs)[1], plain(obs)[1], atol=1e-6)


def test_a_chain_follower_slows_down_near_a_wall() -> None:
    # Pulled along a wall 0.15 m to its north (half the 0.3 m margin): with a share 0.3 left at contact the
    # speed limit is 0.8 * (0.3 + 0.7 * 0.5) m/s; the plain baseline keeps 0.8.
    rays = np.full((2, SPEC.rays), np.inf)
    rays[0, 2] = 0.15  # ray 2 of 8 points north (heading frame, yaw 0)
    positions, leader = [[0.0, 0.0], [3.0, 0.0]], dict(leader=1, waypoint=(3.0, 0.0, 1.0))
    obs, _ = observe(positions, rays_m=rays, **leader)
    cautious = FlockingBaseline.from_zones(
        SPEC, ACTION, ZONES, FlockingGains(**{**vars(CHAIN_GAINS), "cautious_share": 0.3})
    )
    speed = np.linalg.norm(cautious(obs)[0])
    assert speed == pytest.approx(0.8 * (0.3 + 0.7 * 0.5), abs=1e-5)
    assert np.linalg.norm(BASELINE(obs)[0]) == pytest.approx(0.8, abs=1e-5)


def test_near_an_obstacle_a_chain_follower_does_not_overtake_the_leader() -> None:
    # Leader 1 m north of drone 0, flying east (its waypoint 1.5 m east of it, inside sensing); drone 0 is
    # pulled north by the leader and fed forward east. Level with the leader along its course and with a
    # wall at the obstacle margin to its south (a ray there pushes and slides nothing, it only makes the
    # hold full), its eastward component goes; more than a desired spacing behind the leader it stays.
    gains = FlockingGains(**{**vars(CHAIN_GAINS), "obstacle_margin_m": 0.3})
    chain = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, gains)
    rays = np.full((2, SPEC.rays), np.inf)
    rays[0, 6] = 0.3  # ray 6 of 8 points south
    for leader_x, held in ((0.0, True), (0.6, False)):
        positions, leader = [[0.0, 0.0], [leader_x, 1.0]], dict(leader=1, waypoint=(leader_x + 1.5, 1.0, 1.0))
        free = chain(observe(positions, **leader)[0])[0]
        near_wall = chain(observe(positions, rays_m=rays, **leader)[0])[0]
        assert free[0] > 0.2 and free[1] > 0.2  # east and north without a wall
        np.testing.assert_allclose(near_wall, [0.0 if held else free[0], free[1]], atol=1e-5)
