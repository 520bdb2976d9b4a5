"""flightstack.frames: ENU/FLU <-> NED/FRD by hand-checked cases, and against the simulator's side of the wire."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack import frames

G = 9.81


def quat_about_down(heading_rad: float) -> np.ndarray:
    """MAVLink attitude [w, x, y, z] of a level vehicle with this heading (clockwise from north)."""
    return np.array([math.cos(heading_rad / 2), 0.0, 0.0, math.sin(heading_rad / 2)])


def test_world_and_body_vectors():
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(frames.frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    batch = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(batch)), batch)
    np.testing.assert_array_equal(frames.flu_to_frd(frames.frd_to_flu(batch)), batch)


def test_yaw():
    assert frames.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east: heading 90 deg
    assert frames.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north: heading 0
    assert frames.yaw_ned_to_enu(math.pi) == pytest.approx(-math.pi / 2)  # facing south
    for yaw in np.linspace(-3.0, 3.0, 7):
        assert frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(yaw)) == pytest.approx(yaw)
    assert frames.yaw_rate_enu_to_ned(0.5) == -0.5
    assert frames.wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_attitude():
    facing_east = frames.rotation_enu_flu(quat_about_down(math.pi / 2))
    np.testing.assert_allclose(facing_east, np.eye(3), atol=1e-12)
    facing_north = frames.rotation_enu_flu(quat_about_down(0.0))
    np.testing.assert_allclose(facing_north @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # forward is north
    np.testing.assert_allclose(facing_north @ [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], atol=1e-12)  # left is west
    assert frames.yaw_enu_of(facing_north) == pytest.approx(math.pi / 2)
    assert frames.yaw_enu_of(frames.rotation_enu_flu(quat_about_down(1.0))) == pytest.approx(math.pi / 2 - 1.0)


def test_accelerometer_to_world():
    level_north = frames.rotation_enu_flu(quat_about_down(0.0))
    at_rest = frames.world_accel_enu(np.array([0.0, 0.0, -G]), level_north, G)
    np.testing.assert_allclose(at_rest, 0.0, atol=1e-12)
    forward = frames.world_accel_enu(np.array([2.0, 0.0, -G]), level_north, G)
    np.testing.assert_allclose(forward, [0.0, 2.0, 0.0], atol=1e-12)  # facing north: forward is +y
    climbing = frames.world_accel_enu(np.array([0.0, 0.0, -G - 1.0]), level_north, G)
    np.testing.assert_allclose(climbing, [0.0, 0.0, 1.0], atol=1e-12)  # z up
    rng = np.random.default_rng(0)
    for _ in range(20):  # any attitude: at rest the specific force is gravity's reaction, seen in the body
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r_ned_frd = frames.rotation_from_wxyz(q)
        force_frd = r_ned_frd.T @ [0.0, 0.0, -G]
        rotation = frames.rotation_enu_flu(q)
        np.testing.assert_allclose(frames.world_accel_enu(force_frd, rotation, G), 0.0, atol=1e-9)
        assert rotation[2, 2] == pytest.approx(r_ned_frd[2, 2])  # tilt: the same in both conventions


def test_agrees_with_the_simulators_side_of_the_wire():
    sim_frames = pytest.importorskip("sim_bullet.sitl.frames")
    rng = np.random.default_rng(1)
    for _ in range(20):
        q_xyzw = rng.normal(size=4)
        q_xyzw /= np.linalg.norm(q_xyzw)
        x, y, z, w = q_xyzw
        r_enu_flu = frames.rotation_from_wxyz(np.array([w, x, y, z]))
        on_the_wire = sim_frames.quat_enu_flu_to_ned_frd(q_xyzw)
        np.testing.assert_allclose(frames.rotation_enu_flu(on_the_wire), r_enu_flu, atol=1e-9)
        yaw = frames.yaw_enu_of(r_enu_flu)
        assert frames.yaw_enu_to_ned(yaw) == pytest.approx(sim_frames.yaw_enu_to_ned(yaw))


def test_rays_clockwise_to_counter_clockwise():
    np.testing.assert_array_equal(frames.rays_cw_to_ccw(np.array([0.0, 1.0, 2.0, 3.0])), [0.0, 3.0, 2.0, 1.0])
    assert frames.rays_cw_to_ccw(np.zeros(0)).shape == (0,)
