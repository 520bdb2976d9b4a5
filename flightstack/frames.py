"""flightstack's one meeting point of the project's ENU/FLU with MAVLink's NED/FRD (docs/architecture.md,
Frames and units).

World: ENU (x east, y north, z up) inside the project, NED (x north, y east, z down) on the wire.
Body: FLU (x forward, y left, z up) inside, FRD (x forward, y right, z down) on the wire.
Yaw: ENU yaw is counter-clockwise from east, NED yaw (heading) clockwise from north: yaw_ned = pi/2 - yaw_enu;
a yaw rate about down is minus the rate about up. Quaternions on the wire are [w, x, y, z], body FRD to world
NED. Range rays: MAVLink's OBSTACLE_DISTANCE counts clockwise from forward (FRD), the project counter-clockwise
from forward (FLU), as the simulator's ray sensor does.

The simulator has its own copy of these maps at its side of the wire (`sim_bullet.sitl.frames`): flightstack
never imports the simulator. Vector functions take and return arrays of shape (..., 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# ENU <-> NED and FLU <-> FRD: each map is a proper rotation and its own inverse.
SWAP_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
SWAP_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """World vector(s) ENU -> NED (positions, velocities, accelerations)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """World vector(s) NED -> ENU."""
    return enu_to_ned(v)


def frd_to_flu(v: np.ndarray) -> np.ndarray:
    """Body vector(s) FRD -> FLU (specific force, rates, body velocities)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vector(s) FLU -> FRD."""
    return frd_to_flu(v)


def wrap_pi(angle):
    """Angle(s) wrapped to (-pi, pi]; a float for a scalar."""
    wrapped = np.mod(np.asarray(angle, dtype=float) + math.pi, 2 * math.pi) - math.pi
    wrapped = np.where(wrapped == -math.pi, math.pi, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def yaw_enu_to_ned(yaw_enu_rad):
    """Yaw counter-clockwise from east -> heading clockwise from north, wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2.0 - np.asarray(yaw_enu_rad, dtype=float))


def yaw_ned_to_enu(yaw_ned_rad):
    """Heading clockwise from north -> yaw counter-clockwise from east; the map is its own inverse."""
    return yaw_enu_to_ned(yaw_ned_rad)


def yaw_rate_enu_to_ned(rate_rad_s: float) -> float:
    """A yaw rate about up -> the same rotation as a rate about down (and back: its own inverse)."""
    return -rate_rad_s


yaw_rate_ned_to_enu = yaw_rate_enu_to_ned


def rotation_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """The rotation matrix of a unit quaternion [w, x, y, z] (normalised here, so a rounded one is fine)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_enu_flu(q_ned_frd_wxyz: np.ndarray) -> np.ndarray:
    """MAVLink attitude (body FRD -> world NED, [w, x, y, z]) -> the rotation matrix body FLU -> world ENU."""
    return SWAP_ENU_NED @ rotation_from_wxyz(q_ned_frd_wxyz) @ SWAP_FLU_FRD


def yaw_enu_of(rotation_enu_flu: np.ndarray) -> float:
    """Yaw of the body's forward axis, counter-clockwise from east (ZYX Euler yaw of an ENU/FLU rotation)."""
    return math.atan2(rotation_enu_flu[1, 0], rotation_enu_flu[0, 0])


def world_accel_enu(specific_force_frd: np.ndarray, rotation_enu_flu: np.ndarray, gravity_m_s2: float) -> np.ndarray:
    """An accelerometer reading (specific force, body FRD, as HIGHRES_IMU carries it: -g on z when level and at
    rest) -> the acceleration in world ENU with gravity removed (zero at rest)."""
    accel = rotation_enu_flu @ frd_to_flu(specific_force_frd)
    accel[2] -= gravity_m_s2
    return accel


EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius


@dataclass
class GeoOrigin:
    """Where the shared world origin (0, 0, 0) ENU lies on Earth; flat-Earth (equirectangular) conversion
    around it, exact to millimetres over an arena."""

    latitude_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    longitude_deg: float = 8.545594
    altitude_m: float = 488.0

    def to_global(self, enu: np.ndarray) -> tuple[float, float, float]:
        lat = self.latitude_deg + math.degrees(enu[1] / EARTH_RADIUS_M)
        lon = self.longitude_deg + math.degrees(enu[0] / (EARTH_RADIUS_M * math.cos(math.radians(self.latitude_deg))))
        return lat, lon, self.altitude_m + float(enu[2])

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        north = math.radians(lat_deg - self.latitude_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.longitude_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.latitude_deg))
        return np.array([east, north, alt_m - self.altitude_m])


def inside_polygon(point, vertices) -> bool:
    """Whether the horizontal `point` (x, y) lies inside the polygon of `vertices` ((n, 2), in order), by the
    even-odd rule: the geofences of the fleet file and of the SITL vehicles."""
    x, y = float(point[0]), float(point[1])
    inside = False
    n = len(vertices)
    for i in range(n):
        x1, y1 = vertices[i]
        x2, y2 = vertices[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < (x2 - x1) * (y - y1) / (y2 - y1) + x1:
            inside = not inside
    return inside


def rays_cw_to_ccw(distances_cw: np.ndarray) -> np.ndarray:
    """Rays counted clockwise from forward (OBSTACLE_DISTANCE) -> counter-clockwise from forward (the project's
    order): ray k of the result looks at k increments to the left, the wire's ray (n - k) mod n."""
    d = np.asarray(distances_cw)
    return d[(-np.arange(len(d))) % len(d)] if len(d) else d.copy()


__all__ = [
    "EARTH_RADIUS_M",
    "GeoOrigin",
    "enu_to_ned",
    "flu_to_frd",
    "frd_to_flu",
    "inside_polygon",
    "ned_to_enu",
    "rays_cw_to_ccw",
    "rotation_enu_flu",
    "rotation_from_wxyz",
    "world_accel_enu",
    "wrap_pi",
    "yaw_enu_of",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "yaw_rate_enu_to_ned",
]
