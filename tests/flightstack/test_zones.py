"""Zone classification at and around every boundary (the Unity code's, docs/reward-design.md, Zones), the
radii checks, and swarm membership: the four merge cases, one nearest addition per drone per step, removal
and reset, each in a hand-built situation of drones on a line."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.swarm import MergeCase, SwarmMembership
from flightstack.zones import Zone, ZoneRadii, classify

RADII = ZoneRadii(too_close_m=0.15, good_inner_m=0.3, good_outer_m=0.6, sense_m=2.0)


def below(x: float) -> float:
    return float(np.nextafter(x, -np.inf))


def above(x: float) -> float:
    return float(np.nextafter(x, np.inf))


@pytest.mark.parametrize(
    ("distance", "zone"),
    [
        (0.0, Zone.TOO_CLOSE),
        (below(0.15), Zone.TOO_CLOSE),
        (0.15, Zone.BAD),  # r_tooclose <= d
        (above(0.15), Zone.BAD),
        (below(0.3), Zone.BAD),
        (0.3, Zone.BAD),  # d <= r_in
        (above(0.3), Zone.GOOD),
        (below(0.6), Zone.GOOD),
        (0.6, Zone.GOOD),  # d <= r_out
        (above(0.6), Zone.SENSED),
        (below(2.0), Zone.SENSED),
        (2.0, Zone.SENSED),  # d <= r_sense
        (above(2.0), Zone.OUTSIDE),
        (1e9, Zone.OUTSIDE),
        (np.nan, Zone.OUTSIDE),
        (np.inf, Zone.OUTSIDE),
        (-np.inf, Zone.OUTSIDE),
    ],
)
def test_classify_uses_the_seed_boundaries(distance: float, zone: Zone) -> None:
    assert classify(np.array([distance]), RADII)[0] == zone


def test_classify_keeps_shape_and_gives_int8() -> None:
    distances = np.linspace(0.0, 3.0, 24).reshape(2, 3, 4)
    zones = classify(distances, RADII)
    assert zones.shape == (2, 3, 4)
    assert zones.dtype == np.int8
    assert zones[0, 0, 0] == Zone.TOO_CLOSE and zones[-1, -1, -1] == Zone.OUTSIDE
    assert np.all(np.diff(zones.ravel()) >= 0)  # distances rise, so zones never go back


@pytest.mark.parametrize(
    "radii",
    [
        (0.3, 0.3, 0.6, 2.0),
        (0.15, 0.6, 0.3, 2.0),
        (0.15, 0.3, 0.6, 0.6),
        (0.0, 0.3, 0.6, 2.0),
        (-0.1, 0.3, 0.6, 2.0),
        (0.15, 0.3, 0.6, np.nan),
        (0.15, 0.3, 0.6, np.inf),
    ],
)
def test_zone_radii_must_be_positive_and_strictly_increasing(radii: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match=r"too_close_m < good_inner_m < good_outer_m < sense_m"):
        ZoneRadii(*radii)


def line(*xs: float) -> np.ndarray:
    """(1, N, N) distances between drones standing on a line at these x positions."""
    x = np.array(xs, dtype=float)
    return np.abs(x[:, None] - x[None, :])[None]


def senses(count: int, *pairs: tuple[int, int]) -> np.ndarray:
    """(1, N, N) sensed matrix with sensed[0, i, j] True for each (i, j) given."""
    sensed = np.zeros((1, count, count), dtype=bool)
    for i, j in pairs:
        sensed[0, i, j] = True
    return sensed


def test_two_single_drones_that_sense_each_other_both_join_as_both_single() -> None:
    swarm = SwarmMembership(1, 3)
    events = swarm.update(senses(3, (0, 1), (1, 0)), line(0.0, 1.0, 5.0))
    assert events.joined[0].tolist() == [True, True, False]
    assert events.case[0].tolist() == [MergeCase.BOTH_SINGLE, MergeCase.BOTH_SINGLE, MergeCase.NONE]
    assert events.added[0].tolist() == [1, 0, -1]
    assert swarm.sizes()[0].tolist() == [2, 2, 1]
    assert swarm.member[0, 2].tolist() == [False, False, True]


def test_a_single_drone_and_a_swarmed_one_give_this_single_and_other_single() -> None:
    swarm = SwarmMembership(1, 3)
    distance = line(0.0, 0.5, 1.0)
    swarm.update(senses(3, (0, 1), (1, 0)), distance)  # 0 and 1 swarm first
    events = swarm.update(senses(3, (2, 1), (1, 2)), distance)
    assert events.case[0].tolist() == [MergeCase.NONE, MergeCase.OTHER_SINGLE, MergeCase.THIS_SINGLE]
    assert events.added[0].tolist() == [-1, 2, 1]
    assert swarm.sizes()[0].tolist() == [2, 3, 2]


def test_two_drones_of_different_swarms_give_both_swarmed() -> None:
    swarm = SwarmMembership(1, 4)
    distance = line(0.0, 0.5, 1.0, 1.5)
    swarm.update(senses(4, (0, 1), (1, 0), (2, 3), (3, 2)), distance)
    events = swarm.update(senses(4, (1, 2)), distance)
    assert events.case[0].tolist() == [MergeCase.NONE, MergeCase.BOTH_SWARMED, MergeCase.NONE, MergeCase.NONE]
    assert events.added[0, 1] == 2
    assert swarm.member[0, 1].tolist() == [True, True, True, False]  # only the sensed drone, not its swarm
    assert not swarm.member[0, 2, 1]  # sets are not symmetric


def test_cases_use_the_set_sizes_from_the_start_of_the_step() -> None:
    swarm = SwarmMembership(1, 2)
    events = swarm.update(senses(2, (0, 1), (1, 0)), line(0.0, 1.0))
    # One after the other, the second would see a swarmed partner (case 2); both saw two singles.
    assert events.case[0].tolist() == [MergeCase.BOTH_SINGLE, MergeCase.BOTH_SINGLE]


def test_one_addition_per_step_nearest_first() -> None:
    swarm = SwarmMembership(1, 4)
    distance = line(0.0, 1.5, 0.4, 0.9)  # from drone 0: 2 nearest, then 3, then 1
    sensed = senses(4, (0, 1), (0, 2), (0, 3))
    added = [int(swarm.update(sensed, distance).added[0, 0]) for _ in range(4)]
    assert added == [2, 3, 1, -1]
    assert swarm.sizes()[0, 0] == 4


def test_a_drone_already_in_the_set_is_not_added_again_and_the_next_nearest_is() -> None:
    swarm = SwarmMembership(1, 3)
    distance = line(0.0, 0.2, 0.4)
    swarm.member[0, 0, 1] = True
    events = swarm.update(senses(3, (0, 1), (0, 2)), distance)
    assert events.added[0, 0] == 2
    assert events.case[0, 0] == MergeCase.OTHER_SINGLE


def test_unknown_distances_rank_last_but_still_join() -> None:
    swarm = SwarmMembership(1, 3)
    distance = np.full((1, 3, 3), np.nan)
    events = swarm.update(senses(3, (0, 2)), distance)
    assert events.added[0, 0] == 2
    distance[0, 0, 1] = 7.0
    events = swarm.update(senses(3, (0, 1)), distance)
    assert events.added[0, 0] == 1


def test_removed_drones_leave_every_set_and_never_join_or_get_added() -> None:
    swarm = SwarmMembership(1, 3)
    distance = line(0.0, 0.5, 1.0)
    everyone = ~np.eye(3, dtype=bool)[None]
    swarm.update(everyone, distance)  # 0 adds 1, 1 adds 0, 2 adds 1
    swarm.remove(np.array([[False, True, False]]))
    assert not swarm.member[0, :, 1].any() and not swarm.member[0, 1].any()
    assert swarm.sizes()[0].tolist() == [1, 0, 1]
    events = swarm.update(everyone, distance)
    assert events.joined[0].tolist() == [True, False, True]
    assert events.added[0].tolist() == [2, -1, 0]
    assert events.case[0].tolist() == [MergeCase.BOTH_SINGLE, MergeCase.NONE, MergeCase.BOTH_SINGLE]


def test_groups_are_independent_and_reset_one_at_a_time() -> None:
    swarm = SwarmMembership(2, 2)
    distance = np.concatenate([line(0.0, 1.0), line(0.0, 1.0)])
    sensed = np.zeros((2, 2, 2), dtype=bool)
    sensed[1, 0, 1] = True
    events = swarm.update(sensed, distance)
    assert events.joined.tolist() == [[False, False], [True, False]]
    swarm.remove(np.array([[True, False], [False, False]]))
    swarm.reset(np.array([0]))
    assert swarm.sizes().tolist() == [[1, 1], [2, 1]]
    assert swarm.present.all()
    swarm.reset(np.array([1]))
    assert np.array_equal(swarm.member, np.broadcast_to(np.eye(2, dtype=bool), (2, 2, 2)))


def test_update_rejects_wrong_shapes() -> None:
    swarm = SwarmMembership(2, 3)
    with pytest.raises(ValueError, match="sensed must have shape"):
        swarm.update(np.zeros((1, 3, 3), dtype=bool), np.zeros((2, 3, 3)))
