"""The saturation-aware mixer and the controller's anti-windup, tested on their own and in flight."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.profile import load_profile
from sim_bullet.dynamics import KF, MAX_RPM, DynamicsModel, _mix, allocation_inverse, parameter_row

PROFILE = load_profile()
PARAMS = parameter_row(PROFILE, 240.0)
ALLOC_INV = allocation_inverse(PROFILE)
ALLOCATION = np.linalg.inv(ALLOC_INV)
F_MAX = PARAMS[KF] * PARAMS[MAX_RPM] ** 2


def mix(collective: float, tau: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Run the mixer; returns per-motor thrust and the wrench it actually produces."""
    rpm = np.zeros(4)
    _mix(PARAMS, ALLOC_INV, collective, np.array(tau), rpm, np.zeros((4, 4)))
    thrust = PARAMS[KF] * rpm**2
    return thrust, ALLOCATION @ thrust


def test_unsaturated_wrench_is_reproduced_exactly() -> None:
    collective = PROFILE.weight_n
    tau = (2e-4, -1e-4, 5e-6)
    thrust, wrench = mix(collective, tau)
    assert np.all(thrust > 0) and np.all(thrust < F_MAX)
    assert wrench == pytest.approx([collective, *tau], rel=1e-9, abs=1e-12)


def test_yaw_is_given_up_before_roll_and_pitch_near_full_thrust() -> None:
    """Near full collective a large yaw demand cannot fit: roll and pitch torque are kept exactly,
    yaw is reduced, and no motor leaves its range."""
    collective = 0.9 * 4 * F_MAX
    tau = (1e-4, 1e-4, 5e-4)
    thrust, wrench = mix(collective, tau)
    assert np.all(thrust <= F_MAX * (1 + 1e-9)) and np.all(thrust >= 0)
    assert wrench[1:3] == pytest.approx(tau[:2], rel=1e-6)
    assert 0 <= wrench[3] < tau[2]


def test_collective_is_given_up_before_roll_when_a_motor_would_exceed_its_maximum() -> None:
    collective = 4 * F_MAX  # already at the limit: any roll needs some motors above it
    tau = (5e-4, 0.0, 0.0)
    thrust, wrench = mix(collective, tau)
    assert thrust.max() == pytest.approx(F_MAX, rel=1e-9)
    assert wrench[1] == pytest.approx(tau[0], rel=1e-6)
    assert wrench[0] < collective


def test_roll_demand_beyond_authority_is_scaled_not_clipped_per_motor() -> None:
    """An impossible roll and pitch demand keeps its direction (ratio of the torques)."""
    thrust, wrench = mix(PROFILE.weight_n, (0.05, 0.025, 0.0))
    assert np.all(thrust <= F_MAX * (1 + 1e-9)) and np.all(thrust >= 0)
    assert wrench[1] / wrench[2] == pytest.approx(2.0, rel=1e-6)


def test_integrators_stay_bounded_while_the_velocity_setpoint_is_unreachable() -> None:
    """Held in place against a setpoint beyond max_velocity_xy: the tilt limit saturates the horizontal
    acceleration, and the velocity integrator stops growing near the level where proportional term plus
    integrator reach that limit (conditional integration) instead of integrating the error for 5 s up to
    its clamp. Released, the drone reaches the limited speed with a bounded overshoot. (The hold resets the
    velocity once per control period, so inside a period the drone accelerates a little and unsaturates:
    the bound has some slack over the exact saturation level.)"""
    model = DynamicsModel(PROFILE, 1, 1, 240.0)
    state, control = model.hover_state(np.array([[0.0, 0.0, 1.0]]))
    args = (np.array([[10.0, 0.0, 0.0]]), np.zeros(1), np.array([1.0]), np.ones(1, bool), np.ones(1, bool))
    for _ in range(240):  # 5 s held in place: position and velocity reset after every step
        model.step(state, control, 5, *args)
        state.pos[:] = [0.0, 0.0, 1.0]
        state.vel[:] = 0.0
    c = PROFILE.controller
    saturation = PROFILE.gravity_m_s2 * np.tan(c.max_tilt_rad)  # horizontal acceleration at the tilt limit
    needed = saturation - c.velocity_p_xy * c.max_velocity_xy_m_s
    unprotected = min(c.velocity_i_xy * c.max_velocity_xy_m_s * 5.0, c.velocity_i_limit_m_s2)
    assert needed < control.vel_integral[0, 0] < needed + 0.5 * (unprotected - needed)
    speeds = []
    for _ in range(240):
        model.step(state, control, 5, *args)
        speeds.append(state.vel[0, 0])
    assert max(speeds) < 1.25 * c.max_velocity_xy_m_s
    assert np.mean(speeds[-48:]) == pytest.approx(c.max_velocity_xy_m_s, rel=0.15)
