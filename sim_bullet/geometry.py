"""Plain descriptions of what a world contains and of a recorded flight.

The world builder turns a scenario into these shapes and hands them to PyBullet; the renderer draws the
same shapes. Nothing here touches PyBullet, so recorded flights can be rendered anywhere.
All coordinates are world ENU metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ROLES = ("obstacle", "boundary", "alley")


@dataclass(frozen=True)
class Box:
    """An upright box: centre, half extents along its own axes, rotation about z."""

    center_m: tuple[float, float, float]
    half_extents_m: tuple[float, float, float]
    yaw_rad: float
    role: str


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder standing on its centre's (x, y)."""

    center_m: tuple[float, float, float]
    radius_m: float
    height_m: float
    role: str


Shape = Box | Cylinder


@dataclass(frozen=True, eq=False)
class AreaLayout:
    """One training area: its footprint in the world and the shapes inside it (walls included)."""

    index: int
    origin_m: tuple[float, float]
    size_m: tuple[float, float]
    height_m: float
    shapes: tuple[Shape, ...]
    spawn_m: np.ndarray  # (drones_per_area, 3) spawn positions, world frame
    obstacle_prototypes: tuple[int, ...] = ()  # which pooled body each random obstacle is (world.py)

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the flyable floor."""
        (ox, oy), (sx, sy) = self.origin_m, self.size_m
        return ox - sx / 2, ox + sx / 2, oy - sy / 2, oy + sy / 2


@dataclass
class FlightRecord:
    """A flight sampled at the policy rate, everything a plot or an animation needs."""

    t_s: np.ndarray  # (T,)
    pos_m: np.ndarray  # (T, D, 3)
    vel_m_s: np.ndarray  # (T, D, 3)
    alive: np.ndarray  # (T, D) bool
    area_of_drone: np.ndarray  # (D,) int
    areas: list[AreaLayout]
    zones_m: dict[str, float] = field(default_factory=dict)
    collisions: list[tuple[float, int, str]] = field(default_factory=list)  # (t_s, drone, kind)
    leader: np.ndarray | None = None  # (D,) bool, drones drawn as leaders
