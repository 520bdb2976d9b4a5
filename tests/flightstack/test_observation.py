"""Observation spec and builder: layout, spec id and metadata, the three neighbour-slot policies, sensing
range, heading-frame invariance, dead drones and the leader block, each checked against values worked out
by hand or by a per-drone brute force written independently of the vectorised builder."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flightstack.observation import (
    METADATA_PREFIX,
    OBSERVATION_VERSION,
    SLOT_POLICIES,
    ObservationInputs,
    ObservationSpec,
    ObservationSpecError,
    build_observations,
    build_own_observation,
    count_neighbours,
    decode,
    update_sensed_counts,
)

FENCE = [-5.0, 5.0, -4.0, 4.0]


def inputs_for(
    pos,
    *,
    vel=None,
    yaw=None,
    alive=None,
    rays=None,
    rays_count: int = 0,
    geofence=None,
    counts=None,
    leader=None,
    waypoint=None,
    role=None,
) -> ObservationInputs:
    """Inputs for positions (N, 3) (one group) or (G, N, 3); everything else defaults to a quiet situation."""
    pos = np.asarray(pos, dtype=float)
    if pos.ndim == 2:
        pos = pos[None]
    groups, drones = pos.shape[:2]

    def full(value, shape, fill, dtype=float):
        if value is None:
            return np.full(shape, fill, dtype=dtype)
        return np.broadcast_to(np.asarray(value, dtype=dtype), shape).copy()

    return ObservationInputs(
        pos_m=pos,
        vel_m_s=full(vel, (groups, drones, 3), 0.0),
        yaw_rad=full(yaw, (groups, drones), 0.0),
        alive=full(alive, (groups, drones), True, bool),
        rays_m=full(rays, (groups, drones, rays_count), np.inf),
        geofence_m=full(geofence, (groups, 4), 0.0) if geofence is not None else np.tile(FENCE, (groups, 1)),
        sensed_counts=full(counts, (groups, drones, 3), 0, int),
        leader=full(leader, (groups,), -1, int),
        leader_waypoint_m=full(waypoint, (groups, 3), 0.0),
        role=full(role, (groups, drones), 0, int),
    )


def heading_frame(vector, yaw: float) -> np.ndarray:
    """A world vector seen from a drone with this yaw, written out by hand."""
    x, y, *z = vector
    return np.array([math.cos(yaw) * x + math.sin(yaw) * y, -math.sin(yaw) * x + math.cos(yaw) * y, *z])


def brute_force_neighbours(spec: ObservationSpec, inputs: ObservationInputs, g: int, i: int) -> np.ndarray:
    """(count, dims) expected relative positions of the neighbours drone i of group g observes."""
    pos, alive = inputs.pos_m[g], inputs.alive[g]
    found = []
    for j in range(len(pos)):
        if j == i or not alive[j]:
            continue
        offset = pos[j] - pos[i]
        distance = float(np.linalg.norm(offset[: spec.dims]))
        if distance <= spec.sense_m:
            found.append((distance, j, heading_frame(offset, inputs.yaw_rad[g, i])[: spec.dims] / spec.sense_m))
    found.sort(key=lambda item: (item[0], item[1]))
    return np.array([rel for _, _, rel in found[: spec.neighbour_slots]]).reshape(-1, spec.dims)


def random_situation(rng: np.random.Generator, groups: int, drones: int, rays: int = 0) -> ObservationInputs:
    pos = rng.uniform(-2.0, 2.0, (groups, drones, 3))
    pos[..., 2] = rng.uniform(0.5, 1.5, (groups, drones))
    return inputs_for(
        pos,
        vel=rng.normal(0.0, 0.5, (groups, drones, 3)),
        yaw=rng.uniform(-math.pi, math.pi, (groups, drones)),
        alive=rng.random((groups, drones)) > 0.2,
        rays=rng.uniform(0.0, 3.0, (groups, drones, rays)),
        rays_count=rays,
        counts=rng.integers(0, drones, (groups, drones, 3)),
        leader=rng.integers(-1, drones, groups),
        waypoint=rng.uniform(-4.0, 4.0, (groups, 3)),
        role=rng.integers(0, 2, (groups, drones)),
    )


def sorted_rows(rows: np.ndarray) -> np.ndarray:
    return rows[np.lexsort(rows.T[::-1])] if len(rows) else rows


# --- spec ---------------------------------------------------------------------------------------------


def test_layout_has_the_named_blocks_in_order_with_their_sizes() -> None:
    spec = ObservationSpec(neighbour_slots=5, rays=12, dims=2)
    assert spec.layout() == [
        ("own_velocity", 2),
        ("neighbour_position", 10),
        ("neighbour_velocity", 10),
        ("neighbour_mask", 5),
        ("rays", 12),
        ("boundary", 4),
        ("heading", 2),
        ("formation", 3),
        ("leader", 5),
        ("role", 2),
    ]
    assert spec.size == 2 + 10 + 10 + 5 + 12 + 4 + 2 + 3 + 5 + 2 == 55
    spec3 = ObservationSpec(neighbour_slots=5, rays=12, dims=3)
    assert dict(spec3.layout())["leader"] == 7
    assert spec3.size == 3 + 15 + 15 + 5 + 12 + 4 + 2 + 3 + 7 + 2 == 68
    slices = spec.slices()
    assert slices["own_velocity"] == slice(0, 2) and slices["rays"] == slice(27, 39) and slices["role"] == slice(53, 55)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"neighbour_slots": 0}, "neighbour_slots"),
        ({"neighbour_slots": 2.5}, "neighbour_slots"),
        ({"neighbour_slots": True}, "neighbour_slots"),
        ({"rays": -1}, "rays"),
        ({"dims": 1}, "dims"),
        ({"dims": 4}, "dims"),
        ({"slot_policy": "sorted"}, "slot_policy"),
        ({"sense_m": 0.0}, "sense_m"),
        ({"sense_m": math.inf}, "sense_m"),
        ({"sense_m": "2"}, "sense_m"),
        ({"max_speed_m_s": -1.0}, "max_speed_m_s"),
        ({"ray_range_m": math.nan}, "ray_range_m"),
    ],
)
def test_an_invalid_spec_field_is_refused_by_name(change, field) -> None:
    values = {"neighbour_slots": 4, "rays": 8, **change}
    with pytest.raises(ObservationSpecError, match=f"^{field}:"):
        ObservationSpec(**values)


@pytest.mark.parametrize(
    "change",
    [
        {"neighbour_slots": 5},
        {"rays": 9},
        {"dims": 3},
        {"slot_policy": "zero-fill"},
        {"slot_policy": "nearest-first"},
        {"sense_m": 2.5},
        {"sense_m": 2.0000001},
        {"max_speed_m_s": 1.5},
        {"ray_range_m": 3.0},
    ],
)
def test_the_spec_id_changes_when_any_field_changes(change) -> None:
    base = ObservationSpec(neighbour_slots=4, rays=8)
    assert base.spec_id == f"{OBSERVATION_VERSION}/K4/R8/D2/random-slots/s2/v1/r2"
    changed = dataclasses.replace(base, **change)
    assert changed.spec_id != base.spec_id
    assert ObservationSpec(neighbour_slots=4, rays=8).spec_id == base.spec_id


@pytest.mark.parametrize(
    "spec",
    [
        ObservationSpec(neighbour_slots=6, rays=12),
        ObservationSpec(neighbour_slots=3, rays=0, dims=3, slot_policy="nearest-first", sense_m=0.1 + 0.2),
        ObservationSpec(neighbour_slots=1, rays=4, slot_policy="zero-fill", max_speed_m_s=1 / 3, ray_range_m=1e-3),
    ],
)
def test_metadata_round_trips_exactly(spec) -> None:
    metadata = spec.to_metadata()
    assert all(isinstance(key, str) and isinstance(value, str) for key, value in metadata.items())
    assert metadata[METADATA_PREFIX + "spec_id"] == spec.spec_id
    assert metadata[METADATA_PREFIX + "version"] == OBSERVATION_VERSION
    back = ObservationSpec.from_metadata({**metadata, "action.version": "something else"})
    assert back == spec and back.sense_m == spec.sense_m and back.spec_id == spec.spec_id


def test_metadata_with_an_unknown_version_a_missing_or_a_bad_entry_is_refused_by_name() -> None:
    metadata = ObservationSpec(neighbour_slots=4, rays=8).to_metadata()
    with pytest.raises(ObservationSpecError, match=r"observation\.version: unknown observation version 'swarm-obs-v0'"):
        ObservationSpec.from_metadata({**metadata, METADATA_PREFIX + "version": "swarm-obs-v0"})
    for key in ("version", "neighbour_slots", "slot_policy", "sense_m", "spec_id", "layout"):
        partial = {k: v for k, v in metadata.items() if k != METADATA_PREFIX + key}
        with pytest.raises(ObservationSpecError, match=rf"observation\.{key}: missing"):
            ObservationSpec.from_metadata(partial)
    with pytest.raises(ObservationSpecError, match=r"observation\.rays: malformed"):
        ObservationSpec.from_metadata({**metadata, METADATA_PREFIX + "rays": "eight"})
    with pytest.raises(ObservationSpecError, match=r"observation\.sense_m: must be finite"):
        ObservationSpec.from_metadata({**metadata, METADATA_PREFIX + "sense_m": "-2.0"})
    with pytest.raises(ObservationSpecError, match=r"observation\.spec_id: .* disagrees"):
        ObservationSpec.from_metadata({**metadata, METADATA_PREFIX + "ray_range_m": "3.0"})
    with pytest.raises(ObservationSpecError, match=r"observation\.layout: disagrees"):
        ObservationSpec.from_metadata({**metadata, METADATA_PREFIX + "layout": '[["rays", 8]]'})
    with pytest.raises(ObservationSpecError, match=r"observation\.layout: malformed"):
        ObservationSpec.from_metadata({**metadata, METADATA_PREFIX + "layout": "not json"})


# --- neighbour slots ----------------------------------------------------------------------------------


@pytest.mark.parametrize("policy", SLOT_POLICIES)
@pytest.mark.parametrize(("slots", "dims"), [(8, 2), (3, 2), (4, 3)])
def test_every_sensed_neighbour_appears_exactly_once_and_the_mask_agrees(policy, slots, dims) -> None:
    spec = ObservationSpec(neighbour_slots=slots, rays=0, dims=dims, slot_policy=policy, sense_m=2.5)
    situation_rng = np.random.default_rng(7)
    inputs = random_situation(situation_rng, groups=60, drones=7)
    obs = build_observations(spec, inputs, np.random.default_rng(1))
    blocks = decode(spec, obs)
    checked_full = 0
    for g in range(60):
        for i in range(7):
            if not inputs.alive[g, i]:
                continue
            truth = brute_force_neighbours(spec, inputs, g, i)
            mask = blocks["neighbour_mask"][g, i]
            assert set(np.unique(mask)) <= {0.0, 1.0}
            assert mask.sum() == len(truth)
            filled = blocks["neighbour_position"][g, i][mask == 1.0]
            np.testing.assert_allclose(sorted_rows(filled), sorted_rows(truth), atol=1e-6)
            assert not blocks["neighbour_position"][g, i][mask == 0.0].any()
            assert not blocks["neighbour_velocity"][g, i][mask == 0.0].any()
            checked_full += len(truth) == slots
    if slots < 6:
        assert checked_full > 0  # some observers had more candidates than slots


def test_random_slots_are_a_fresh_arrangement_each_call_and_reproducible_from_the_seed() -> None:
    spec = ObservationSpec(neighbour_slots=6, rays=0)
    inputs = random_situation(np.random.default_rng(3), groups=20, drones=6)
    first = build_observations(spec, inputs, np.random.default_rng(10))
    again = build_observations(spec, inputs, np.random.default_rng(10))
    np.testing.assert_array_equal(first, again)
    other = build_observations(spec, inputs, np.random.default_rng(11))
    assert not np.array_equal(decode(spec, first)["neighbour_mask"], decode(spec, other)["neighbour_mask"])
    rng = np.random.default_rng(12)
    consecutive = [decode(spec, build_observations(spec, inputs, rng))["neighbour_mask"] for _ in range(2)]
    assert not np.array_equal(*consecutive)


def test_a_single_neighbour_lands_in_every_slot_about_equally_often() -> None:
    spec = ObservationSpec(neighbour_slots=4, rays=0)
    inputs = inputs_for([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    rng = np.random.default_rng(5)
    hits = np.zeros(4)
    for _ in range(400):
        hits += decode(spec, build_observations(spec, inputs, rng))["neighbour_mask"][0, 0]
    assert hits.sum() == 400
    assert hits.min() > 60  # 100 expected per slot


def test_zero_fill_puts_neighbours_in_index_order_in_the_first_slots() -> None:
    spec = ObservationSpec(neighbour_slots=4, rays=0, slot_policy="zero-fill")
    # Drone 0 senses 1 (1.5 m), 2 (0.5 m) and 3 (1.0 m); drone 4 is out of range.
    pos = [[0, 0, 1], [1.5, 0, 1], [0, 0.5, 1], [-1.0, 0, 1], [3.0, 0, 1]]
    blocks = decode(spec, build_observations(spec, inputs_for(pos)))
    np.testing.assert_allclose(
        blocks["neighbour_position"][0, 0], [[0.75, 0.0], [0.0, 0.25], [-0.5, 0.0], [0.0, 0.0]], atol=1e-7
    )
    assert blocks["neighbour_mask"][0, 0].tolist() == [1, 1, 1, 0]


def test_nearest_first_sorts_neighbours_by_distance() -> None:
    spec = ObservationSpec(neighbour_slots=4, rays=0, slot_policy="nearest-first")
    pos = [[0, 0, 1], [1.5, 0, 1], [0, 0.5, 1], [-1.0, 0, 1], [3.0, 0, 1]]
    blocks = decode(spec, build_observations(spec, inputs_for(pos)))
    np.testing.assert_allclose(
        blocks["neighbour_position"][0, 0], [[0.0, 0.25], [-0.5, 0.0], [0.75, 0.0], [0.0, 0.0]], atol=1e-7
    )
    assert blocks["neighbour_mask"][0, 0].tolist() == [1, 1, 1, 0]


@pytest.mark.parametrize("policy", SLOT_POLICIES)
def test_more_sensed_neighbours_than_slots_keeps_the_nearest(policy) -> None:
    spec = ObservationSpec(neighbour_slots=2, rays=0, slot_policy=policy)
    pos = [[0, 0, 1], [1.8, 0, 1], [0, 0.4, 1], [-1.2, 0, 1], [0, -1.9, 1]]
    blocks = decode(spec, build_observations(spec, inputs_for(pos), np.random.default_rng(0)))
    kept = sorted_rows(blocks["neighbour_position"][0, 0])
    np.testing.assert_allclose(kept, sorted_rows(np.array([[0.0, 0.2], [-0.6, 0.0]])), atol=1e-7)
    assert blocks["neighbour_mask"][0, 0].sum() == 2


@pytest.mark.parametrize("policy", SLOT_POLICIES)
def test_neighbours_beyond_the_sensing_radius_or_dead_are_absent(policy) -> None:
    spec = ObservationSpec(neighbour_slots=4, rays=0, slot_policy=policy, sense_m=2.0)
    # 1 is just inside, 2 just outside, 3 inside but dead (its estimate is NaN, as a lost peer's may be).
    pos = [[0, 0, 1], [0, 1.99, 1], [2.01, 0, 1], [np.nan, np.nan, np.nan]]
    inputs = inputs_for(pos, alive=[True, True, True, False])
    blocks = decode(spec, build_observations(spec, inputs, np.random.default_rng(0)))
    assert blocks["neighbour_mask"][0, 0].sum() == 1
    assert sorted_rows(blocks["neighbour_position"][0, 0])[-1] == pytest.approx([0.0, 0.995])
    assert np.isfinite(build_observations(spec, inputs, np.random.default_rng(0))).all()
    assert count_neighbours(spec, inputs.pos_m, inputs.alive).tolist() == [[1, 1, 0, 0]]


def test_planar_specs_measure_planar_distance_and_3d_specs_measure_3d_distance() -> None:
    pos = [[0, 0, 0.5], [1.0, 0, 2.5]]  # 1 m apart horizontally, 2 m vertically
    planar = ObservationSpec(neighbour_slots=2, rays=0, dims=2, slot_policy="nearest-first")
    spatial = ObservationSpec(neighbour_slots=2, rays=0, dims=3, slot_policy="nearest-first")
    planar_blocks = decode(planar, build_observations(planar, inputs_for(pos)))
    assert planar_blocks["neighbour_position"][0, 0, 0] == pytest.approx([0.5, 0.0])
    assert decode(spatial, build_observations(spatial, inputs_for(pos)))["neighbour_mask"][0, 0].sum() == 0
    near = [[0, 0, 0.5], [1.0, 0, 1.5]]
    spatial_blocks = decode(spatial, build_observations(spatial, inputs_for(near, yaw=[math.pi / 2, 0.0])))
    assert spatial_blocks["neighbour_position"][0, 0, 0] == pytest.approx([0.0, -0.5, 0.5], abs=1e-7)


# --- frames and blocks --------------------------------------------------------------------------------


@pytest.mark.parametrize("dims", [2, 3])
def test_rotating_and_shifting_the_whole_world_changes_only_heading_and_boundary(dims) -> None:
    spec = ObservationSpec(neighbour_slots=4, rays=6, dims=dims, sense_m=2.5)
    base = random_situation(np.random.default_rng(21), groups=30, drones=6, rays=6)
    angle = 1.1
    turn = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    shift = np.array([3.0, -2.0, 0.7])
    turned = dataclasses.replace(
        base,
        pos_m=base.pos_m @ turn.T + shift,
        vel_m_s=base.vel_m_s @ turn.T,
        yaw_rad=base.yaw_rad + angle,
        leader_waypoint_m=base.leader_waypoint_m @ turn.T + shift,
    )
    before = decode(spec, build_observations(spec, base, np.random.default_rng(4)))
    after = decode(spec, build_observations(spec, turned, np.random.default_rng(4)))
    for name, _ in spec.layout():
        if name in ("heading", "boundary"):
            continue
        np.testing.assert_allclose(after[name], before[name], atol=1e-5, err_msg=name)
    alive = base.alive
    assert not np.allclose(after["heading"][alive], before["heading"][alive])
    assert before["leader_known"].sum() > 0 and before["neighbour_mask"].sum() > 0


def test_each_block_holds_its_normalised_value() -> None:
    spec = ObservationSpec(neighbour_slots=2, rays=3, slot_policy="nearest-first", sense_m=2.0, max_speed_m_s=0.5)
    yaw = math.pi / 2  # drone 0 faces north: its forward is world +y, its left is world -x
    inputs = inputs_for(
        [[4.0, 1.0, 1.0], [4.0, 2.0, 1.2]],
        vel=[[0.0, 0.25, 0.0], [0.5, 0.25, 0.0]],
        yaw=[yaw, 0.0],
        rays=[[0.5, 9.0, np.inf], [-0.1, 2.0, 1.0]],
        rays_count=3,
        geofence=[-5.0, 5.0, -4.0, 4.0],
        counts=[[1, 2, 4], [0, 0, 0]],
        role=[0, 1],
    )
    blocks = decode(spec, build_observations(spec, inputs))
    np.testing.assert_allclose(blocks["own_velocity"][0], [[0.5, 0.0], [1.0, 0.5]], atol=1e-7)
    assert blocks["neighbour_position"][0, 0, 0] == pytest.approx([0.5, 0.0], abs=1e-7)  # 1 m ahead
    assert blocks["neighbour_velocity"][0, 0, 0] == pytest.approx([0.0, -1.0], abs=1e-7)  # drifting to its right
    np.testing.assert_allclose(blocks["rays"][0], [[0.25, 1.0, 1.0], [0.0, 1.0, 0.5]])
    # East 1 m / 2 = 0.5; west 9 m -> 1; north 3 m -> 1; south 5 m -> 1 (world axes, not heading frame).
    assert blocks["boundary"][0, 0] == pytest.approx([0.5, 1.0, 1.0, 1.0])
    assert blocks["boundary"][0, 1] == pytest.approx([0.5, 1.0, 1.0, 1.0])
    assert blocks["heading"][0, 0] == pytest.approx([0.0, 1.0], abs=1e-7)
    assert blocks["heading"][0, 1] == pytest.approx([1.0, 0.0])
    assert blocks["formation"][0, 0] == pytest.approx([0.5, 1.0, 2.0])
    assert blocks["role"][0].tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert obs_dtype_and_shape(spec, inputs) == (np.float32, (1, 2, spec.size))


def obs_dtype_and_shape(spec: ObservationSpec, inputs: ObservationInputs) -> tuple[type, tuple[int, ...]]:
    obs = build_observations(spec, inputs)
    return obs.dtype.type, obs.shape


def test_a_dead_drone_observes_all_zeros_and_does_not_disturb_the_others() -> None:
    spec = ObservationSpec(neighbour_slots=3, rays=4)
    inputs = random_situation(np.random.default_rng(8), groups=5, drones=5, rays=4)
    inputs.alive[:] = True
    inputs.alive[2, 1] = False
    inputs.pos_m[2, 1] = np.nan
    inputs.rays_m[2, 1] = np.nan
    obs = build_observations(spec, inputs, np.random.default_rng(0))
    assert not obs[2, 1].any()
    assert np.isfinite(obs).all()
    assert all(obs[g, i].any() for g in range(5) for i in range(5) if (g, i) != (2, 1))


def test_groups_are_independent_of_one_another() -> None:
    spec = ObservationSpec(neighbour_slots=3, rays=2, slot_policy="nearest-first")
    inputs = random_situation(np.random.default_rng(9), groups=4, drones=5, rays=2)
    together = build_observations(spec, inputs)
    for g in range(4):
        alone = dataclasses.replace(
            inputs, **{f.name: getattr(inputs, f.name)[g : g + 1] for f in dataclasses.fields(inputs)}
        )
        np.testing.assert_array_equal(build_observations(spec, alone)[0], together[g])


def test_the_leader_block_points_at_the_leader_and_its_waypoint() -> None:
    spec = ObservationSpec(neighbour_slots=2, rays=0, sense_m=2.0)
    # Drone 2 leads from (1, 0); its next waypoint is 10 m north of the origin.
    pos = [[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 0.0, 1.0]]
    inputs = inputs_for(pos, yaw=[math.pi / 2, 0.0, 0.0], leader=2, waypoint=[0.0, 10.0, 1.0], role=[0, 0, 1])
    blocks = decode(spec, build_observations(spec, inputs, np.random.default_rng(0)))
    # Drone 0 faces north: the leader (east) is on its right.
    assert blocks["leader_vector"][0, 0] == pytest.approx([0.0, -0.5], abs=1e-7)
    assert blocks["waypoint_vector"][0, 0] == pytest.approx([1.0, 0.0], abs=1e-7)  # 5 sensing radii: clipped to 1
    assert blocks["leader_known"][0].tolist() == [1.0, 1.0, 0.0]
    # Drone 1 at (0, 1): the leader is sqrt(2) away (norm 0.707 kept), the waypoint 9 m north (clipped).
    assert blocks["leader_vector"][0, 1] == pytest.approx([0.5, -0.5])
    assert blocks["waypoint_vector"][0, 1] == pytest.approx([0.0, 1.0], abs=1e-7)
    assert not blocks["leader"][0, 2].any()  # the leader knows no leader
    far = inputs_for([[0, 0, 1], [6.0, 8.0, 1]], leader=1, waypoint=[0.0, -0.5, 1.0])
    far_blocks = decode(spec, build_observations(spec, far, np.random.default_rng(0)))
    assert far_blocks["leader_vector"][0, 0] == pytest.approx([0.6, 0.8])  # norm clipped, direction kept
    assert far_blocks["waypoint_vector"][0, 0] == pytest.approx([0.0, -0.25])
    for no_leader in (dataclasses.replace(inputs, leader=np.array([-1])), inputs_for(pos, leader=2, alive=[1, 1, 0])):
        assert not decode(spec, build_observations(spec, no_leader, np.random.default_rng(0)))["leader"].any()


def test_bad_inputs_are_refused_by_name() -> None:
    spec = ObservationSpec(neighbour_slots=2, rays=3)
    good = inputs_for([[0, 0, 1], [1, 0, 1]], rays_count=3)
    build_observations(spec, good, np.random.default_rng(0))
    cases = {
        "rays_m": dataclasses.replace(good, rays_m=np.ones((1, 2, 4))),
        "yaw_rad": dataclasses.replace(good, yaw_rad=np.zeros(2)),
        "alive": dataclasses.replace(good, alive=np.ones((1, 2))),
        "leader": dataclasses.replace(good, leader=np.array([2])),
        "pos_m": dataclasses.replace(good, pos_m=np.array([[[0, 0, 1], [np.nan, 0, 1]]])),
    }
    for name, bad in cases.items():
        with pytest.raises(ValueError, match=f"^{name}:"):
            build_observations(spec, bad, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        build_observations(spec, good)
    with pytest.raises(ObservationSpecError, match="last axis must be"):
        decode(spec, np.zeros((3, spec.size + 1)))


@pytest.mark.parametrize("policy", SLOT_POLICIES)
@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize(("slots", "drones"), [(3, 8), (5, 5), (15, 16), (6, 3)])
def test_the_own_observation_is_the_batched_builders_row_with_the_same_random_draws(policy, dims, slots, drones):
    spec = ObservationSpec(neighbour_slots=slots, rays=3, dims=dims, slot_policy=policy)
    situations = np.random.default_rng(slots * 100 + drones + dims)
    for _ in range(10):
        inputs = random_situation(situations, groups=1, drones=drones, rays=3)
        inputs.pos_m[~inputs.alive] = np.nan  # dead drones' entries are never read
        for drone in range(drones):
            batched_rng, own_rng = np.random.default_rng(drone), np.random.default_rng(drone)
            for _call in range(3):  # the generators stay in step call after call
                batched = build_observations(spec, inputs, batched_rng)[0, drone]
                own = build_own_observation(spec, inputs, drone, own_rng)
                assert own.dtype == np.float32 and own.shape == (spec.size,)
                assert own.tobytes() == batched.tobytes(), (drone, np.flatnonzero(own != batched))
            assert own_rng.random() == batched_rng.random()


@pytest.mark.parametrize("policy", SLOT_POLICIES)
@pytest.mark.parametrize("dims", [2, 3])
def test_the_own_observation_agrees_with_the_batched_builder_on_edge_values(policy, dims) -> None:
    # The own builder works on Python floats: ties in distance (drones on a grid), a neighbour exactly at the
    # sensing radius, drones sitting on the geofence (a -0.0 boundary distance), infinite and zero rays,
    # a dead leader and a dead neighbour, fewer drones than slots, yaw 0 and pi must give the same bits.
    spec = ObservationSpec(neighbour_slots=4, rays=4, dims=dims, slot_policy=policy)
    pos = [[-0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [-1.0, 0.0, 1.0], [2.0, 0.0, 1.0], [5.0, -4.0, 1.0]]
    for yaw in (0.0, math.pi, -0.7):
        for alive, leader in (([True] * 6, 1), ([True, True, False, True, True, True], 2), ([True] * 6, 0)):
            inputs = inputs_for(
                pos,
                vel=[[0.3, -0.2, 0.1]] * 6,
                yaw=yaw,
                alive=alive,
                rays=[[np.inf, 0.0, 2.0, 5.0]] * 6,
                rays_count=4,
                geofence=[0.0, 5.0, -4.0, 4.0],
                counts=[[1, 3, 4]] * 6,
                leader=leader,
                waypoint=[7.0, -3.0, 2.0],
                role=[int(j == leader) for j in range(6)],
            )
            for drone in range(6):
                batched = build_observations(spec, inputs, np.random.default_rng(drone))[0, drone]
                own = build_own_observation(spec, inputs, drone, np.random.default_rng(drone))
                assert own.tobytes() == batched.tobytes(), (yaw, leader, drone, np.flatnonzero(own != batched))
    few = inputs_for([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]], rays_count=4)
    assert build_own_observation(spec, few, 1, np.random.default_rng(3)).tobytes() == (
        build_observations(spec, few, np.random.default_rng(3))[0, 1].tobytes()
    )


def test_the_own_observation_refuses_several_groups_a_bad_index_and_a_missing_rng() -> None:
    spec = ObservationSpec(neighbour_slots=2, rays=0)
    one = inputs_for([[0, 0, 1], [1, 0, 1]])
    with pytest.raises(ValueError, match="one group"):
        build_own_observation(spec, random_situation(np.random.default_rng(0), groups=2, drones=2), 0)
    with pytest.raises(ValueError, match=r"^drone:"):
        build_own_observation(spec, one, 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        build_own_observation(spec, one, 0)
    with pytest.raises(ValueError, match=r"^pos_m:"):
        build_own_observation(spec, dataclasses.replace(one, pos_m=np.zeros((1, 2, 2))), 0, np.random.default_rng(0))


def test_sensed_counts_shift_and_keep_the_largest() -> None:
    counts = np.array([[[1, 3, 4], [0, 0, 0]]])
    after = update_sensed_counts(counts, np.array([[5, 2]]))
    assert after.tolist() == [[[3, 5, 5], [0, 2, 2]]]
    assert update_sensed_counts(after, np.array([[1, 0]])).tolist() == [[[5, 1, 5], [2, 0, 2]]]
