"""Batched quadrotor dynamics and the PX4-style low-level controller, compiled with numba.

Why numba: a numpy formulation of motors, aerodynamics, four cascaded control loops and the rigid body is
about 150 small array operations per physics step, and at 240 Hz their interpreter overhead alone would
use up the per-step budget that the throughput targets leave (`sim_bullet/bench.py`, docs/benchmarks.md).
One compiled kernel that loops over drones and substeps pays no per-operation overhead, so the budget goes
to PyBullet's ray casts and contacts (`tools/measure_integration.py` compares the two).
The kernel is plain arithmetic on arrays; the Python-facing API (`DroneState`, `DynamicsModel.step`) is
batched over every drone of every training area.

Frames: world ENU, body FLU. Quaternions are [x, y, z, w] as in PyBullet. Motor speeds are in rpm, as the
profile's kF and kM are. The model (sources in the profile):
- motors: first-order lag towards the commanded speed, clamped to [min_rpm, max_rpm]; thrust kF w^2,
  yaw reaction torque -spin * kM w^2 (a counter-clockwise propeller yaws the body clockwise);
- ground effect per rotor: kF w^2 C ((r/4h)^2 - (r/4h_cut)^2) below the cut-off height h_cut, so lift is
  continuous; h is clipped from below as gym-pybullet-drones does to bound the effect at touchdown;
- body drag: -diag(c_xy, c_xy, c_z) * (sum of rotor speeds in rad/s) * body velocity;
- downwash from a drone above (gym-pybullet-drones' empirical model), faded out linearly below a minimum
  vertical separation where its 1/dz^2 term leaves the range it was fitted on, and capped at the
  profile's bound (the fit gives several times the drone's weight at 0.2 m);
- rigid body: Newton-Euler, semi-implicit Euler for translation, exact exponential map for attitude;
- ground: a unilateral floor at the profile's resting height with contact damping.
Controller, run every physics step: velocity PID (plus altitude hold) -> acceleration -> thrust vector with
tilt and thrust limits (horizontal authority sacrificed first, conditional integration as anti-windup) ->
attitude (geometric SO(3) error, yaw with its own gain) -> body-rate PID -> torque -> a saturation-aware
mixer that keeps roll/pitch before collective thrust and drops yaw first.
Direct rotor commands (`DynamicsModel.rpm_command`) bypass the controller per drone, for an external
autopilot (PX4 through its simulator interface) that runs its own controllers and sends motor commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from flightstack.profile import VehicleProfile

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
# Fast-math without the no-NaN/no-inf assumptions: NaN is meaningful input (altitude hold off).
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}

# Column indices of the per-drone parameter matrix (per drone, so that domain randomisation can vary them).
PARAMETERS = (
    "mass", "ixx", "iyy", "izz", "kf", "km", "min_rpm", "max_rpm", "motor_tau", "gravity", "prop_radius",
    "ge_coef", "ge_cut", "ge_clip", "drag_xy", "drag_z", "dw_c1", "dw_c2", "dw_c3", "dw_min_dz", "dw_max", "rest_z",
    "vmax_xy", "vmax_z", "kp_z", "kp_vxy", "ki_vxy", "kd_vxy", "kp_vz", "ki_vz", "kd_vz", "vi_limit",
    "tilt_max", "thrust_min", "thrust_max", "kp_att_rp", "kp_att_yaw", "rate_max_rp", "rate_max_yaw",
    "kp_rate_rp", "ki_rate_rp", "kd_rate_rp", "kp_rate_yaw", "ki_rate_yaw", "rate_i_limit",
    "motor_lag", "tan_tilt_max",  # derived for the physics rate by DynamicsModel, so the kernel skips exp/tan
)  # fmt: skip
(
    MASS, IXX, IYY, IZZ, KF, KM, MIN_RPM, MAX_RPM, MOTOR_TAU, GRAVITY, PROP_RADIUS,
    GE_COEF, GE_CUT, GE_CLIP, DRAG_XY, DRAG_Z, DW_C1, DW_C2, DW_C3, DW_MIN_DZ, DW_MAX, REST_Z,
    VMAX_XY, VMAX_Z, KP_Z, KP_VXY, KI_VXY, KD_VXY, KP_VZ, KI_VZ, KD_VZ, VI_LIMIT,
    TILT_MAX, THRUST_MIN, THRUST_MAX, KP_ATT_RP, KP_ATT_YAW, RATE_MAX_RP, RATE_MAX_YAW,
    KP_RATE_RP, KI_RATE_RP, KD_RATE_RP, KP_RATE_YAW, KI_RATE_YAW, RATE_I_LIMIT,
    MOTOR_LAG, TAN_TILT_MAX,
) = range(len(PARAMETERS))  # fmt: skip


def parameter_row(profile: VehicleProfile, rate_hz: float) -> np.ndarray:
    """The profile as one row of the kernel's parameter matrix, for physics at `rate_hz`."""
    a, m, aero, c = profile.airframe, profile.motors, profile.aerodynamics, profile.controller
    r = a.propeller_radius_m
    # gym-pybullet-drones' clip height: bounds the ground-effect gain at touchdown.
    ge_clip = 0.25 * r * math.sqrt(15.0 * aero.ground_effect_coefficient / 4.0)
    values = {
        "mass": a.mass_kg, "ixx": a.inertia_kg_m2[0], "iyy": a.inertia_kg_m2[1], "izz": a.inertia_kg_m2[2],
        "kf": m.kf_n_per_rpm2, "km": m.km_nm_per_rpm2, "min_rpm": m.min_rpm, "max_rpm": profile.max_rpm,
        "motor_tau": m.time_constant_s, "gravity": profile.gravity_m_s2, "prop_radius": r,
        "ge_coef": aero.ground_effect_coefficient, "ge_cut": aero.ground_effect_cutoff_m, "ge_clip": ge_clip,
        "drag_xy": aero.drag_xy, "drag_z": aero.drag_z, "dw_c1": aero.downwash_c1_n, "dw_c2": aero.downwash_c2,
        "dw_c3": aero.downwash_c3_m, "dw_min_dz": aero.downwash_min_dz_m, "dw_max": aero.downwash_max_force_n,
        "rest_z": a.rest_height_m,
        "vmax_xy": c.max_velocity_xy_m_s, "vmax_z": c.max_velocity_z_m_s, "kp_z": c.position_p_z,
        "kp_vxy": c.velocity_p_xy, "ki_vxy": c.velocity_i_xy, "kd_vxy": c.velocity_d_xy,
        "kp_vz": c.velocity_p_z, "ki_vz": c.velocity_i_z, "kd_vz": c.velocity_d_z,
        "vi_limit": c.velocity_i_limit_m_s2, "tilt_max": c.max_tilt_rad, "thrust_min": c.thrust_min,
        "thrust_max": c.thrust_max, "kp_att_rp": c.attitude_p_rp, "kp_att_yaw": c.attitude_p_yaw,
        "rate_max_rp": c.max_rate_rp_rad_s, "rate_max_yaw": c.max_rate_yaw_rad_s,
        "kp_rate_rp": c.rate_p_rp, "ki_rate_rp": c.rate_i_rp, "kd_rate_rp": c.rate_d_rp,
        "kp_rate_yaw": c.rate_p_yaw, "ki_rate_yaw": c.rate_i_yaw, "rate_i_limit": c.rate_i_limit_rad_s2,
        # exact discretisation of the first-order motor lag over one physics step
        "motor_lag": 1.0 - math.exp(-1.0 / (rate_hz * m.time_constant_s)), "tan_tilt_max": math.tan(c.max_tilt_rad),
    }  # fmt: skip
    return np.array([values[name] for name in PARAMETERS], dtype=np.float64)


def allocation_inverse(profile: VehicleProfile) -> np.ndarray:
    """(4, 4) map from [collective thrust, tau_x, tau_y, tau_z] to per-motor thrust (N)."""
    xy = profile.motor_positions_m[:, :2]
    spin = np.asarray(profile.motors.spin, dtype=np.float64)
    ratio = profile.motors.km_nm_per_rpm2 / profile.motors.kf_n_per_rpm2
    allocation = np.stack([np.ones(4), xy[:, 1], -xy[:, 0], -spin * ratio])
    return np.linalg.inv(allocation)


@dataclass
class DroneState:
    """Ground-truth state of every drone, flat over areas: drone d of area k is index k * N + d."""

    pos: np.ndarray  # (D, 3) m, world
    vel: np.ndarray  # (D, 3) m/s, world
    quat: np.ndarray  # (D, 4) [x, y, z, w], body to world
    omega: np.ndarray  # (D, 3) rad/s, body
    rpm: np.ndarray  # (D, 4)

    @classmethod
    def zeros(cls, count: int) -> DroneState:
        quat = np.zeros((count, 4))
        quat[:, 3] = 1.0
        return cls(np.zeros((count, 3)), np.zeros((count, 3)), quat, np.zeros((count, 3)), np.zeros((count, 4)))

    def copy(self) -> DroneState:
        return DroneState(self.pos.copy(), self.vel.copy(), self.quat.copy(), self.omega.copy(), self.rpm.copy())


@dataclass
class ControllerState:
    vel_integral: np.ndarray  # (D, 3) m/s^2
    rate_integral: np.ndarray  # (D, 3) rad/s^2
    prev_vel: np.ndarray  # (D, 3)
    prev_omega: np.ndarray  # (D, 3)
    yaw_setpoint: np.ndarray  # (D,)

    @classmethod
    def zeros(cls, count: int) -> ControllerState:
        return cls(*(np.zeros((count, 3)) for _ in range(4)), np.zeros(count))


@dataclass(frozen=True)
class AeroSwitches:
    ground_effect: bool = True
    drag: bool = True
    downwash: bool = True


class DynamicsModel:
    """Steps all drones through one control period (several physics substeps) with the controller in the loop."""

    def __init__(
        self,
        profile: VehicleProfile,
        count: int,
        group_size: int,
        rate_hz: float,
        switches: AeroSwitches = AeroSwitches(),
    ) -> None:
        if count % group_size:
            raise ValueError(f"{count} drones do not split into groups of {group_size}")
        self.profile = profile
        self.dt = 1.0 / rate_hz
        self.params = np.tile(parameter_row(profile, rate_hz), (count, 1))
        self.motor_pos = np.ascontiguousarray(profile.motor_positions_m, dtype=np.float64)
        self.spin = np.asarray(profile.motors.spin, dtype=np.float64)
        self.alloc_inv = allocation_inverse(profile)
        self.switches = switches
        starts = (np.arange(count) // group_size) * group_size
        self.group_start = starts.astype(np.int64)
        self.group_end = (starts + group_size).astype(np.int64)
        self.ground_hit = np.zeros(count, dtype=np.bool_)
        self.specific_force = np.zeros((count, 3))
        self.thrust_n = np.zeros(count)
        # (D, 4) rpm, Bitcraze motor order: a drone whose row is finite flies these rotor speed commands
        # (through the motor lag and limits) instead of its controller's; NaN rows, the default, keep the
        # controller. Setpoints passed to `step` are ignored for the direct drones.
        self.rpm_command = np.full((count, 4), np.nan)

    def hover_state(
        self, positions: np.ndarray, yaw: np.ndarray | None = None, drones: np.ndarray | None = None
    ) -> tuple[DroneState, ControllerState]:
        """Drones `drones` (all by default) at rest in the air at `positions`, motors at hover speed."""
        count = len(positions)
        params = self.params if drones is None else self.params[drones]
        state = DroneState.zeros(count)
        state.pos[:] = positions
        control = ControllerState.zeros(count)
        if yaw is not None:
            state.quat[:, 2] = np.sin(yaw / 2)
            state.quat[:, 3] = np.cos(yaw / 2)
            control.yaw_setpoint[:] = yaw
        state.rpm[:] = np.sqrt(params[:, MASS] * params[:, GRAVITY] / (4 * params[:, KF]))[:, None]
        return state, control

    def step(
        self,
        state: DroneState,
        control: ControllerState,
        substeps: int,
        velocity_sp: np.ndarray,
        yaw_rate_sp: np.ndarray,
        altitude_sp: np.ndarray,
        motors_on: np.ndarray,
        active: np.ndarray,
    ) -> None:
        """Advance in place. altitude_sp NaN means: track velocity_sp's z instead of holding altitude."""
        _step_kernel(
            substeps, self.dt, self.params, self.motor_pos, self.spin, self.alloc_inv,
            self.switches.ground_effect, self.switches.drag, self.switches.downwash,
            state.pos, state.vel, state.quat, state.omega, state.rpm,
            control.vel_integral, control.rate_integral, control.prev_vel, control.prev_omega,
            control.yaw_setpoint,
            np.ascontiguousarray(velocity_sp, dtype=np.float64), np.ascontiguousarray(yaw_rate_sp, dtype=np.float64),
            np.ascontiguousarray(altitude_sp, dtype=np.float64), np.ascontiguousarray(motors_on, dtype=np.bool_),
            np.ascontiguousarray(active, dtype=np.bool_), self.group_start, self.group_end,
            self.ground_hit, self.specific_force, self.thrust_n, self.rpm_command,
        )  # fmt: skip


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def quat_to_matrix(q: np.ndarray, out: np.ndarray) -> None:
    x, y, z, w = q[0], q[1], q[2], q[3]
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - z * w)
    out[0, 2] = 2 * (x * z + y * w)
    out[1, 0] = 2 * (x * y + z * w)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - x * w)
    out[2, 0] = 2 * (x * z - y * w)
    out[2, 1] = 2 * (y * z + x * w)
    out[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def _clamp(value: float, lo: float, hi: float) -> float:
    return lo if value < lo else hi if value > hi else value


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def _controller(i, p, dt, alloc_inv, R, body, memory, setpoint, rpm_cmd, scratch):
    """PX4-style cascade for drone i; writes the commanded motor speeds into rpm_cmd (4,).

    body = (pos, vel, omega), memory = the controller state (vel_int, rate_int, prev_vel, prev_omega,
    yaw_sp), setpoint = (vel_sp, yaw_rate_sp, alt_sp); scratch is a (4, 4) work array, so that the hot
    loop allocates nothing."""
    pos, vel, omega = body
    vel_int, rate_int, prev_vel, prev_omega, yaw_sp = memory
    vel_sp, yaw_rate_sp, alt_sp = setpoint
    g = p[GRAVITY]
    mass = p[MASS]
    # Velocity setpoint, limited like PX4's MPC_XY_VEL_MAX / MPC_Z_VEL_MAX.
    vdx, vdy = vel_sp[i, 0], vel_sp[i, 1]
    speed = math.sqrt(vdx * vdx + vdy * vdy)
    if speed > p[VMAX_XY]:
        vdx *= p[VMAX_XY] / speed
        vdy *= p[VMAX_XY] / speed
    if math.isnan(alt_sp[i]):
        vdz = vel_sp[i, 2]
    else:
        vdz = p[KP_Z] * (alt_sp[i] - pos[i, 2])
    vdz = _clamp(vdz, -p[VMAX_Z], p[VMAX_Z])
    err = (vdx - vel[i, 0], vdy - vel[i, 1], vdz - vel[i, 2])
    acc_x = (vel[i, 0] - prev_vel[i, 0]) / dt
    acc_y = (vel[i, 1] - prev_vel[i, 1]) / dt
    acc_z = (vel[i, 2] - prev_vel[i, 2]) / dt
    prev_vel[i, 0], prev_vel[i, 1], prev_vel[i, 2] = vel[i, 0], vel[i, 1], vel[i, 2]
    ax = p[KP_VXY] * err[0] + vel_int[i, 0] - p[KD_VXY] * acc_x
    ay = p[KP_VXY] * err[1] + vel_int[i, 1] - p[KD_VXY] * acc_y
    az = p[KP_VZ] * err[2] + vel_int[i, 2] - p[KD_VZ] * acc_z
    # Thrust vector with PX4's priorities: vertical first, then horizontal within tilt and thrust limits.
    thrust_full = 4.0 * p[KF] * p[MAX_RPM] * p[MAX_RPM]
    t_min, t_max = p[THRUST_MIN] * thrust_full, p[THRUST_MAX] * thrust_full
    fz_raw = mass * (az + g)
    fz = _clamp(fz_raw, t_min, t_max)
    fx, fy = mass * ax, mass * ay
    fh = math.sqrt(fx * fx + fy * fy)
    fh_max = min(fz * p[TAN_TILT_MAX], math.sqrt(max(t_max * t_max - fz * fz, 0.0)))
    saturated_xy = fh > fh_max
    if saturated_xy:
        fx *= fh_max / fh
        fy *= fh_max / fh
    # Conditional integration: no growth in a saturated direction unless the error unwinds it, so the
    # integrator never holds more than the limited output can use.
    lim = p[VI_LIMIT]
    for axis in range(2):
        grow = p[KI_VXY] * err[axis] * dt
        if not saturated_xy or grow * vel_int[i, axis] < 0:
            vel_int[i, axis] = _clamp(vel_int[i, axis] + grow, -lim, lim)
    grow = p[KI_VZ] * err[2] * dt
    if fz == fz_raw or grow * vel_int[i, 2] < 0:
        vel_int[i, 2] = _clamp(vel_int[i, 2] + grow, -lim, lim)
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    b3 = (fx / norm, fy / norm, fz / norm)
    collective = max(fx * R[0, 2] + fy * R[1, 2] + fz * R[2, 2], t_min)
    # Desired attitude from b3 and the integrated yaw setpoint.
    yaw_sp[i] += yaw_rate_sp[i] * dt
    if yaw_sp[i] > math.pi:
        yaw_sp[i] -= 2 * math.pi
    elif yaw_sp[i] < -math.pi:
        yaw_sp[i] += 2 * math.pi
    c1 = (math.cos(yaw_sp[i]), math.sin(yaw_sp[i]), 0.0)
    b2 = (b3[1] * c1[2] - b3[2] * c1[1], b3[2] * c1[0] - b3[0] * c1[2], b3[0] * c1[1] - b3[1] * c1[0])
    n2 = math.sqrt(b2[0] * b2[0] + b2[1] * b2[1] + b2[2] * b2[2])
    b2 = (b2[0] / n2, b2[1] / n2, b2[2] / n2)
    b1 = (b2[1] * b3[2] - b2[2] * b3[1], b2[2] * b3[0] - b2[0] * b3[2], b2[0] * b3[1] - b2[1] * b3[0])
    # M = Rd^T R ; attitude error e = vee(M - M^T) / 2.
    m10 = b2[0] * R[0, 0] + b2[1] * R[1, 0] + b2[2] * R[2, 0]
    m01 = b1[0] * R[0, 1] + b1[1] * R[1, 1] + b1[2] * R[2, 1]
    m21 = b3[0] * R[0, 1] + b3[1] * R[1, 1] + b3[2] * R[2, 1]
    m12 = b2[0] * R[0, 2] + b2[1] * R[1, 2] + b2[2] * R[2, 2]
    m02 = b1[0] * R[0, 2] + b1[1] * R[1, 2] + b1[2] * R[2, 2]
    m20 = b3[0] * R[0, 0] + b3[1] * R[1, 0] + b3[2] * R[2, 0]
    ex, ey, ez = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)
    wx = _clamp(-p[KP_ATT_RP] * ex, -p[RATE_MAX_RP], p[RATE_MAX_RP])
    wy = _clamp(-p[KP_ATT_RP] * ey, -p[RATE_MAX_RP], p[RATE_MAX_RP])
    wz = _clamp(-p[KP_ATT_YAW] * ez + yaw_rate_sp[i], -p[RATE_MAX_YAW], p[RATE_MAX_YAW])
    # Body-rate PID -> angular acceleration -> torque (with the gyroscopic term).
    rate_sp = (wx, wy, wz)
    kp = (p[KP_RATE_RP], p[KP_RATE_RP], p[KP_RATE_YAW])
    ki = (p[KI_RATE_RP], p[KI_RATE_RP], p[KI_RATE_YAW])
    kd = (p[KD_RATE_RP], p[KD_RATE_RP], 0.0)
    inertia = (p[IXX], p[IYY], p[IZZ])
    alpha = scratch[3]
    for axis in range(3):
        e = rate_sp[axis] - omega[i, axis]
        rate_int[i, axis] = _clamp(rate_int[i, axis] + ki[axis] * e * dt, -p[RATE_I_LIMIT], p[RATE_I_LIMIT])
        alpha[axis] = kp[axis] * e + rate_int[i, axis] - kd[axis] * (omega[i, axis] - prev_omega[i, axis]) / dt
        prev_omega[i, axis] = omega[i, axis]
    w0, w1, w2 = omega[i, 0], omega[i, 1], omega[i, 2]
    h0, h1, h2 = inertia[0] * w0, inertia[1] * w1, inertia[2] * w2
    tau = (
        inertia[0] * alpha[0] + (w1 * h2 - w2 * h1),
        inertia[1] * alpha[1] + (w2 * h0 - w0 * h2),
        inertia[2] * alpha[2] + (w0 * h1 - w1 * h0),
    )
    _mix(p, alloc_inv, collective, tau, rpm_cmd, scratch)


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def _mix(p, alloc_inv, collective, tau, rpm_cmd, scratch):
    """Saturation-aware mixer: roll/pitch kept over collective thrust, yaw reduced first."""
    f_min = p[KF] * p[MIN_RPM] * p[MIN_RPM]
    f_max = p[KF] * p[MAX_RPM] * p[MAX_RPM]
    u, rp, yaw = scratch[0], scratch[1], scratch[2]
    for k in range(4):
        rp[k] = alloc_inv[k, 1] * tau[0] + alloc_inv[k, 2] * tau[1]
        yaw[k] = alloc_inv[k, 3] * tau[2]
    spread = rp.max() - rp.min()
    if spread > f_max - f_min:
        rp *= (f_max - f_min) / spread
    for k in range(4):
        u[k] = alloc_inv[k, 0] * collective + rp[k]
    if u.max() > f_max:
        u -= u.max() - f_max
    elif u.min() < f_min:
        u += f_min - u.min()
    scale = 1.0
    for k in range(4):
        if yaw[k] > 1e-12:
            scale = min(scale, (f_max - u[k]) / yaw[k])
        elif yaw[k] < -1e-12:
            scale = min(scale, (f_min - u[k]) / yaw[k])
    scale = max(scale, 0.0)
    for k in range(4):
        thrust = _clamp(u[k] + scale * yaw[k], f_min, f_max)
        rpm_cmd[k] = math.sqrt(thrust / p[KF])


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _step_kernel(
    n_sub,
    dt,
    params,
    motor_pos,
    spin,
    alloc_inv,
    ground_effect,
    drag,
    downwash,
    pos,
    vel,
    quat,
    omega,
    rpm,
    vel_int,
    rate_int,
    prev_vel,
    prev_omega,
    yaw_sp,
    vel_sp,
    yaw_rate_sp,
    alt_sp,
    motors_on,
    active,
    group_start,
    group_end,
    ground_hit,
    spec_force,
    thrust_out,
    rpm_direct,
):
    count = pos.shape[0]
    rot = np.empty((count, 3, 3))
    force = np.zeros((count, 3))
    torque = np.zeros((count, 3))
    rpm_cmd = np.empty(4)
    scratch = np.empty((4, 4))
    body = (pos, vel, omega)
    memory = (vel_int, rate_int, prev_vel, prev_omega, yaw_sp)
    setpoint = (vel_sp, yaw_rate_sp, alt_sp)
    for i in range(count):
        ground_hit[i] = False
    for _ in range(n_sub):
        for i in range(count):
            if active[i]:
                quat_to_matrix(quat[i], rot[i])
        # Forces and torques of every drone at this instant (downwash needs all positions unchanged).
        for i in range(count):
            if not active[i]:
                continue
            p = params[i]
            R = rot[i]
            if motors_on[i] and math.isnan(rpm_direct[i, 0]):
                _controller(i, p, dt, alloc_inv, R, body, memory, setpoint, rpm_cmd, scratch)
            elif motors_on[i]:
                for k in range(4):
                    rpm_cmd[k] = rpm_direct[i, k]
            else:
                rpm_cmd[:] = 0.0
            lag = p[MOTOR_LAG]
            thrust = 0.0
            tx = ty = tz = 0.0
            rotor_speed_sum = 0.0
            for k in range(4):
                rpm[i, k] += (rpm_cmd[k] - rpm[i, k]) * lag
                if motors_on[i]:
                    rpm[i, k] = _clamp(rpm[i, k], p[MIN_RPM], p[MAX_RPM])
                w2 = rpm[i, k] * rpm[i, k]
                f = p[KF] * w2
                if ground_effect and R[2, 2] > 0.0:
                    height = pos[i, 2] + R[2, 0] * motor_pos[k, 0] + R[2, 1] * motor_pos[k, 1]
                    if height < p[GE_CUT]:
                        height = max(height, p[GE_CLIP])
                        r4 = p[PROP_RADIUS] / 4.0
                        f += p[KF] * w2 * p[GE_COEF] * ((r4 / height) ** 2 - (r4 / p[GE_CUT]) ** 2)
                thrust += f
                tx += motor_pos[k, 1] * f
                ty -= motor_pos[k, 0] * f
                tz -= spin[k] * p[KM] * w2
                rotor_speed_sum += rpm[i, k] * RPM_TO_RAD_S
            thrust_out[i] = thrust
            fx, fy, fz = R[0, 2] * thrust, R[1, 2] * thrust, R[2, 2] * thrust
            if drag:
                vb0 = R[0, 0] * vel[i, 0] + R[1, 0] * vel[i, 1] + R[2, 0] * vel[i, 2]
                vb1 = R[0, 1] * vel[i, 0] + R[1, 1] * vel[i, 1] + R[2, 1] * vel[i, 2]
                vb2 = R[0, 2] * vel[i, 0] + R[1, 2] * vel[i, 1] + R[2, 2] * vel[i, 2]
                d0 = -p[DRAG_XY] * rotor_speed_sum * vb0
                d1 = -p[DRAG_XY] * rotor_speed_sum * vb1
                d2 = -p[DRAG_Z] * rotor_speed_sum * vb2
                fx += R[0, 0] * d0 + R[0, 1] * d1 + R[0, 2] * d2
                fy += R[1, 0] * d0 + R[1, 1] * d1 + R[1, 2] * d2
                fz += R[2, 0] * d0 + R[2, 1] * d1 + R[2, 2] * d2
            if downwash:
                for j in range(group_start[i], group_end[i]):
                    if j == i or not active[j]:
                        continue
                    dz = pos[j, 2] - pos[i, 2]
                    if dz <= 0.0:
                        continue
                    dz_eff = max(dz, p[DW_MIN_DZ])
                    width2 = (p[DW_C2] * dz_eff + p[DW_C3]) ** 2
                    dxy2 = (pos[j, 0] - pos[i, 0]) ** 2 + (pos[j, 1] - pos[i, 1]) ** 2
                    if dxy2 > 30.0 * width2:  # the wake's Gaussian is below 1e-6 of its peak here
                        continue
                    strength = p[DW_C1] * (p[PROP_RADIUS] / (4.0 * dz_eff)) ** 2 * min(1.0, dz / p[DW_MIN_DZ])
                    fz -= min(strength * math.exp(-0.5 * dxy2 / width2), p[DW_MAX])
            force[i, 0], force[i, 1], force[i, 2] = fx, fy, fz
            torque[i, 0], torque[i, 1], torque[i, 2] = tx, ty, tz
        # Integrate every drone.
        for i in range(count):
            if not active[i]:
                continue
            p = params[i]
            R = rot[i]
            v0 = (vel[i, 0], vel[i, 1], vel[i, 2])
            vel[i, 0] += force[i, 0] / p[MASS] * dt
            vel[i, 1] += force[i, 1] / p[MASS] * dt
            vel[i, 2] += (force[i, 2] / p[MASS] - p[GRAVITY]) * dt
            for a in range(3):
                pos[i, a] += vel[i, a] * dt
            w0, w1, w2 = omega[i, 0], omega[i, 1], omega[i, 2]
            h0, h1, h2 = p[IXX] * w0, p[IYY] * w1, p[IZZ] * w2
            omega[i, 0] += (torque[i, 0] - (w1 * h2 - w2 * h1)) / p[IXX] * dt
            omega[i, 1] += (torque[i, 1] - (w2 * h0 - w0 * h2)) / p[IYY] * dt
            omega[i, 2] += (torque[i, 2] - (w0 * h1 - w1 * h0)) / p[IZZ] * dt
            if pos[i, 2] < p[REST_Z]:
                pos[i, 2] = p[REST_Z]
                vel[i, 2] = max(vel[i, 2], 0.0)
                vel[i, 0] *= 0.8
                vel[i, 1] *= 0.8
                for a in range(3):
                    omega[i, a] *= 0.8
                ground_hit[i] = True
            _integrate_attitude(quat[i], omega[i], dt)
            # Accelerometer truth: specific force (acceleration minus gravity) in the body frame.
            sx = (vel[i, 0] - v0[0]) / dt
            sy = (vel[i, 1] - v0[1]) / dt
            sz = (vel[i, 2] - v0[2]) / dt + p[GRAVITY]
            spec_force[i, 0] = R[0, 0] * sx + R[1, 0] * sy + R[2, 0] * sz
            spec_force[i, 1] = R[0, 1] * sx + R[1, 1] * sy + R[2, 1] * sz
            spec_force[i, 2] = R[0, 2] * sx + R[1, 2] * sy + R[2, 2] * sz


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def _integrate_attitude(q, w, dt):
    """q <- q * exp(w dt / 2), body rates, then renormalise."""
    rate = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    angle = rate * dt
    if angle < 1e-12:
        return
    s = math.sin(angle / 2) / rate
    dx, dy, dz, dw = w[0] * s, w[1] * s, w[2] * s, math.cos(angle / 2)
    x, y, z, ww = q[0], q[1], q[2], q[3]
    q[0] = ww * dx + x * dw + y * dz - z * dy
    q[1] = ww * dy - x * dz + y * dw + z * dx
    q[2] = ww * dz + x * dy - y * dx + z * dw
    q[3] = ww * dw - x * dx - y * dy - z * dz
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for a in range(4):
        q[a] /= n
