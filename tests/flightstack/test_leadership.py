"""Leader takeover: connected components of hand-built peer graphs, the election rule (a living leader stays,
else the lowest index of the largest component, or on a route its drone furthest along), and the staleness
monitor's timeout."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from flightstack.leadership import NO_LEADER, LeaderMonitor, connected_components, elect_leader


def graph(drones: int, *links: tuple[int, int]) -> np.ndarray:
    """(1, N, N) adjacency with each link given in one direction only (components are undirected)."""
    adjacency = np.zeros((1, drones, drones), dtype=bool)
    for i, j in links:
        adjacency[0, i, j] = True
    return adjacency


def everyone(drones: int) -> np.ndarray:
    return np.ones((1, drones), dtype=bool)


def reference_labels(adjacency: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Breadth-first search per drone, the obvious (slow) way."""
    groups, drones = present.shape
    labels = np.full((groups, drones), -1)
    for g in range(groups):
        linked = (adjacency[g] | adjacency[g].T) & present[g][:, None] & present[g][None, :]
        for start in range(drones):
            if not present[g, start] or labels[g, start] >= 0:
                continue
            members, frontier = {start}, [start]
            while frontier:
                node = frontier.pop()
                for other in np.flatnonzero(linked[node]):
                    if other not in members:
                        members.add(int(other))
                        frontier.append(int(other))
            labels[g, sorted(members)] = min(members)
    return labels


def test_a_chain_is_one_component_labelled_by_its_lowest_index_whatever_the_order_and_direction() -> None:
    # The path 4 - 1 - 3 - 0 - 2, each link stated once and in either direction.
    adjacency = graph(5, (4, 1), (3, 1), (3, 0), (2, 0))
    assert connected_components(adjacency, everyone(5)).tolist() == [[0, 0, 0, 0, 0]]


def test_a_long_chain_needs_many_propagation_rounds() -> None:
    drones = 40
    order = np.random.default_rng(3).permutation(drones)  # a path visiting the drones in random order
    adjacency = graph(drones, *itertools.pairwise(order))
    assert connected_components(adjacency, everyone(drones)).tolist() == [[0] * drones]


def test_two_islands_and_an_isolated_drone_keep_separate_labels() -> None:
    adjacency = graph(6, (0, 2), (1, 3), (4, 3))
    assert connected_components(adjacency, everyone(6)).tolist() == [[0, 1, 0, 1, 1, 5]]


def test_absent_drones_get_minus_one_and_link_nobody() -> None:
    # 0 - 1 - 2 with 1 absent falls apart; 3 - 4 with 3 absent leaves 4 alone.
    adjacency = graph(5, (0, 1), (1, 2), (3, 4))
    present = np.array([[True, False, True, False, True]])
    assert connected_components(adjacency, present).tolist() == [[0, -1, 2, -1, 4]]
    assert connected_components(adjacency, np.zeros((1, 5), dtype=bool)).tolist() == [[-1] * 5]


def test_groups_are_independent_and_random_graphs_match_a_breadth_first_search() -> None:
    rng = np.random.default_rng(7)
    groups, drones = 16, 12
    adjacency = rng.random((groups, drones, drones)) < 0.12
    present = rng.random((groups, drones)) < 0.8
    labels = connected_components(adjacency, present)
    assert labels.shape == (groups, drones)
    np.testing.assert_array_equal(labels, reference_labels(adjacency, present))


def test_bad_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="adjacency"):
        connected_components(np.zeros((1, 3, 4), dtype=bool), np.ones((1, 3), dtype=bool))


def test_a_living_leader_stays_even_outside_the_largest_component() -> None:
    adjacency = graph(5, (0, 1), (1, 2))  # {0, 1, 2} is the largest component, 3 is alone
    assert elect_leader(adjacency, everyone(5), np.array([3])).tolist() == [3]


def test_after_the_leader_dies_the_lowest_index_of_the_largest_component_leads() -> None:
    # Leader 0 dies; it linked {1, 4} and {2, 3, 5}, which fall apart without it.
    adjacency = graph(6, (0, 1), (1, 4), (0, 2), (2, 3), (3, 5))
    alive = np.array([[False, True, True, True, True, True]])
    assert elect_leader(adjacency, alive, np.array([0])).tolist() == [2]  # not 1: its component is smaller


def test_no_leader_yet_elects_one() -> None:
    adjacency = graph(4, (2, 3), (3, 1))
    assert elect_leader(adjacency, everyone(4), np.array([NO_LEADER])).tolist() == [1]


def test_equal_components_go_to_the_one_with_the_lowest_index() -> None:
    # Leader 0 dead; 1 alone; {4, 5} and {2, 3} both of size 2: the tie goes to {2, 3}.
    adjacency = graph(6, (4, 5), (3, 2))
    alive = np.array([[False, True, True, True, True, True]])
    assert elect_leader(adjacency, alive, np.array([0])).tolist() == [2]
    # Everyone isolated: all components of size 1, the lowest living index wins.
    alive = np.array([[False, False, True, True, True, True]])
    assert elect_leader(graph(6), alive, np.array([1])).tolist() == [2]


def test_no_living_drone_means_no_leader() -> None:
    adjacency = graph(3, (0, 1), (1, 2))
    assert elect_leader(adjacency, np.zeros((1, 3), dtype=bool), np.array([1])).tolist() == [NO_LEADER]


def test_election_is_batched_over_groups() -> None:
    adjacency = np.concatenate([graph(4, (0, 1)), graph(4, (2, 3)), graph(4, (1, 2), (2, 3)), graph(4)])
    alive = np.array([[True] * 4, [False, True, True, True], [True, True, True, False], [False] * 4])
    leader = np.array([1, 0, 3, 2])
    # kept (alive); 0 dead -> {2, 3} beats {1}; 3 dead -> {1, 2} beats {0}; nobody alive.
    assert elect_leader(adjacency, alive, leader).tolist() == [1, 2, 1, NO_LEADER]


def test_identical_views_give_identical_leaders() -> None:
    rng = np.random.default_rng(11)
    adjacency = np.broadcast_to(rng.random((1, 10, 10)) < 0.2, (5, 10, 10))
    alive = np.broadcast_to(rng.random((1, 10)) < 0.7, (5, 10))
    result = elect_leader(adjacency, alive, np.full(5, NO_LEADER))
    assert len(set(result.tolist())) == 1 and alive[0, result[0]]


def test_on_a_route_the_head_of_the_largest_component_leads_not_its_lowest_index() -> None:
    # Leader 0 dead; {1, 2, 3} queue along the route with 3 in front, 4 alone even further along.
    adjacency = graph(5, (1, 2), (2, 3))
    alive = np.array([[False, True, True, True, True]])
    progress = np.array([[9.0, 0.5, 1.0, 2.0, 5.0]])
    assert elect_leader(adjacency, alive, np.array([0]), progress).tolist() == [3]  # 4: a smaller component
    assert elect_leader(adjacency, alive, np.array([0])).tolist() == [1]  # no route: the lowest index


def test_successors_level_within_the_margin_go_to_the_lowest_index_and_nan_counts_as_last() -> None:
    adjacency = graph(4, (0, 1), (1, 2), (2, 3))
    alive = everyone(4)
    progress = np.array([[np.nan, 1.95, 2.0, 1.0]])
    assert elect_leader(adjacency, alive, np.array([NO_LEADER]), progress, margin_m=0.1).tolist() == [1]
    assert elect_leader(adjacency, alive, np.array([NO_LEADER]), progress, margin_m=0.01).tolist() == [2]
    # A living leader stays whatever the progress; a progress of the wrong shape is refused.
    assert elect_leader(adjacency, alive, np.array([3]), progress).tolist() == [3]
    with pytest.raises(ValueError, match="progress must have shape"):
        elect_leader(adjacency, alive, np.array([NO_LEADER]), progress[:, :3])


def test_the_monitor_fails_exactly_after_the_timeout_and_resets_when_heard() -> None:
    tick_s = 1.0 / 48.0  # the policy rate: 24 ticks of float-summed 1/48 s make the 0.5 s timeout
    monitor = LeaderMonitor(timeout_s=0.5)
    silent = np.array([False, True])  # group 1 keeps hearing its leader
    for _ in range(23):
        assert monitor.observe(silent, tick_s).tolist() == [False, False]
    assert monitor.silent_s[0] == pytest.approx(23 * tick_s)
    assert monitor.observe(silent, tick_s).tolist() == [True, False]
    assert monitor.failed.tolist() == [True, False]
    assert monitor.observe(np.array([True, False]), tick_s).tolist() == [False, False]  # heard again
    assert monitor.silent_s.tolist() == [0.0, tick_s]


def test_the_monitor_resets_chosen_groups_and_checks_its_input() -> None:
    monitor = LeaderMonitor(timeout_s=0.2)
    monitor.observe(np.array([False, False, False]), 0.3)
    assert monitor.failed.tolist() == [True, True, True]
    monitor.reset(np.array([False, True, False]))  # group 1 took over a new leader
    assert monitor.failed.tolist() == [True, False, True]
    with pytest.raises(ValueError, match="tracks"):
        monitor.observe(np.array([True, True]), 0.1)
    monitor.reset()
    assert monitor.observe(np.array([False, False]), 0.1).tolist() == [False, False]
    with pytest.raises(ValueError, match="timeout_s"):
        LeaderMonitor(timeout_s=0.0)
