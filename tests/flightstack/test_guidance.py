"""Scripted waypoint guidance: goal seeking, waypoint switching, separation, queueing, line following,
wall avoidance and input checks, each in a one- or two-drone situation whose command is worked out by hand
from the GuidanceConfig defaults (speed 0.5 m/s, accept 0.2 m, separation 0.45 m, gains 0.8 m/s)."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.guidance import GuidanceConfig, WaypointGuidance, resume_index, route_progress

CFG = GuidanceConfig()
FAR = 1e3  # a neighbour this far away never matters


def lone(count: int = 1) -> np.ndarray:
    """Neighbour rows for drones that know of nobody: one NaN row each, as `SwarmSim.area_neighbours` gives."""
    return np.full((count, 1, 3), np.nan)


def at(*xyz: float) -> np.ndarray:
    return np.array([xyz], dtype=float)


def one_drone(waypoints, config: GuidanceConfig = CFG, start_s=None) -> WaypointGuidance:
    return WaypointGuidance(np.array([waypoints], dtype=float), config, start_s)


def test_a_drone_flies_towards_its_waypoint_at_the_configured_speed_and_altitude() -> None:
    guidance = one_drone([[3.0, 4.0, 1.3], [6.0, 4.0, 1.3]])
    velocity, altitude = guidance.command(at(0.0, 0.0, 1.0), lone())
    assert velocity[0] == pytest.approx([0.3, 0.4, 0.0])  # 0.5 m/s along (3, 4) / 5
    assert altitude[0] == 1.3
    slow = one_drone([[3.0, 4.0, 1.3], [6.0, 4.0, 1.3]], GuidanceConfig(speed_m_s=0.2))
    assert np.linalg.norm(slow.command(at(0.0, 0.0, 1.0), lone())[0][0]) == pytest.approx(0.2)


def test_waypoints_switch_inside_the_accept_radius_and_finish_after_the_last() -> None:
    guidance = one_drone([[1.0, 0.0, 1.2], [2.0, 0.0, 1.5]])
    assert not guidance.finished[0]
    _, altitude = guidance.command(at(0.75, 0.0, 1.0), lone())  # 0.25 m away: outside 0.2 m
    assert guidance.index[0] == 0 and altitude[0] == 1.2
    velocity, altitude = guidance.command(at(0.85, 0.0, 1.0), lone())  # 0.15 m away: switch
    assert guidance.index[0] == 1 and not guidance.finished[0]
    assert altitude[0] == 1.5  # the altitude setpoint is the new waypoint's z
    assert velocity[0] == pytest.approx([0.5, 0.0, 0.0])  # on to (2, 0), 1.15 m away: full speed
    velocity, _ = guidance.command(at(1.75, 0.0, 1.5), lone())  # 0.25 m from the last waypoint
    assert velocity[0, 0] == pytest.approx(0.5 * 0.25 / CFG.slow_radius_m)  # ramps down near the end
    assert not guidance.finished[0]
    guidance.command(at(1.9, 0.0, 1.5), lone())
    assert guidance.finished[0] and guidance.index[0] == 2
    guidance.command(at(5.0, 0.0, 1.5), lone())  # finished stays finished and the index stays in range
    assert guidance.finished[0] and guidance.index[0] == 2


def test_each_drone_has_its_own_waypoints_and_progress() -> None:
    waypoints = np.array([[[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]], [[0.0, -1.0, 0.8], [0.0, -2.0, 0.9]]])
    guidance = WaypointGuidance(waypoints)
    pos = np.array([[0.9, 0.0, 1.0], [0.0, 0.0, 1.0]])
    neighbours = np.array([[[FAR, FAR, 1.0]], [[FAR, FAR, 1.0]]])
    velocity, altitude = guidance.command(pos, neighbours)
    assert guidance.index.tolist() == [1, 0]
    assert altitude.tolist() == [1.0, 0.8]
    assert velocity[1] == pytest.approx([0.0, -0.5, 0.0])


@pytest.mark.parametrize("gap_m", [0.1, 0.2, 0.3, 0.4])
def test_a_neighbour_inside_the_separation_pushes_away_harder_the_closer(gap_m: float) -> None:
    """The goal is along +y, the neighbour on +x: the x component is the push alone."""
    guidance = one_drone([[0.0, 10.0, 1.0], [0.0, 20.0, 1.0]])
    velocity, _ = guidance.command(at(0.0, 0.0, 1.0), np.array([[[gap_m, 0.0, 1.0]]]))
    expected_push = CFG.separation_gain * (1.0 - gap_m / CFG.separation_m)
    assert velocity[0, 0] == pytest.approx(-expected_push)  # away from the neighbour, linear in closeness
    assert velocity[0, 1] == pytest.approx(CFG.speed_m_s)
    assert velocity[0, 2] == 0.0


def test_separation_pushes_add_up_and_vanish_beyond_the_separation() -> None:
    guidance = one_drone([[0.0, 10.0, 1.0], [0.0, 20.0, 1.0]])
    pos = at(0.0, 0.0, 1.0)
    outside = guidance.command(pos, np.array([[[0.5, 0.0, 1.0], [-0.46, 0.0, 1.0]]]))[0]
    assert outside[0] == pytest.approx([0.0, 0.5, 0.0])
    both_sides = guidance.command(pos, np.array([[[0.2, 0.0, 1.0], [-0.2, 0.0, 1.0]]]))[0]
    assert both_sides[0, 0] == pytest.approx(0.0)  # equal and opposite
    two_left = guidance.command(pos, np.array([[[0.2, 0.0, 1.0], [0.3, 0.0, 1.0]]]))[0]
    assert two_left[0, 0] == pytest.approx(-CFG.separation_gain * ((1 - 0.2 / 0.45) + (1 - 0.3 / 0.45)))


@pytest.mark.parametrize(
    ("leader_x", "expected_fraction"),
    [(0.5, 1.0), (0.45, 1.0), (0.4, (0.4 - 0.225) / 0.225), (0.3, (0.3 - 0.225) / 0.225), (0.225, 0.0), (0.15, 0.0)],
)
def test_a_drone_in_the_path_ahead_slows_the_follower_and_stops_it_at_half_the_separation(
    leader_x: float, expected_fraction: float
) -> None:
    """Separation push switched off (gain 0) so the forward speed is the queue factor alone."""
    config = GuidanceConfig(separation_gain=0.0)
    guidance = one_drone([[10.0, 0.0, 1.0], [11.0, 0.0, 1.0]], config)
    velocity, _ = guidance.command(at(0.0, 0.0, 1.0), np.array([[[leader_x, 0.0, 1.0]]]))
    assert velocity[0] == pytest.approx([config.speed_m_s * expected_fraction, 0.0, 0.0])


def test_only_a_drone_ahead_and_in_the_path_makes_a_queue() -> None:
    config = GuidanceConfig(separation_gain=0.0)
    for neighbour in ([-0.3, 0.0, 1.0], [0.3, 0.3, 1.0]):  # behind; ahead but 0.3 m beside the path
        guidance = one_drone([[10.0, 0.0, 1.0], [11.0, 0.0, 1.0]], config)
        velocity, _ = guidance.command(at(0.0, 0.0, 1.0), np.array([[neighbour]]))
        assert velocity[0] == pytest.approx([0.5, 0.0, 0.0]), neighbour


def test_no_queueing_for_the_final_waypoint() -> None:
    """Heading for its own final slot a drone does not wait for the one ahead (it has its own slot)."""
    config = GuidanceConfig(separation_gain=0.0)
    guidance = one_drone([[10.0, 0.0, 1.0]], config)
    velocity, _ = guidance.command(at(0.0, 0.0, 1.0), np.array([[[0.2, 0.0, 1.0]]]))
    assert velocity[0] == pytest.approx([0.5, 0.0, 0.0])


def test_before_its_start_time_a_drone_holds() -> None:
    guidance = one_drone([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0]], start_s=np.array([5.0]))
    guidance.index[:] = 1  # on the segment, 0.1 m off its line: no cross-track pull before the start either
    pos = at(1.0, 0.1, 1.0)
    velocity, altitude = guidance.command(pos, lone(), time_s=4.9)
    assert np.array_equal(velocity, np.zeros((1, 3)))
    assert altitude[0] == 1.0
    velocity, _ = guidance.command(pos, lone(), time_s=5.0)
    assert velocity[0, 0] > 0.0 and velocity[0, 1] < 0.0
    assert guidance.command(pos, lone())[0][0] == pytest.approx(velocity[0])  # default time: started


def test_staggered_starts_hold_only_the_drones_not_yet_due() -> None:
    waypoints = np.array([[[5.0, 0.0, 1.0]], [[5.0, 1.0, 1.0]]])
    guidance = WaypointGuidance(waypoints, start_s=np.array([0.0, 2.0]))
    pos = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    neighbours = np.array([[[np.nan] * 3], [[np.nan] * 3]])
    velocity, _ = guidance.command(pos, neighbours, time_s=1.0)
    assert velocity[0] == pytest.approx([0.5, 0.0, 0.0])
    assert np.array_equal(velocity[1], np.zeros(3))


@pytest.mark.parametrize("offset_m", [-0.2, -0.1, -0.05, 0.0, 0.05, 0.1, 0.2])
def test_off_the_segment_line_a_drone_is_pulled_back_and_slowed(offset_m: float) -> None:
    """Segment (0, 0) -> (4, 0), drone at x = 1 and `offset_m` off the line: cross-track velocity
    -gain * offset, forward speed scaled by 1 - |offset| / align_m, but never below 10 %."""
    guidance = one_drone([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0], [5.0, 0.0, 1.0]])
    guidance.index[:] = 1
    velocity, _ = guidance.command(at(1.0, offset_m, 1.0), lone())
    align = max(0.1, 1.0 - abs(offset_m) / CFG.align_m)
    assert velocity[0, 0] == pytest.approx(CFG.speed_m_s * align)
    assert velocity[0, 1] == pytest.approx(-CFG.cross_track_gain * offset_m)
    if offset_m:
        assert np.sign(velocity[0, 1]) == -np.sign(offset_m)  # back towards the line
        assert velocity[0, 0] < CFG.speed_m_s


def test_the_segment_is_followed_along_its_direction_not_the_beeline() -> None:
    """Off the line, the forward velocity stays parallel to the segment; the beeline would aim at the target."""
    guidance = one_drone([[0.0, 0.0, 1.0], [0.0, 4.0, 1.0], [0.0, 5.0, 1.0]])
    guidance.index[:] = 1
    velocity, _ = guidance.command(at(0.05, 1.0, 1.0), lone())
    align = 1.0 - 0.05 / CFG.align_m
    assert velocity[0] == pytest.approx([-CFG.cross_track_gain * 0.05, CFG.speed_m_s * align, 0.0])


def test_a_ray_shorter_than_the_wall_margin_pushes_away_from_its_direction() -> None:
    guidance = one_drone([[0.0, 10.0, 1.0], [0.0, 20.0, 1.0]])
    dirs = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]])
    pos = at(0.0, 0.0, 1.0)
    far = np.array([[2.0, 2.0, 2.0, 2.0]])
    assert guidance.command(pos, lone(), far, dirs)[0][0] == pytest.approx([0.0, 0.5, 0.0])
    at_margin = np.array([[CFG.wall_margin_m, 2.0, 2.0, 2.0]])
    assert guidance.command(pos, lone(), at_margin, dirs)[0][0] == pytest.approx([0.0, 0.5, 0.0])
    pushes = []
    for reading in (0.15, 0.1, 0.05):
        ranges = np.array([[reading, 2.0, 2.0, 2.0]])  # something 'reading' metres away on +x
        velocity, _ = guidance.command(pos, lone(), ranges, dirs)
        assert velocity[0, 0] == pytest.approx(-CFG.wall_gain * (1.0 - reading / CFG.wall_margin_m))
        assert velocity[0, 1] == pytest.approx(0.5)
        pushes.append(-velocity[0, 0])
    assert pushes == sorted(pushes) and pushes[0] > 0.0
    diagonal = np.array([[[np.sqrt(0.5), -np.sqrt(0.5), 0.0]]])  # a wall south-east, in the world frame
    velocity, _ = guidance.command(pos, lone(), np.array([[0.1]]), diagonal)
    push = CFG.wall_gain * 0.5
    assert velocity[0] == pytest.approx([-push * np.sqrt(0.5), 0.5 + push * np.sqrt(0.5), 0.0])


def test_nan_neighbour_rows_are_ignored() -> None:
    pos = at(0.0, 0.0, 1.0)
    waypoints = [[5.0, 1.0, 1.0], [6.0, 1.0, 1.0]]
    known = np.array([[[0.3, 0.1, 1.0]]])
    with_nan = np.array([[[np.nan] * 3, [0.3, 0.1, 1.0], [np.nan] * 3]])
    expected, _ = one_drone(waypoints).command(pos, known)
    velocity, altitude = one_drone(waypoints).command(pos, with_nan)
    assert np.all(np.isfinite(velocity)) and np.all(np.isfinite(altitude))
    assert velocity == pytest.approx(expected)
    alone, _ = one_drone(waypoints).command(pos, np.full((1, 4, 3), np.nan))
    assert np.all(np.isfinite(alone))
    assert alone[0] == pytest.approx(np.array([5.0, 1.0, 0.0]) / np.hypot(5.0, 1.0) * 0.5)


def test_a_drone_with_no_neighbour_slots_is_guided() -> None:
    """A drone that knows of no other drone (K = 0: one Crazyflie flying alone) gets the lone-drone command."""
    guidance = one_drone([[3.0, 4.0, 1.3], [6.0, 4.0, 1.3]])
    velocity, altitude = guidance.command(at(0.0, 0.0, 1.0), np.zeros((1, 0, 3)))
    assert velocity[0] == pytest.approx([0.3, 0.4, 0.0])
    assert altitude[0] == 1.3


@pytest.mark.parametrize(
    "shape",
    [(3,), (2, 3), (1, 0, 3), (1, 2, 2), (1, 2, 4), (1, 1, 1, 3)],
)
def test_malformed_waypoint_shapes_are_rejected(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="waypoints must have shape"):
        WaypointGuidance(np.zeros(shape))


# An alley route: to its mouth, through it along y = 0, out and round a corner (legs 3.2, 2.0 and 1.2 m).
ALLEY_ROUTE = np.array([[[-1.6, 0.0, 1.0], [1.6, 0.0, 1.0], [3.6, 0.0, 1.0], [3.6, 1.2, 1.0]]])


def test_route_progress_is_the_arc_length_of_the_nearest_point_of_the_route() -> None:
    drones = np.array([[[-0.75, 0.1, 1.0], [2.6, -0.3, 1.0], [3.5, 0.6, 1.0], [-2.6, 0.4, 1.0], [0.0, 0.0, 1.0]]])
    progress = route_progress(ALLEY_ROUTE, drones)
    # 0.85 into the alley leg; 1.0 into the next; 0.6 up the corner's leg after 5.2 m; 1.0 before the start.
    np.testing.assert_allclose(progress, [[0.85, 4.2, 5.8, -1.0, 1.6]], atol=1e-12)
    # A queue across the line is ordered by how far along it each one stands, not by its offset.
    queue = np.array([[[-1.4, 0.3, 1.0], [-1.2, -0.2, 1.0], [-1.0, 0.0, 1.0]]])
    assert np.all(np.diff(route_progress(ALLEY_ROUTE, queue)[0]) > 0)
    single = route_progress(ALLEY_ROUTE[:, :1], drones[:, :1])
    np.testing.assert_allclose(single, [[-np.hypot(0.85, 0.1)]])


def test_a_resumed_route_restarts_at_the_next_waypoint_ahead_of_the_drone() -> None:
    progress = np.array([-1.0, -0.1, 0.85, 3.1, 4.2, 6.3, 6.5])
    expected = [0, 1, 1, 2, 2, 4, 4]  # inside the accept radius (0.2 m) of a waypoint: on to the next
    assert resume_index(np.repeat(ALLEY_ROUTE, 7, axis=0), progress, 0.2).tolist() == expected
    guidance = WaypointGuidance(np.repeat(ALLEY_ROUTE, 2, axis=0))
    guidance.index[:] = 3  # where the failed leader had got to
    guidance.resume(np.array([[-0.75, 0.05, 1.0], [0.0, 0.0, 1.0]]), np.array([True, False]))
    # The one that resumed flies out of the alley along it, not diagonally for the corner's waypoint.
    assert guidance.index.tolist() == [1, 3]
    command, _ = guidance.command(np.array([[-0.75, 0.0, 1.0], [0.0, 0.0, 1.0]]), lone(2))
    np.testing.assert_allclose(command[0], [CFG.speed_m_s, 0.0, 0.0], atol=1e-9)
