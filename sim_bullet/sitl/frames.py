"""The simulator's side of the MAVLink edge, where the project's ENU/FLU meets NED/FRD (docs/architecture.md,
Frames and units).
The vector and yaw maps and the geodetic origin are `flightstack.frames`' (re-exported here); this module
adds what only the simulator needs: its [x, y, z, w] quaternions and body-frame setpoints.

World: ENU (x east, y north, z up) inside the project, NED (x north, y east, z down) on the wire.
Body: FLU (x forward, y left, z up) inside, FRD (x forward, y right, z down) on the wire.
Yaw: ENU yaw is counter-clockwise from east, NED yaw (heading) clockwise from north: yaw_ned = pi/2 - yaw_enu.
Quaternions: the simulator's are [x, y, z, w] body FLU to world ENU; MAVLink's are [w, x, y, z] body FRD to
world NED. Every function takes and returns arrays of shape (..., 3) or (..., 4), so it works per vehicle or
batched. Geodetic: `GeoOrigin` places the world origin at a latitude, longitude and altitude
(GLOBAL_POSITION_INT, HOME_POSITION, DO_REPOSITION, DO_SET_HOME, mission items); a fleet's ground station
converts with the same one.
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.frames import (
    EARTH_RADIUS_M,
    SWAP_ENU_NED,
    SWAP_FLU_FRD,
    GeoOrigin,
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    inside_polygon,
    ned_to_enu,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
    yaw_rate_ned_to_enu,
)

# The vector and yaw maps are flightstack's (the drone side of the same MAVLink edge): one definition.
_NED_FROM_ENU = SWAP_ENU_NED
_FLU_FROM_FRD = SWAP_FLU_FRD


def _matrix_from_xyzw(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def _wxyz_from_matrix(m: np.ndarray) -> np.ndarray:
    """Shepperd's method, one matrix at a time (the caller's arrays are small)."""
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, r in enumerate(flat):
        trace = r[0, 0] + r[1, 1] + r[2, 2]
        if trace > 0:
            s = 2.0 * math.sqrt(trace + 1.0)
            q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
        else:
            s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
        q = np.asarray(q)
        out[k] = q if q[0] >= 0 else -q  # w >= 0: one of the two equal quaternions, always the same one
    return out.reshape(m.shape[:-2] + (4,))


def quat_enu_flu_to_ned_frd(q_xyzw: np.ndarray) -> np.ndarray:
    """Simulator attitude [x, y, z, w] (FLU -> ENU) -> MAVLink attitude [w, x, y, z] (FRD -> NED)."""
    r_enu_flu = _matrix_from_xyzw(np.asarray(q_xyzw, dtype=float))
    return _wxyz_from_matrix(_NED_FROM_ENU @ r_enu_flu @ _FLU_FROM_FRD)


def quat_ned_frd_to_enu_flu(q_wxyz: np.ndarray) -> np.ndarray:
    """MAVLink attitude [w, x, y, z] (FRD -> NED) -> simulator attitude [x, y, z, w] (FLU -> ENU)."""
    q = np.asarray(q_wxyz, dtype=float)
    r_ned_frd = _matrix_from_xyzw(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))
    wxyz = _wxyz_from_matrix(_NED_FROM_ENU.T @ r_ned_frd @ _FLU_FROM_FRD.T)
    return np.concatenate([wxyz[..., 1:], wxyz[..., :1]], axis=-1)


def euler_from_wxyz(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX, radians) of one MAVLink quaternion, as the ATTITUDE message carries them."""
    w, x, y, z = (float(c) for c in q_wxyz)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def body_yaw_velocity_to_enu(v_body_frd: np.ndarray, yaw_enu: float) -> np.ndarray:
    """A velocity in PX4's body frame (MAV_FRAME_BODY_NED / BODY_FRD: forward, right, down, rotated by the
    vehicle's heading only) -> world ENU."""
    v_flu = frd_to_flu(v_body_frd)
    c, s = math.cos(yaw_enu), math.sin(yaw_enu)
    return np.array([c * v_flu[0] - s * v_flu[1], s * v_flu[0] + c * v_flu[1], v_flu[2]])


__all__ = [
    "EARTH_RADIUS_M",
    "GeoOrigin",
    "body_yaw_velocity_to_enu",
    "enu_to_ned",
    "euler_from_wxyz",
    "flu_to_frd",
    "frd_to_flu",
    "inside_polygon",
    "ned_to_enu",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "yaw_rate_ned_to_enu",
]
