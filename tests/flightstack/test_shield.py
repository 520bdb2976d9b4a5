"""The wall shield (flightstack.shield): speeds towards a ray held to GAIN_PER_S x (range - STOP_M), worked
out by hand for one and two rays; motion along or away from a wall and far rays untouched; bad input refused."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.shield import GAIN_PER_S, STOP_M, shield_velocity

EAST, NORTH = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])


def one(velocity, ranges, directions) -> np.ndarray:
    return shield_velocity(np.array([velocity], float), np.array([ranges], float), np.array([directions], float))[0]


def test_speed_towards_a_close_ray_is_held_to_what_the_drone_can_stop_in():
    # A wall 0.2 m east: at most GAIN_PER_S x (0.2 - 0.12) m/s towards it; the northward part passes.
    out = one([0.5, 0.3, 0.1], [0.2], [EAST])
    np.testing.assert_allclose(out, [GAIN_PER_S * (0.2 - STOP_M), 0.3, 0.1])
    # Slow enough already, or moving away, or along the wall: untouched.
    for velocity in ([0.05, 0.0, 0.0], [-0.5, 0.2, 0.0], [0.0, 0.5, 0.0]):
        np.testing.assert_allclose(one(velocity, [0.2], [EAST]), velocity)


def test_inside_the_stop_margin_the_drone_is_moved_away():
    out = one([0.0, 0.0, 0.0], [0.07], [EAST])  # nothing asked for, but 5 cm inside the margin
    np.testing.assert_allclose(out, [GAIN_PER_S * (0.07 - STOP_M), 0.0, 0.0])
    assert out[0] < 0


def test_far_or_missing_rays_change_nothing_and_two_rays_on_one_corner_each_hold_their_part():
    velocity = [0.4, -0.4, 0.0]
    np.testing.assert_allclose(one(velocity, [np.inf, np.nan, 5.0], [EAST, -NORTH, -EAST]), velocity)
    out = one([0.4, 0.4, 0.0], [0.15, 0.16], [EAST, NORTH])  # a corner to the north-east
    np.testing.assert_allclose(out, [GAIN_PER_S * 0.03, GAIN_PER_S * 0.04, 0.0])
    diagonal = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)  # a ray's z and length do not matter, only its heading
    out = one([0.5, 0.5, 0.0], [0.13], [2 * diagonal + [0, 0, 3]])
    assert np.dot(out[:2], diagonal[:2]) == pytest.approx(GAIN_PER_S * 0.01)


def test_each_drone_is_shielded_by_its_own_rays_and_bad_shapes_are_refused():
    velocities = np.array([[0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    out = shield_velocity(velocities, np.array([[0.2], [np.inf]]), np.array([[EAST], [EAST]]))
    np.testing.assert_allclose(out[:, 0], [GAIN_PER_S * 0.08, 0.5])
    np.testing.assert_allclose(velocities[:, 0], [0.5, 0.5])  # the input is not changed
    with pytest.raises(ValueError, match="velocity"):
        shield_velocity(velocities, np.array([0.2, 0.2]), np.array([EAST, EAST]))
    with pytest.raises(ValueError, match="gain_per_s"):
        shield_velocity(velocities, np.array([[0.2], [0.2]]), np.array([[EAST], [EAST]]), gain_per_s=0.0)
