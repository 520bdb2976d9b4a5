"""Action mapping: spec checks and metadata, clipping, the horizontal speed limit, rotation from the
heading frame into the world, vertical speed, the inverse mapping and refusal of non-finite actions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.action import (
    ACTION_VERSION,
    METADATA_PREFIX,
    ActionSpec,
    ActionSpecError,
    action_to_velocity,
    velocity_to_action,
)

PLANAR = ActionSpec(dims=2, max_speed_xy_m_s=1.2, max_speed_z_m_s=0.4)
SPATIAL = ActionSpec(dims=3, max_speed_xy_m_s=1.2, max_speed_z_m_s=0.4)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"dims": 1}, "dims"),
        ({"dims": 2.0}, "dims"),
        ({"max_speed_xy_m_s": 0.0}, "max_speed_xy_m_s"),
        ({"max_speed_xy_m_s": math.inf}, "max_speed_xy_m_s"),
        ({"max_speed_z_m_s": -0.5}, "max_speed_z_m_s"),
        ({"max_speed_z_m_s": None}, "max_speed_z_m_s"),
    ],
)
def test_an_invalid_action_spec_is_refused_by_name(change, field) -> None:
    with pytest.raises(ActionSpecError, match=f"^{field}:"):
        ActionSpec(**change)


def test_the_spec_id_changes_with_every_field_and_metadata_round_trips() -> None:
    ids = {spec.spec_id for spec in (ActionSpec(), ActionSpec(dims=3), ActionSpec(max_speed_xy_m_s=1.1))}
    ids.add(ActionSpec(max_speed_z_m_s=0.6).spec_id)
    assert len(ids) == 4 and ActionSpec().spec_id == f"{ACTION_VERSION}/D2/xy1/z0.5"
    for spec in (ActionSpec(), SPATIAL, ActionSpec(max_speed_xy_m_s=1 / 3)):
        metadata = spec.to_metadata()
        assert all(isinstance(value, str) for value in metadata.values())
        assert ActionSpec.from_metadata({**metadata, "observation.version": "x"}) == spec


def test_action_metadata_with_an_unknown_version_or_a_missing_or_bad_entry_is_refused() -> None:
    metadata = SPATIAL.to_metadata()
    with pytest.raises(ActionSpecError, match=r"action\.version: unknown action version"):
        ActionSpec.from_metadata({**metadata, METADATA_PREFIX + "version": "swarm-act-v9"})
    for key in ("dims", "max_speed_xy_m_s", "max_speed_z_m_s", "spec_id", "version"):
        with pytest.raises(ActionSpecError, match=rf"action\.{key}: missing"):
            ActionSpec.from_metadata({k: v for k, v in metadata.items() if k != METADATA_PREFIX + key})
    with pytest.raises(ActionSpecError, match=r"action\.dims: malformed"):
        ActionSpec.from_metadata({**metadata, METADATA_PREFIX + "dims": "three"})
    with pytest.raises(ActionSpecError, match=r"action\.spec_id: .* disagrees"):
        ActionSpec.from_metadata({**metadata, METADATA_PREFIX + "max_speed_z_m_s": "0.8"})


def test_components_are_clipped_and_the_horizontal_norm_is_limited() -> None:
    velocity = action_to_velocity(PLANAR, np.array([[2.0, 0.0], [-5.0, 0.0], [1.0, 1.0], [0.3, -0.4]]), 0.0)
    assert velocity[0] == pytest.approx([1.2, 0.0, 0.0])
    assert velocity[1] == pytest.approx([-1.2, 0.0, 0.0])
    assert velocity[2] == pytest.approx([1.2 / math.sqrt(2), 1.2 / math.sqrt(2), 0.0])  # full speed, not 1.7
    assert velocity[3] == pytest.approx([0.36, -0.48, 0.0])  # inside the disc: linear
    assert np.linalg.norm(action_to_velocity(PLANAR, np.array([7.0, -3.0]), 0.4)[:2]) == pytest.approx(1.2)


def test_actions_are_rotated_from_the_heading_frame_into_the_world_by_yaw() -> None:
    assert action_to_velocity(PLANAR, np.array([1.0, 0.0]), math.pi / 2) == pytest.approx([0.0, 1.2, 0.0], abs=1e-12)
    assert action_to_velocity(PLANAR, np.array([0.0, 1.0]), math.pi / 2) == pytest.approx([-1.2, 0.0, 0.0], abs=1e-12)
    assert action_to_velocity(PLANAR, np.array([1.0, 0.0]), math.pi) == pytest.approx([-1.2, 0.0, 0.0], abs=1e-12)
    batch = action_to_velocity(PLANAR, np.tile([0.5, 0.0], (2, 3, 1)), np.full((2, 3), -math.pi / 2))
    assert batch.shape == (2, 3, 3)
    assert batch.reshape(-1, 3) == pytest.approx(np.tile([0.0, -0.6, 0.0], (6, 1)).ravel().reshape(-1, 3), abs=1e-12)


def test_the_third_action_component_is_vertical_speed_only_for_3d_specs() -> None:
    assert action_to_velocity(SPATIAL, np.array([0.0, 0.0, 0.5]), 1.0) == pytest.approx([0.0, 0.0, 0.2])
    assert action_to_velocity(SPATIAL, np.array([1.0, 0.0, -3.0]), 0.0) == pytest.approx([1.2, 0.0, -0.4])
    assert action_to_velocity(PLANAR, np.array([0.0, 1.0]), 0.0)[2] == 0.0
    with pytest.raises(ValueError, match="last axis must be 2"):
        action_to_velocity(PLANAR, np.zeros(3), 0.0)


@pytest.mark.parametrize("spec", [PLANAR, SPATIAL])
def test_velocity_to_action_inverts_the_mapping(spec) -> None:
    rng = np.random.default_rng(0)
    action = rng.uniform(-1.0, 1.0, (200, spec.dims))
    action[:, :2] /= np.maximum(np.linalg.norm(action[:, :2], axis=1, keepdims=True), 1.0)  # reachable set
    yaw = rng.uniform(-math.pi, math.pi, 200)
    velocity = action_to_velocity(spec, action, yaw)
    np.testing.assert_allclose(velocity_to_action(spec, velocity, yaw), action, atol=1e-12)
    # Too fast: the direction is kept at full speed, vertical speed is clipped.
    fast = velocity_to_action(spec, np.array([0.0, 3.0, 2.0]), math.pi / 2)
    assert fast[:2] == pytest.approx([1.0, 0.0], abs=1e-12)
    if spec.dims == 3:
        assert fast[2] == 1.0
    assert action_to_velocity(spec, velocity_to_action(spec, np.array([3.0, 4.0, 0.0]), 0.3), 0.3) == pytest.approx(
        [0.72, 0.96, 0.0]
    )


def test_non_finite_actions_are_refused_with_the_number_of_bad_rows() -> None:
    action = np.zeros((5, 2))
    action[1, 0] = np.nan
    action[3] = [np.inf, np.nan]
    with pytest.raises(ValueError, match="action: 2 of 5 rows are not finite"):
        action_to_velocity(PLANAR, action, np.zeros(5))
    with pytest.raises(ValueError, match="yaw_rad: 1 of 5"):
        action_to_velocity(PLANAR, np.zeros((5, 2)), np.array([0, 0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match="velocity_world: 1 of 1"):
        velocity_to_action(PLANAR, np.array([np.nan, 0.0, 0.0]), 0.0)


@pytest.mark.parametrize("spec", [PLANAR, SPATIAL])
def test_one_drone_maps_exactly_as_a_batch_of_one(spec) -> None:
    # the onboard loop maps one action with a scalar yaw (a path on Python floats): the same floats
    rng = np.random.default_rng(7)
    actions = rng.uniform(-2.0, 2.0, (2000, spec.dims)).astype(np.float32)
    yaws = rng.uniform(-7.0, 7.0, 2000)
    batch = action_to_velocity(spec, actions, yaws)
    for action, yaw, expected in zip(actions, yaws, batch, strict=True):
        one = action_to_velocity(spec, action, float(yaw))
        assert one.shape == (3,) and one.dtype == np.float64
        assert one.tolist() == expected.tolist()
    with pytest.raises(ValueError, match="action: 1 of 1 rows are not finite"):
        action_to_velocity(spec, np.full(spec.dims, np.nan), 0.0)
    with pytest.raises(ValueError, match="yaw_rad: 1 of 1 rows are not finite"):
        action_to_velocity(spec, np.zeros(spec.dims), math.inf)
