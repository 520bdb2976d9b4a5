"""Reward table checks and per-step rewards, each against numbers worked out by hand from the design's table
(swarmation 200, good 40, sensing 10, intra-swarm -80, obstacle -60, boundary -60, too close -30, bad -10,
rebound factor 0.5) and zone radii 0.15 / 0.3 / 0.6 / 2.0 m, drones standing on a line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flightstack.config import ConfigError, Section
from flightstack.reward_table import MUCH_LESS, RewardTable, RewardTableError, validate_priorities
from flightstack.swarm import JoinEvents, SwarmMembership
from flightstack.zones import ZoneRadii
from sim_bullet.rewards import REWARD_COMPONENTS, compute_rewards
from sim_bullet.world import BOUNDARY, DRONE, GROUND, NONE, OBSTACLE

RADII = ZoneRadii(too_close_m=0.15, good_inner_m=0.3, good_outer_m=0.6, sense_m=2.0)
TABLE = RewardTable()
RAY_RANGE_M = 2.0
SHAPING = ("alive_bonus", "lost_penalty", "sensed_count_change", "obstacle_proximity", "drone_proximity")


def line(*xs: float) -> np.ndarray:
    x = np.array(xs, dtype=float)
    return np.abs(x[:, None] - x[None, :])[None]


def no_joins(count: int) -> JoinEvents:
    return JoinEvents(
        joined=np.zeros((1, count), dtype=bool),
        case=np.zeros((1, count), dtype=np.int8),
        added=np.full((1, count), -1),
    )


def step(
    table: RewardTable = TABLE,
    *,
    xs: tuple[float, ...],
    fellows: tuple[tuple[int, int], ...] = (),
    membership: SwarmMembership | None = None,
    events: JoinEvents | None = None,
    **arrays,
) -> dict[str, np.ndarray]:
    """compute_rewards for one group of drones at x positions `xs`; `fellows` (i, j): i counts j.
    Unless given: everyone alive, no collision, one sensed drone each, every ray a miss."""
    n = len(xs)
    if membership is None:
        membership = SwarmMembership(1, n)
        for i, j in fellows:
            membership.member[0, i, j] = True
    inputs = {
        "distance_m": line(*xs),
        "alive": np.ones((1, n), dtype=bool),
        "collision": np.full((1, n), NONE),
        "sensed_prev": np.ones((1, n), dtype=int),
        "sensed_now": np.ones((1, n), dtype=int),
        "sensed_largest": np.ones((1, n), dtype=int),
        "rays_m": np.full((1, n, 4), RAY_RANGE_M),
        "ray_range_m": RAY_RANGE_M,
    }
    inputs.update(arrays)
    return compute_rewards(
        table, RADII, membership=membership, events=no_joins(n) if events is None else events, **inputs
    )


def three_swarm_gains_a_fourth(table: RewardTable, alive: tuple[bool, ...] = (True,) * 4):
    """Drones 0, 1, 2 count each other; this step drone 0 senses drone 3 (single) and adds it."""
    membership = SwarmMembership(1, 4)
    membership.member[0, :3, :3] = True
    distance = line(0.0, 1.0, 2.0, 3.0)
    sensed = np.zeros((1, 4, 4), dtype=bool)
    sensed[0, 0, 3] = True
    events = membership.update(sensed, distance)
    assert events.added[0].tolist() == [3, -1, -1, -1]
    return step(table, xs=(0.0, 1.0, 2.0, 3.0), membership=membership, events=events, alive=np.array([alive]))


def test_report_form_rebound_pays_every_other_member_of_the_joiner() -> None:
    r = three_swarm_gains_a_fourth(TABLE)
    assert r["swarmation"][0].tolist() == [200.0, 0.0, 0.0, 0.0]
    assert r["rebound"][0].tolist() == [0.0, 100.0, 100.0, 100.0]  # 0.5 * 200 to 1, 2 and the newcomer 3


def test_code_form_rebound_pays_the_joiner_by_its_new_set_size() -> None:
    r = three_swarm_gains_a_fourth(dataclasses.replace(TABLE, rebound_form="code"))
    assert r["swarmation"][0].tolist() == [200.0, 0.0, 0.0, 0.0]
    assert r["rebound"][0].tolist() == [300.0, 0.0, 0.0, 0.0]  # 200 * 0.5 * (4 - 1): 500 in all
    assert (r["swarmation"] + r["rebound"])[0, 0] == 500.0


def test_rebound_skips_members_not_alive() -> None:
    r = three_swarm_gains_a_fourth(TABLE, alive=(True, True, False, True))
    assert r["rebound"][0].tolist() == [0.0, 100.0, 0.0, 100.0]
    code = three_swarm_gains_a_fourth(dataclasses.replace(TABLE, rebound_form="code"), (True, True, False, True))
    assert code["rebound"][0].tolist() == [200.0, 0.0, 0.0, 0.0]  # 200 * 0.5 * 2 alive fellows


def test_two_singles_joining_each_other_get_swarmation_and_a_rebound_each() -> None:
    membership = SwarmMembership(1, 2)
    events = membership.update(~np.eye(2, dtype=bool)[None], line(0.0, 3.0))
    for form, rebound in (("report", 100.0), ("code", 100.0)):
        table = dataclasses.replace(TABLE, rebound_form=form, rebound_factor=0.5)
        r = step(table, xs=(0.0, 3.0), membership=membership, events=events)
        assert r["swarmation"][0].tolist() == [200.0, 200.0]
        assert r["rebound"][0].tolist() == [rebound, rebound]
    quarter = step(dataclasses.replace(TABLE, rebound_factor=0.25), xs=(0.0, 3.0), membership=membership, events=events)
    assert quarter["rebound"][0].tolist() == [50.0, 50.0]


def test_zone_rewards_count_members_only() -> None:
    stranger = step(xs=(0.0, 0.1))
    for name in ("too_close", "bad_region", "good_region", "sensing_zone"):
        assert not stranger[name].any(), name
    fellow = step(xs=(0.0, 0.1), fellows=((0, 1),))
    assert fellow["too_close"][0].tolist() == [-30.0, 0.0]  # 1 does not count 0


def test_each_zone_flag_pays_once_per_step_and_flags_add_up() -> None:
    r = step(xs=(0.0, 0.05, 0.1), fellows=((0, 1), (0, 2)))
    assert r["too_close"][0, 0] == -30.0  # two members too close, one penalty
    xs = (0.0, 0.1, 0.2, 0.5, 1.5, 3.0)  # too close, bad, good, sensing, outside
    r = step(xs=xs, fellows=tuple((0, j) for j in range(1, 6)))
    assert [r[name][0, 0] for name in ("too_close", "bad_region", "good_region", "sensing_zone")] == [
        -30.0,
        -10.0,
        40.0,
        10.0,
    ]
    assert r["total"][0, 0] == 10.0
    assert not r["total"][0, 1:].any()


def test_zone_rewards_ignore_members_not_alive() -> None:
    r = step(xs=(0.0, 0.1), fellows=((0, 1),), alive=np.array([[True, False]]))
    assert r["too_close"][0, 0] == 0.0


def test_collision_codes_map_to_their_penalties_once() -> None:
    table = dataclasses.replace(TABLE, boundary_collision=-70.0, ground_collision=-65.0)
    r = step(table, xs=(0.0, 10.0, 20.0, 30.0, 40.0), collision=np.array([[NONE, GROUND, OBSTACLE, BOUNDARY, DRONE]]))
    assert r["ground_collision"][0].tolist() == [0.0, -65.0, 0.0, 0.0, 0.0]
    assert r["obstacle_collision"][0].tolist() == [0.0, 0.0, -60.0, 0.0, 0.0]
    assert r["boundary_collision"][0].tolist() == [0.0, 0.0, 0.0, -70.0, 0.0]
    assert r["intra_swarm_collision"][0].tolist() == [0.0, 0.0, 0.0, 0.0, -80.0]
    assert r["total"][0].tolist() == [0.0, -65.0, -60.0, -70.0, -80.0]


def test_a_colliding_drone_also_gets_the_other_terms_of_its_step() -> None:
    r = step(xs=(0.0, 0.5), fellows=((0, 1),), collision=np.array([[OBSTACLE, NONE]]))
    assert r["total"][0, 0] == -60.0 + 40.0


def test_drones_not_alive_at_the_start_get_nothing() -> None:
    everything_on = dataclasses.replace(TABLE, **dict.fromkeys(SHAPING, True))
    membership = SwarmMembership(1, 2)
    events = membership.update(~np.eye(2, dtype=bool)[None], line(0.0, 0.1))
    r = step(
        everything_on,
        xs=(0.0, 0.1),
        membership=membership,
        events=events,
        alive=np.array([[True, False]]),
        collision=np.array([[NONE, DRONE]]),
        sensed_now=np.zeros((1, 2), dtype=int),
        rays_m=np.zeros((1, 2, 4)),
    )
    for name in REWARD_COMPONENTS:
        assert r[name][0, 1] == 0.0, name
    assert r["swarmation"][0, 0] == 200.0


def test_total_is_the_sum_of_the_components_batched() -> None:
    rng = np.random.default_rng(3)
    groups, drones = 3, 5
    positions = rng.uniform(0.0, 2.0, (groups, drones, 2))
    distance = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=-1)
    membership = SwarmMembership(groups, drones)
    sensed = (distance <= RADII.sense_m) & ~np.eye(drones, dtype=bool)
    membership.update(sensed, distance)
    events = membership.update(sensed, distance)
    table = dataclasses.replace(TABLE, **dict.fromkeys(SHAPING, True))
    counts = rng.integers(0, drones, (3, groups, drones))
    r = compute_rewards(
        table,
        RADII,
        distance_m=distance,
        alive=rng.random((groups, drones)) < 0.8,
        membership=membership,
        events=events,
        collision=rng.integers(0, 5, (groups, drones)),
        sensed_prev=counts[0],
        sensed_now=counts[1],
        sensed_largest=counts.max(axis=0),
        rays_m=rng.uniform(0.0, 3.0, (groups, drones, 12)),
        ray_range_m=RAY_RANGE_M,
    )
    assert tuple(r) == REWARD_COMPONENTS
    for name in REWARD_COMPONENTS:
        assert r[name].shape == (groups, drones) and r[name].dtype == np.float64, name
    parts = np.sum([r[name] for name in REWARD_COMPONENTS if name != "total"], axis=0)
    np.testing.assert_allclose(r["total"], parts)
    assert np.count_nonzero(r["total"]) > 0


# Three drones at 0, 0.5 and 1.5 m, each alone in its set, four rays each: the Unity code's shaping, by hand.
# Divisor (sensed now + 4 rays) = [5, 6, 4]; the lost penalty is added undivided.
SHAPING_INPUTS = {
    "sensed_prev": np.array([[0, 2, 1]]),
    "sensed_now": np.array([[1, 2, 0]]),
    "sensed_largest": np.array([[1, 2, 2]]),
    "rays_m": np.array([[[0.3, 0.6, 0.0, np.inf], [RAY_RANGE_M, np.nan, 0.45, 5.0], [RAY_RANGE_M] * 4]]),
}
SHAPING_EXPECTED = {
    "alive_bonus": [0.1 / 5, 0.1 / 6, 0.1 / 4],
    "lost_penalty": [0.0, 0.0, -1.0],
    # 0: count rose, +20; 1: set size 1 < largest 2, -5; 2: 2 below largest, -0.1 * 2, and -5
    "sensed_count_change": [20.0 / 5, -5.0 / 6, -5.2 / 4],
    # (1 / ratio) * (d / r_sense - ratio) = d / 0.6 - 1 for d < 0.6: 0.3 -> -0.5, 0.6 -> 0, 0 -> -1; 0.45 -> -0.25
    "obstacle_proximity": [-1.5 / 5, -0.25 / 6, 0.0],
    # drones closer than r_out (0.6 m), members or not
    "drone_proximity": [1 / 5, 1 / 6, 0.0],
}


@pytest.mark.parametrize("switch", SHAPING)
def test_each_shaping_switch_changes_only_its_own_component(switch: str) -> None:
    off = step(xs=(0.0, 0.5, 1.5), **SHAPING_INPUTS)
    on = step(dataclasses.replace(TABLE, **{switch: True}), xs=(0.0, 0.5, 1.5), **SHAPING_INPUTS)
    assert on[switch][0] == pytest.approx(SHAPING_EXPECTED[switch])
    assert not off[switch].any()
    for name in REWARD_COMPONENTS:
        if name not in (switch, "total"):
            assert np.array_equal(on[name], off[name]), name
    np.testing.assert_allclose(on["total"] - off["total"], on[switch])


def test_obstacle_proximity_treats_a_reading_at_the_ray_range_as_a_miss() -> None:
    table = dataclasses.replace(TABLE, obstacle_proximity=True)
    r = step(table, xs=(0.0,), rays_m=np.array([[[0.5, 0.25]]]), ray_range_m=0.5, sensed_now=np.zeros((1, 1), int))
    assert r["obstacle_proximity"][0, 0] == pytest.approx((0.25 / 0.6 - 1) / 2)


def test_the_seed_table_is_the_default_and_passes() -> None:
    validate_priorities(TABLE)
    assert (TABLE.swarmation, TABLE.good_region, TABLE.sensing_zone) == (200.0, 40.0, 10.0)
    assert (TABLE.intra_swarm_collision, TABLE.obstacle_collision, TABLE.boundary_collision) == (-80.0, -60.0, -60.0)
    assert (TABLE.too_close, TABLE.bad_region, TABLE.rebound_factor) == (-30.0, -10.0, 0.5)
    assert TABLE.rebound_form == "report" and not any(getattr(TABLE, name) for name in SHAPING)
    assert MUCH_LESS * abs(TABLE.obstacle_collision) <= abs(TABLE.intra_swarm_collision)


@pytest.mark.parametrize(
    ("rule", "change"),
    [
        ("|swarmation| > |intra_swarm_collision|", {"intra_swarm_collision": -250.0}),
        ("|swarmation| > |obstacle_collision|", {"obstacle_collision": -200.0, "intra_swarm_collision": -250.0}),
        ("|swarmation| > |boundary_collision|", {"boundary_collision": -200.0}),
        ("|swarmation| > |ground_collision|", {"ground_collision": -200.0}),
        ("|intra_swarm_collision| > |good_region|", {"intra_swarm_collision": -40.0}),
        ("|obstacle_collision| > |good_region|", {"obstacle_collision": -40.0}),
        ("|boundary_collision| > |good_region|", {"boundary_collision": -40.0}),
        ("|ground_collision| > |good_region|", {"ground_collision": -40.0}),
        ("|bad_region| < |too_close|", {"bad_region": -30.0}),
        ("|too_close| < |obstacle_collision|", {"too_close": -60.0}),
        ("|obstacle_collision| * MUCH_LESS", {"obstacle_collision": -65.0}),  # 65 * 1.25 = 81.25 > 80
        ("good_region > |bad_region|", {"good_region": 20.0, "bad_region": -20.0, "too_close": -25.0}),
        ("swarmation must be > 0", {"swarmation": -200.0}),
        ("good_region must be > 0", {"good_region": -40.0}),
        ("sensing_zone must be > 0", {"sensing_zone": 0.0}),
        ("intra_swarm_collision must be < 0", {"intra_swarm_collision": 80.0}),
        ("obstacle_collision must be < 0", {"obstacle_collision": 60.0}),
        ("boundary_collision must be < 0", {"boundary_collision": 60.0}),
        ("ground_collision must be < 0", {"ground_collision": 60.0}),
        ("too_close must be < 0", {"too_close": 30.0}),
        ("bad_region must be < 0", {"bad_region": 10.0}),
        ("rebound_factor must be in [0, 1]", {"rebound_factor": 1.5}),
        ("rebound_factor must be in [0, 1]", {"rebound_factor": -0.1}),
        ("rebound_form must be one of", {"rebound_form": "both"}),
        ("alive_bonus must be true or false", {"alive_bonus": 1}),
        ("swarmation must be a finite number", {"swarmation": float("nan")}),
    ],
)
def test_a_table_breaking_a_rule_is_rejected_naming_it(rule: str, change: dict) -> None:
    with pytest.raises(RewardTableError) as caught:
        validate_priorities(dataclasses.replace(TABLE, **change))
    assert any(line.startswith(rule) for line in caught.value.broken), caught.value.broken
    assert rule in str(caught.value)


def test_much_less_allows_exactly_the_factor() -> None:
    validate_priorities(dataclasses.replace(TABLE, obstacle_collision=-64.0))  # 64 * 1.25 = 80


def test_every_broken_rule_is_listed() -> None:
    with pytest.raises(RewardTableError) as caught:
        validate_priorities(dataclasses.replace(TABLE, bad_region=-35.0, rebound_factor=2.0))
    assert caught.value.broken == (
        "|bad_region| < |too_close|",
        "rebound_factor must be in [0, 1], got 2.0",
    )


def section(data: dict, path: str = "rewards") -> Section:
    return Section(data, "/fake/scenarios/narrow.yaml", path)


def test_from_section_reads_every_field_by_name() -> None:
    data = {
        "swarmation": 300,
        "rebound_factor": 0.25,
        "rebound_form": "code",
        "ground_collision": -70.0,
        **dict.fromkeys(SHAPING, True),
    }
    table = RewardTable.from_section(section(data))
    assert table == dataclasses.replace(TABLE, **data)
    assert isinstance(table.swarmation, float)
    assert RewardTable.from_section(section({})) == TABLE


def test_from_section_rejects_broken_priorities_naming_file_and_key() -> None:
    with pytest.raises(ConfigError) as caught:
        RewardTable.from_section(section({"too_close": -90.0}))
    assert caught.value.source == "/fake/scenarios/narrow.yaml"
    assert caught.value.key == "rewards"
    assert "|too_close| < |obstacle_collision|" in caught.value.reason
    with pytest.raises(ConfigError) as caught:
        RewardTable.from_section(section({"too_close": -90.0}, path=""))
    assert caught.value.key == "rewards"


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"swarmaton": 200.0}, "rewards.swarmaton"),
        ({"alive_bonus": "yes"}, "rewards.alive_bonus"),
        ({"swarmation": "lots"}, "rewards.swarmation"),
        ({"rebound_form": "both"}, "rewards.rebound_form"),
    ],
)
def test_from_section_rejects_bad_keys_naming_file_and_key(data: dict, key: str) -> None:
    with pytest.raises(ConfigError) as caught:
        RewardTable.from_section(section(data))
    assert caught.value.source == "/fake/scenarios/narrow.yaml"
    assert caught.value.key == key


def test_drone_proximity_counts_only_drones_strictly_inside_r_out() -> None:
    table = dataclasses.replace(TABLE, drone_proximity=True)
    inside = np.nextafter(RADII.good_outer_m, 0.0)
    r = step(table, xs=(0.0, RADII.good_outer_m, -inside), sensed_now=np.zeros((1, 3), int))
    assert r["drone_proximity"][0, 0] == pytest.approx(1 / 4)  # only the drone just inside; divisor 0 + 4 rays


def test_leader_group_pays_followers_linked_to_the_leader_only() -> None:
    table = dataclasses.replace(TABLE, leader_group=20.0)
    # 0 (leader) - 1 - 2 are chained within the 2 m sensing radius; 3 and 4 are a pair left 5 m behind.
    xs = (0.0, 1.5, 3.0, 8.0, 8.5)
    r = step(table, xs=xs, leader=np.array([0]))
    assert r["leader_group"][0].tolist() == [0.0, 20.0, 20.0, 0.0, 0.0]
    assert r["total"][0, 1] - r["total"][0, 3] == pytest.approx(20.0)
    # a chain broken by a dead link: drone 1 out, drone 2 is 3 m from the leader
    alive = np.array([[True, False, True, True, True]])
    assert step(table, xs=xs, leader=np.array([0]), alive=alive)["leader_group"][0].tolist() == [0.0] * 5
    # no leader (before a takeover), or the term switched off: nothing
    assert not step(table, xs=xs, leader=np.array([-1]))["leader_group"].any()
    assert not step(TABLE, xs=xs, leader=np.array([0]))["leader_group"].any()


def test_leader_group_must_not_be_negative_nor_outweigh_a_collision() -> None:
    with pytest.raises(RewardTableError, match="leader_group must be >= 0"):
        validate_priorities(dataclasses.replace(TABLE, leader_group=-1.0))
    with pytest.raises(RewardTableError, match=r"\|intra_swarm_collision\| > leader_group"):
        validate_priorities(dataclasses.replace(TABLE, leader_group=100.0))
