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
    drone_radius_m: float = 0.065  # drawn size; the recorder sets the profile's collision radius

    def save_npz(self, path) -> None:
        """Everything but the area layouts, which the run's scenario and seed rebuild."""
        np.savez_compressed(
            path,
            t_s=self.t_s,
            pos_m=self.pos_m,
            vel_m_s=self.vel_m_s,
            alive=self.alive,
            area_of_drone=self.area_of_drone,
            zone_names=np.array(list(self.zones_m), dtype=str),
            zone_radii_m=np.array(list(self.zones_m.values()), dtype=float),
            collision_t_s=np.array([c[0] for c in self.collisions], dtype=float),
            collision_drone=np.array([c[1] for c in self.collisions], dtype=int),
            collision_kind=np.array([c[2] for c in self.collisions], dtype=str),
            leader=np.zeros(0, dtype=bool) if self.leader is None else self.leader,
            drone_radius_m=self.drone_radius_m,
        )

    @classmethod
    def load_npz(cls, path, areas: list[AreaLayout]) -> FlightRecord:
        with np.load(path) as data:
            collisions = list(
                zip(
                    data["collision_t_s"].tolist(),
                    data["collision_drone"].tolist(),
                    data["collision_kind"].tolist(),
                    strict=True,
                )
            )
            return cls(
                t_s=data["t_s"],
                pos_m=data["pos_m"],
                vel_m_s=data["vel_m_s"],
                alive=data["alive"],
                area_of_drone=data["area_of_drone"],
                areas=areas,
                zones_m=dict(zip(data["zone_names"].tolist(), data["zone_radii_m"].tolist(), strict=True)),
                collisions=collisions,
                leader=data["leader"] if data["leader"].size else None,
                drone_radius_m=float(data["drone_radius_m"]),
            )
