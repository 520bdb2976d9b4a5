"""Vehicle physics and the low-level controller, checked against numbers worked out from the profile.

Two kinds of test:
- pure physics: `DynamicsModel` with the controller bypassed. The public API has no "open-loop rpm"
  mode, so the motors are frozen instead: `motors_on` False (the controller is skipped, the command is
  0 rpm) and a motor time constant of 1e12 s in the model's per-drone parameter matrix, so that the lag
  1 - exp(-dt / tau) is ~1e-16 and the rpm that a test writes into the state is the rpm that flies;
- closed loop: `SwarmSim` on a one-drone scenario written for the test, noise off.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from flightstack.profile import VehicleProfile
from sim_bullet.dynamics import MOTOR_LAG, AeroSwitches, DroneState, DynamicsModel
from sim_bullet.sim import SwarmSim, yaw_of

HIGH_ALTITUDE_M = 1.0  # far above the ground-effect cut-off (tens of propeller radii)


def frozen_motor_model(
    profile: VehicleProfile, rate_hz: float, switches: AeroSwitches | None = None, count: int = 1
) -> DynamicsModel:
    model = DynamicsModel(profile, count, count, rate_hz, switches or AeroSwitches())
    model.params[:, MOTOR_LAG] = 0.0  # the rotors keep whatever speed the test sets
    return model


def open_loop_step(model: DynamicsModel, state: DroneState, control, substeps: int = 1) -> None:
    count = len(state.pos)
    model.step(
        state,
        control,
        substeps,
        np.zeros((count, 3)),
        np.zeros(count),
        np.full(count, np.nan),
        np.zeros(count, dtype=bool),
        np.ones(count, dtype=bool),
    )


def level_state_at(model: DynamicsModel, heights_m: np.ndarray, rpm: np.ndarray):
    """Drones at rest, level, at these body-centre heights, motors at `rpm` (per drone, or (D, 4))."""
    positions = np.zeros((len(heights_m), 3))
    positions[:, 0] = np.arange(len(heights_m)) * 10.0  # far apart: no downwash between them
    positions[:, 2] = heights_m
    state, control = model.hover_state(positions)
    state.rpm[:] = np.broadcast_to(np.asarray(rpm, dtype=float).reshape(len(heights_m), -1), state.rpm.shape)
    return state, control


# -- open loop: thrust, torque, ground effect ----------------------------------------------------------
@pytest.mark.parametrize("rpm_scale", [0.8, 1.0, 1.3])
def test_thrust_is_kf_w_squared(profile: VehicleProfile, rpm_scale: float) -> None:
    """Level and still, high up: vertical acceleration over one substep is 4 kF w^2 / m - g."""
    rate_hz = 10_000.0
    model = frozen_motor_model(profile, rate_hz)
    rpm = rpm_scale * profile.hover_rpm
    state, control = level_state_at(model, np.array([HIGH_ALTITUDE_M]), np.array([rpm]))
    open_loop_step(model, state, control)
    accel_z = state.vel[0, 2] * rate_hz
    expected = 4 * profile.motors.kf_n_per_rpm2 * rpm**2 / profile.airframe.mass_kg - profile.gravity_m_s2
    assert accel_z == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert state.vel[0, :2] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert state.omega[0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)


def test_ground_effect_adds_lift_below_two_radii_and_none_above_the_cutoff(profile: VehicleProfile) -> None:
    """Relative extra lift (on minus off, one 0.1 ms substep at 1.2 x hover rpm) against the documented model
    kF w^2 C ((r/4h)^2 - (r/4h_cut)^2), h clipped below at gym-pybullet-drones' 0.25 r sqrt(15 C / 4).

    The rotor hubs are level with the body centre (motor z = 0), so h is the body height. At 0.5 radii the
    body is below its resting height: the floor moves it up but the vertical velocity (positive here) stays.
    """
    r = profile.airframe.propeller_radius_m
    coef = profile.aerodynamics.ground_effect_coefficient
    cutoff = profile.aerodynamics.ground_effect_cutoff_m
    assert cutoff == pytest.approx(2 * r, rel=0.01)  # the profile's "two propeller radii"
    radii = np.array([0.5, 1.0, 1.5, 1.8, 1.95, 3.0, 10.0])
    heights = radii * r
    rate_hz = 10_000.0
    rpm = 1.2 * profile.hover_rpm
    accel = {}
    for on in (True, False):
        model = frozen_motor_model(profile, rate_hz, AeroSwitches(ground_effect=on), count=len(heights))
        state, control = level_state_at(model, heights, np.full(len(heights), rpm))
        open_loop_step(model, state, control)
        accel[on] = state.vel[:, 2] * rate_hz
    lift_n = 4 * profile.motors.kf_n_per_rpm2 * rpm**2
    extra = (accel[True] - accel[False]) * profile.airframe.mass_kg / lift_n
    clip = 0.25 * r * math.sqrt(15.0 * coef / 4.0)
    h_eff = np.maximum(heights, clip)
    expected = np.where(heights < cutoff, coef * ((r / (4 * h_eff)) ** 2 - (r / (4 * cutoff)) ** 2), 0.0)
    assert extra == pytest.approx(expected, rel=1e-6, abs=1e-9)
    below = heights < cutoff
    assert np.all(extra[radii <= 1.5] > 0.05)  # more than 5 % extra lift within 1.5 radii of the ground
    assert np.all(extra[below] > 0.0)
    assert np.all(np.diff(extra) <= 1e-12)  # never more lift higher up
    assert extra[radii == 1.8] > extra[radii == 1.95]  # decays towards the cut-off, continuously
    assert np.all(accel[True][~below] == accel[False][~below])  # exactly none above the cut-off


def test_ground_effect_switch_off_gives_free_air_thrust_at_any_height(profile: VehicleProfile) -> None:
    rate_hz = 10_000.0
    heights = np.array([0.02, 0.03, 0.5])
    model = frozen_motor_model(profile, rate_hz, AeroSwitches(ground_effect=False), count=3)
    rpm = 1.2 * profile.hover_rpm
    state, control = level_state_at(model, heights, np.full(3, rpm))
    open_loop_step(model, state, control)
    expected = 4 * profile.motors.kf_n_per_rpm2 * rpm**2 / profile.airframe.mass_kg - profile.gravity_m_s2
    assert state.vel[:, 2] * rate_hz == pytest.approx(np.full(3, expected), rel=1e-9)


def test_drag_opposes_body_velocity_in_proportion_to_rotor_speed(profile: VehicleProfile) -> None:
    """Level, hover rpm, moving at (1, 0.5, -0.3) m/s: drag on minus off is -c sum(w rad/s) v / m per axis."""
    rate_hz = 10_000.0
    velocity = np.array([1.0, 0.5, -0.3])
    accel = {}
    for on in (True, False):
        model = frozen_motor_model(profile, rate_hz, AeroSwitches(drag=on))
        state, control = level_state_at(model, np.array([HIGH_ALTITUDE_M]), np.array([profile.hover_rpm]))
        state.vel[0] = velocity
        open_loop_step(model, state, control)
        accel[on] = (state.vel[0] - velocity) * rate_hz
    rotor_speed_sum = 4 * profile.hover_rpm * 2 * math.pi / 60
    aero = profile.aerodynamics
    coefficient = np.array([aero.drag_xy, aero.drag_xy, aero.drag_z])
    expected = -coefficient * rotor_speed_sum * velocity / profile.airframe.mass_kg
    assert accel[True] - accel[False] == pytest.approx(expected, rel=1e-6)
    assert accel[False] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)  # hover thrust carries the weight


def test_downwash_pushes_only_the_lower_drone_and_fades_when_level(profile: VehicleProfile) -> None:
    """Pairs (lower, upper) far apart from each other, the upper drone dz above and dxy aside, hover rpm.
    Extra downward force on the lower drone: c1 (r / 4 dz)^2 exp(-(dxy / (c2 dz + c3))^2 / 2), with dz
    held at the profile's minimum separation below it, the force faded by dz / min_dz and capped at the
    profile's maximum."""
    aero, r = profile.aerodynamics, profile.airframe.propeller_radius_m
    pairs = [(0.3, 0.01), (0.5, 0.0), (0.1, 0.0), (0.0, 0.0)]  # (dz, dxy)
    positions = []
    for k, (dz, dxy) in enumerate(pairs):
        positions += [(20.0 * k, 0.0, 1.0), (20.0 * k + dxy, 0.0, 1.0 + dz)]
    rate_hz = 10_000.0
    accel = {}
    for on in (True, False):
        model = frozen_motor_model(profile, rate_hz, AeroSwitches(downwash=on), count=len(positions))
        state, control = model.hover_state(np.array(positions))
        open_loop_step(model, state, control)
        accel[on] = state.vel[:, 2] * rate_hz
    extra = (accel[True] - accel[False]) * profile.airframe.mass_kg
    expected = []
    for dz, dxy in pairs:
        dz_eff = max(dz, aero.downwash_min_dz_m)
        strength = aero.downwash_c1_n * (r / (4 * dz_eff)) ** 2 * min(1.0, dz / aero.downwash_min_dz_m)
        width = aero.downwash_c2 * dz_eff + aero.downwash_c3_m
        expected += [-min(strength * math.exp(-0.5 * (dxy / width) ** 2), aero.downwash_max_force_n), 0.0]
    assert extra == pytest.approx(expected, rel=1e-6, abs=1e-12)
    assert extra[0] < 0 and extra[2] < 0  # pushed down, never up
    assert extra[0] == pytest.approx(-aero.downwash_max_force_n)  # 0.3 m right below: the cap holds
    assert extra[6] == 0.0  # level drones are not in each other's wake


@pytest.mark.parametrize("faster", ["ccw", "cw"])
def test_yaw_reaction_torque_turns_the_body_against_the_faster_propellers(profile: VehicleProfile, faster: str) -> None:
    """CCW (spin +1) rotors faster: the body yaws clockwise (negative z rate), by -sum(spin kM w^2) / Izz."""
    spin = np.asarray(profile.motors.spin, dtype=float)
    ccw = spin > 0
    hover = profile.hover_rpm
    rpm = np.where(ccw == (faster == "ccw"), 1.1 * hover, 0.9 * hover)
    rate_hz = 10_000.0
    model = frozen_motor_model(profile, rate_hz)
    state, control = level_state_at(model, np.array([HIGH_ALTITUDE_M]), rpm[None, :])
    open_loop_step(model, state, control)
    torque_z = -np.sum(spin * profile.motors.km_nm_per_rpm2 * rpm**2)
    expected_rate = torque_z / profile.airframe.inertia_kg_m2[2] / rate_hz
    assert state.omega[0, 2] == pytest.approx(expected_rate, rel=1e-9)
    assert np.sign(state.omega[0, 2]) == (-1 if faster == "ccw" else 1)
    # Diagonal pairs: no roll or pitch torque.
    assert np.abs(state.omega[0, :2]).max() < 1e-9 * abs(state.omega[0, 2])
    # Held for 50 ms the body turns the same way.
    open_loop_step(model, state, control, substeps=500)
    assert np.sign(yaw_of(state.quat)[0]) == (-1 if faster == "ccw" else 1)


# -- closed loop through the simulator -----------------------------------------------------------------
def fly(sim: SwarmSim, seconds: float, velocity_sp=None, yaw_rate_sp=None, altitude_sp=None) -> dict[str, np.ndarray]:
    """Step for `seconds` with constant setpoints; truth sampled after every tick, time (T,) first."""
    ticks = round(seconds / sim.tick_s)
    velocity_sp = np.zeros((sim.count, 3)) if velocity_sp is None else np.asarray(velocity_sp, dtype=float)
    log: dict[str, list] = {"pos": [], "vel": [], "rpm": [], "omega": [], "yaw": [], "accel": []}
    for _ in range(ticks):
        result = sim.step(velocity_sp, yaw_rate_sp, altitude_sp)
        for name in ("pos", "vel", "rpm", "omega"):
            log[name].append(getattr(sim.state, name).copy())
        log["yaw"].append(yaw_of(sim.state.quat))
        log["accel"].append(result.sensors.accel_m_s2.copy())
    out = {name: np.array(values) for name, values in log.items()}
    out["t"] = np.arange(1, ticks + 1) * sim.tick_s
    return out


def test_altitude_hold_settles_at_hover_rpm_from_off_equilibrium(
    write_scenario: Callable[..., str], profile: VehicleProfile
) -> None:
    """Start 0.2 m low with the four motors 10 %, -10 %, 5 %, -5 % off hover; all aerodynamics on."""
    target_m = 1.2
    sim = SwarmSim(write_scenario(**{"swarm.spawn.altitude_m": target_m - 0.2}))
    sim.state.rpm[:] *= np.array([1.10, 0.90, 1.05, 0.95])
    log = fly(sim, 6.0, altitude_sp=np.array([target_m]))
    last_second = log["t"] > log["t"][-1] - 1.0
    hover_rpm = math.sqrt(profile.weight_n / (4 * profile.motors.kf_n_per_rpm2))
    assert log["rpm"][last_second, 0].mean(axis=0) == pytest.approx(np.full(4, hover_rpm), rel=0.01)
    assert np.abs(log["pos"][last_second, 0, 2] - target_m).max() < 0.01
    assert np.abs(log["pos"][last_second, 0, :2]).max() < 0.01  # no horizontal drift either


def test_velocity_step_is_fast_without_overshoot_or_oscillation(write_scenario: Callable[..., str]) -> None:
    sim = SwarmSim(write_scenario(**{"arena.size_m": [12.0, 3.0]}))
    log = fly(sim, 4.0, velocity_sp=[[1.0, 0.0, 0.0]], altitude_sp=np.array([1.0]))
    t, vx = log["t"], log["vel"][:, 0, 0]
    assert t[np.argmax(vx >= 0.9)] <= 1.0 and vx.max() >= 0.9
    assert vx.max() < 1.2  # overshoot under 20 %
    settled = vx[t >= 2.0]
    assert np.all(np.abs(settled - 1.0) <= 0.05)
    assert vx[t >= 3.0].std() < 0.01
    assert np.abs(log["vel"][:, 0, 1]).max() < 0.05  # no cross-track velocity
    assert np.abs(log["pos"][:, 0, 2] - 1.0).max() < 0.03


def test_yaw_rate_setpoint_is_tracked_with_sign_and_magnitude(write_scenario: Callable[..., str]) -> None:
    """Two drones side by side at the same height (no downwash): +0.5 and -0.5 rad/s."""
    sim = SwarmSim(write_scenario(**{"swarm.drones": 2, "swarm.spawn.size_m": [1.5, 0.0]}))
    rate_sp = np.array([0.5, -0.5])
    log = fly(sim, 2.5, yaw_rate_sp=rate_sp, altitude_sp=np.full(2, 1.0))
    after = log["t"] >= 1.0
    body_rate = log["omega"][after, :, 2]
    assert np.all(np.abs(body_rate - rate_sp) <= 0.1 * 0.5)
    yaw_rate = np.diff(np.unwrap(log["yaw"], axis=0), axis=0) / sim.tick_s
    assert np.all(np.abs(yaw_rate[after[1:]] - rate_sp) <= 0.1 * 0.5)


def test_free_fall_with_motors_off_then_rest_on_the_floor(
    write_scenario: Callable[..., str], profile: VehicleProfile
) -> None:
    """Motors off at 6 m: rpm decays as exp(-t / tau); once thrust is gone the drone falls at g and the
    accelerometer (specific force) reads 0; resting on the floor it reads +g on z."""
    g = profile.gravity_m_s2
    sim = SwarmSim(write_scenario(**{"arena.height_m": 10.0, "swarm.spawn.altitude_m": 6.0}))
    hover_rpm = sim.state.rpm[0].copy()
    sim.motors_on[:] = False
    log = fly(sim, 2.0)
    t, z, vz = log["t"], log["pos"][:, 0, 2], log["vel"][:, 0, 2]
    tau = profile.motors.time_constant_s
    assert log["rpm"][:3, 0] == pytest.approx(hover_rpm * np.exp(-t[:3, None] / tau), rel=1e-9)
    decayed = t >= 8 * tau  # thrust below exp(-16) of hover
    airborne = z > profile.airframe.rest_height_m + 0.05
    falling = decayed & airborne
    assert falling.sum() >= 20
    accel_from_vel = np.diff(vz) / sim.tick_s
    assert accel_from_vel[falling[1:] & falling[:-1]] == pytest.approx(-g, rel=0.01)
    accel_from_pos = np.diff(z, 2) / sim.tick_s**2
    assert accel_from_pos[falling[2:] & falling[:-2]] == pytest.approx(-g, rel=0.01)
    assert np.abs(log["accel"][falling, 0]).max() < 0.01 * g
    # The floor: still, at the resting height, specific force +g along body z.
    assert z[-1] == pytest.approx(profile.airframe.rest_height_m)
    assert np.abs(log["vel"][-10:, 0]).max() < 1e-9
    assert log["accel"][-10:, 0] == pytest.approx(np.tile([0.0, 0.0, g], (10, 1)), abs=1e-6)
