"""The PyBullet world: K training areas side by side, their walls, alleys and random obstacles.

PyBullet does the collision geometry here, not the integration (dynamics.py does that, measured to be
cheaper; see the README). Each policy step the drones' collision spheres are moved to their integrated
poses, one `performCollisionDetection` finds every contact, and one `rayTestBatch` casts every range ray.
Areas are far enough apart that nothing in one can touch or be seen from another, and each area is rebuilt
on its own from its own random stream.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from flightstack.profile import VehicleProfile

from .geometry import AreaLayout, Box, Cylinder, Shape
from .scenario import Scenario

# Collision and ray-hit codes, per drone per step.
NONE, GROUND, OBSTACLE, BOUNDARY, DRONE = range(5)
KIND_NAMES = ("none", "ground", "obstacle", "boundary", "drone")
_ROLE_CODE = {"obstacle": OBSTACLE, "alley": OBSTACLE, "boundary": BOUNDARY}
_PARK_Z = -100.0  # inactive drones wait here, out of every scene


class LayoutError(RuntimeError):
    """A scenario's random generator could not place what it asks for."""


def area_origins(scenario: Scenario) -> np.ndarray:
    """(K, 2) centres of the areas on a square-ish grid, separated by the scenario's gap."""
    cols = math.ceil(math.sqrt(scenario.areas))
    pitch_x = scenario.arena.size_m[0] + scenario.area_gap_m
    pitch_y = scenario.arena.size_m[1] + scenario.area_gap_m
    k = np.arange(scenario.areas)
    return np.stack([(k % cols) * pitch_x, (k // cols) * pitch_y], axis=1).astype(float)


def generate_layout(scenario: Scenario, index: int, origin: np.ndarray, rng: np.random.Generator) -> AreaLayout:
    """Walls, alleys, random obstacles and spawn points of one area (pure geometry, no PyBullet)."""
    arena, swarm = scenario.arena, scenario.swarm
    ox, oy = float(origin[0]), float(origin[1])
    sx, sy = arena.size_m
    h = arena.height_m
    shapes: list[Shape] = []
    if arena.boundary:
        t = arena.wall_thickness_m
        shapes += [
            Box((ox + (sx + t) / 2, oy, h / 2), (t / 2, sy / 2 + t, h / 2), 0.0, "boundary"),
            Box((ox - (sx + t) / 2, oy, h / 2), (t / 2, sy / 2 + t, h / 2), 0.0, "boundary"),
            Box((ox, oy + (sy + t) / 2, h / 2), (sx / 2, t / 2, h / 2), 0.0, "boundary"),
            Box((ox, oy - (sy + t) / 2, h / 2), (sx / 2, t / 2, h / 2), 0.0, "boundary"),
        ]
    for alley in arena.alleys:
        cx, cy = ox + alley.center_m[0], oy + alley.center_m[1]
        t = alley.wall_thickness_m
        offset = alley.gap_m / 2 + t / 2
        for side in (-1, 1):
            shapes.append(Box((cx, cy + side * offset, h / 2), (alley.length_m / 2, t / 2, h / 2), 0.0, "alley"))
        if alley.block_sides:
            # Walls across the arena at the alley's entrance, leaving only the alley open.
            x = cx - alley.length_m / 2 + t / 2
            top, bottom = oy + sy / 2, oy - sy / 2
            inner_top, inner_bottom = cy + alley.gap_m / 2 + t, cy - alley.gap_m / 2 - t
            for lo, hi in ((inner_top, top), (bottom, inner_bottom)):
                if hi - lo > 1e-6:
                    shapes.append(Box((x, (lo + hi) / 2, h / 2), (t / 2, (hi - lo) / 2, h / 2), 0.0, "alley"))
    spawn = _spawn_points(scenario, ox, oy, shapes, rng)
    if arena.obstacles is not None and arena.obstacles.count:
        shapes += _random_obstacles(scenario, ox, oy, spawn, shapes, rng)
    return AreaLayout(index, (ox, oy), (sx, sy), h, tuple(shapes), spawn)


def _spawn_points(scenario: Scenario, ox: float, oy: float, shapes: list[Shape], rng) -> np.ndarray:
    spawn = scenario.swarm.spawn
    count = scenario.swarm.drones
    points = np.zeros((count, 3))
    cx, cy = ox + spawn.center_m[0], oy + spawn.center_m[1]
    placed = 0
    for _ in range(2000 * count):
        candidate = np.array([
            cx + rng.uniform(-0.5, 0.5) * spawn.size_m[0],
            cy + rng.uniform(-0.5, 0.5) * spawn.size_m[1],
            spawn.altitude_m,
        ])
        if placed and np.min(np.linalg.norm(points[:placed, :2] - candidate[:2], axis=1)) < spawn.min_separation_m:
            continue
        if any(_distance_to_shape(candidate[:2], s) < scenario.swarm.spawn.min_separation_m / 2 for s in shapes):
            continue
        points[placed] = candidate
        placed += 1
        if placed == count:
            return points
    raise LayoutError(
        f"{scenario.source}: swarm.spawn: cannot place {count} drones {spawn.min_separation_m} m apart "
        f"in a {spawn.size_m[0]} x {spawn.size_m[1]} m region"
    )


def _random_obstacles(scenario: Scenario, ox: float, oy: float, spawn: np.ndarray,
                      fixed: list[Shape], rng) -> list[Shape]:  # fmt: skip
    gen = scenario.arena.obstacles
    assert gen is not None
    sx, sy = scenario.arena.size_m
    keep_clear = [np.array([ox + w[0], oy + w[1]]) for w in scenario.mission.waypoints_m]
    keep_clear += list(spawn[:, :2])
    placed: list[Shape] = []
    for _ in range(500 * gen.count):
        size = rng.uniform(*gen.size_m)
        kind = gen.kinds[rng.integers(len(gen.kinds))]
        margin = size * (math.sqrt(2) if kind == "box" else 1.0)
        x = ox + rng.uniform(-sx / 2 + margin, sx / 2 - margin)
        y = oy + rng.uniform(-sy / 2 + margin, sy / 2 - margin)
        center = (x, y, gen.height_m / 2)
        if kind == "cylinder":
            shape: Shape = Cylinder(center, size, gen.height_m, "obstacle")
        else:
            half = (size, size * rng.uniform(0.5, 1.0), gen.height_m / 2)
            shape = Box(center, half, float(rng.uniform(-math.pi, math.pi)), "obstacle")
        if any(_distance_to_shape(q, shape) < gen.clearance_m for q in keep_clear):
            continue
        if any(_shape_gap(shape, other) < gen.min_gap_m for other in placed + fixed if other.role != "boundary"):
            continue
        placed.append(shape)
        if len(placed) == gen.count:
            return placed
    raise LayoutError(
        f"{scenario.source}: arena.obstacles.count: placed only {len(placed)} of {gen.count} obstacles with the "
        f"required clearance {gen.clearance_m} m and gap {gen.min_gap_m} m"
    )


def _distance_to_shape(point: np.ndarray, shape: Shape) -> float:
    """Horizontal distance from a point to a shape's footprint (negative inside a cylinder)."""
    dx, dy = point[0] - shape.center_m[0], point[1] - shape.center_m[1]
    if isinstance(shape, Cylinder):
        return math.hypot(dx, dy) - shape.radius_m
    c, s = math.cos(-shape.yaw_rad), math.sin(-shape.yaw_rad)
    lx, ly = c * dx - s * dy, s * dx + c * dy
    qx = max(abs(lx) - shape.half_extents_m[0], 0.0)
    qy = max(abs(ly) - shape.half_extents_m[1], 0.0)
    return math.hypot(qx, qy)


def _footprint_radius(shape: Shape) -> float:
    if isinstance(shape, Cylinder):
        return shape.radius_m
    return math.hypot(shape.half_extents_m[0], shape.half_extents_m[1])


def _shape_gap(a: Shape, b: Shape) -> float:
    """A conservative free gap between two footprints (a's bounding circle against b's exact footprint)."""
    return _distance_to_shape(np.array(a.center_m[:2]), b) - _footprint_radius(a)


def ray_sphere_distances(origins: np.ndarray, directions: np.ndarray, centres: np.ndarray,
                         radius_m: float) -> np.ndarray:  # fmt: skip
    """Distance along each ray to the first of a set of spheres, +inf where none is hit.

    origins (G, A, 3), directions (G, A, R, 3) unit, centres (G, B, 3): in each of G groups, A ray
    origins with R rays each, tested against B spheres. A sphere containing the origin is not hit.
    """
    rel = centres[:, None, :, :] - origins[:, :, None, :]  # (G, A, B, 3)
    along = np.matmul(directions, rel.transpose(0, 1, 3, 2))  # (G, A, R, B)
    dist2 = (rel * rel).sum(axis=-1)[:, :, None, :]
    half_chord2 = radius_m * radius_m - (dist2 - along * along)
    entry = along - np.sqrt(np.maximum(half_chord2, 0.0))
    entry[(half_chord2 < 0.0) | (entry <= 0.0)] = np.inf
    return entry.min(axis=-1)


class _Scene:
    """One PyBullet DIRECT client and what its body ids stand for."""

    def __init__(self) -> None:
        self.client = pb.connect(pb.DIRECT)
        self.kind = np.zeros(16, dtype=np.int8)  # body id -> NONE/GROUND/OBSTACLE/BOUNDARY/DRONE
        self.index = np.full(16, -1, dtype=np.int64)  # body id -> drone index or shape index in its area

    def register(self, body: int, kind: int, index: int) -> None:
        if body >= len(self.kind):
            grow = max(body + 1, 2 * len(self.kind))
            self.kind = np.resize(self.kind, grow)
            self.index = np.resize(self.index, grow)
        self.kind[body] = kind
        self.index[body] = index

    def add_shape(self, shape: Shape, index: int) -> int:
        if isinstance(shape, Cylinder):
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=shape.radius_m, height=shape.height_m,
                                          physicsClientId=self.client)  # fmt: skip
            orn = (0.0, 0.0, 0.0, 1.0)
        else:
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=shape.half_extents_m,
                                          physicsClientId=self.client)  # fmt: skip
            orn = (0.0, 0.0, math.sin(shape.yaw_rad / 2), math.cos(shape.yaw_rad / 2))
        body = pb.createMultiBody(0, col, basePosition=shape.center_m, baseOrientation=orn,
                                  physicsClientId=self.client)  # fmt: skip
        self.register(body, _ROLE_CODE[shape.role], index)
        return body

    def remove(self, body: int) -> None:
        pb.removeBody(body, physicsClientId=self.client)
        self.kind[body] = NONE

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)


class World:
    """Every area's static geometry, twice: once for range rays, once with one sphere per drone for contacts.

    Two PyBullet clients because a ray batch pays for every dynamic body the broad phase has seen move:
    with the drone spheres in the ray scene a ray costs about 1.6 us instead of 1.0 us (measured here),
    and ray hits on drones are computed exactly as spheres instead (`ray_sphere_distances`).
    Walls and alleys are built once; an area reset replaces only its random obstacles.
    """

    def __init__(self, scenario: Scenario, profile: VehicleProfile) -> None:
        self.scenario = scenario
        self.drones_per_area = scenario.swarm.drones
        self.count = scenario.areas * self.drones_per_area
        self.origins = area_origins(scenario)
        self.radius_m = profile.airframe.collision_radius_m
        self.rays = _Scene()
        self.touch = _Scene()
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=self.rays.client)
        self.rays.register(pb.createMultiBody(0, plane, physicsClientId=self.rays.client), GROUND, -1)
        sphere = pb.createCollisionShape(pb.GEOM_SPHERE, radius=self.radius_m, physicsClientId=self.touch.client)
        self.drone_bodies = []
        for d in range(self.count):
            body = pb.createMultiBody(1.0, sphere, basePosition=(float(d), 0.0, _PARK_Z),
                                      physicsClientId=self.touch.client)  # fmt: skip
            self.touch.register(body, DRONE, d)
            self.drone_bodies.append(body)
        self._parked = np.ones(self.count, dtype=bool)
        self._fixed_built = np.zeros(scenario.areas, dtype=bool)
        self._random_bodies: list[list[tuple[_Scene, int]]] = [[] for _ in range(scenario.areas)]
        self.layouts: list[AreaLayout | None] = [None] * scenario.areas

    def build_area(self, area: int, rng: np.random.Generator) -> AreaLayout:
        """(Re)generate one area's obstacles and spawn points; the other areas are untouched."""
        for scene, body in self._random_bodies[area]:
            scene.remove(body)
        layout = generate_layout(self.scenario, area, self.origins[area], rng)
        bodies = []
        for i, shape in enumerate(layout.shapes):
            fixed = shape.role != "obstacle"
            if fixed and self._fixed_built[area]:
                continue
            for scene in (self.rays, self.touch):
                body = scene.add_shape(shape, i)
                if not fixed:
                    bodies.append((scene, body))
        self._fixed_built[area] = True
        self._random_bodies[area] = bodies
        self.layouts[area] = layout
        return layout

    def contacts(self, pos: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Penetrating contacts of each active drone at `pos`: (kind, other) per drone.

        Drone-drone beats boundary beats obstacle when a drone touches several things at once, so that the
        most severe collision is the one reported (the seed report's ordering of penalties). Inactive
        drones are parked below the floor, out of everything.
        """
        client = self.touch.client
        identity = (0.0, 0.0, 0.0, 1.0)
        live = np.flatnonzero(active).tolist()
        for d, row in zip(live, pos[live].tolist(), strict=True):
            pb.resetBasePositionAndOrientation(self.drone_bodies[d], row, identity, physicsClientId=client)
        for d in np.flatnonzero(~active & ~self._parked).tolist():
            pb.resetBasePositionAndOrientation(self.drone_bodies[d], (float(d), 0.0, _PARK_Z), identity,
                                               physicsClientId=client)  # fmt: skip
        self._parked = ~active.copy()
        pb.performCollisionDetection(physicsClientId=client)
        kind = np.zeros(self.count, dtype=np.int8)
        other = np.full(self.count, -1, dtype=np.int64)
        severity = {NONE: 0, OBSTACLE: 1, BOUNDARY: 2, DRONE: 3}
        for contact in pb.getContactPoints(physicsClientId=client):
            if contact[8] >= 0.0:
                continue
            a, b = contact[1], contact[2]
            for me, them in ((a, b), (b, a)):
                if self.touch.kind[me] != DRONE:
                    continue
                d = self.touch.index[me]
                k = int(self.touch.kind[them])
                if severity.get(k, 0) > severity[int(kind[d])]:
                    kind[d] = k
                    other[d] = self.touch.index[them]
        return kind, other

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray,
                  max_range_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Distances along unit directions to the static geometry and floor (each ray's max range where
        nothing is hit), and what was hit."""
        to = origins + directions * max_range_m[:, None]
        # numThreads=0: every core (pybullet's default is one thread); measured 1.0 vs 1.6 us per ray.
        hits = pb.rayTestBatch(origins.tolist(), to.tolist(), numThreads=0, physicsClientId=self.rays.client)
        ids = np.fromiter((h[0] for h in hits), dtype=np.int64, count=len(hits))
        frac = np.fromiter((h[2] for h in hits), dtype=np.float64, count=len(hits))
        hit = ids >= 0
        dist = np.where(hit, frac * max_range_m, max_range_m)
        kind = np.where(hit, self.rays.kind[np.maximum(ids, 0)], NONE).astype(np.int8)
        return dist, kind

    def close(self) -> None:
        self.rays.close()
        self.touch.close()
