"""The PyBullet world: K training areas side by side, their walls, alleys and random obstacles.

PyBullet does the collision geometry here, not the integration (dynamics.py does that, cheaper, as
`tools/measure_integration.py` measures). Each policy step the drones' collision spheres are moved to their integrated
poses, one `performCollisionDetection` finds every contact, and one `rayTestBatch` casts every range ray.
Areas are far enough apart that nothing in one can touch or be seen from another, and each area is rebuilt
on its own from its own random stream.
"""

from __future__ import annotations

import gc
import math
from contextlib import contextmanager
from operator import itemgetter

import numpy as np
import pybullet as pb

from flightstack.brief import MissionBrief
from flightstack.profile import VehicleProfile
from flightstack.scenario import Scenario, arena_walls

from .geometry import AreaLayout, Box, Cylinder, Shape

# Collision and ray-hit codes, per drone per step.
NONE, GROUND, OBSTACLE, BOUNDARY, DRONE = range(5)
KIND_NAMES = ("none", "ground", "obstacle", "boundary", "drone")
_ROLE_CODE = {"obstacle": OBSTACLE, "alley": OBSTACLE, "boundary": BOUNDARY}
_FIRST, _THIRD = itemgetter(0), itemgetter(2)  # body id and hit fraction of a rayTestBatch result
_PARK_Z = -100.0  # inactive drones wait here, out of every scene


@contextmanager
def _no_gc():
    """Pause the cyclic garbage collector: a ray batch hands PyBullet, and gets back, ~10^4 small lists and
    tuples per step, which trigger collections that scan the whole heap, a cost that grows with everything
    else the process holds. Nothing made inside forms a cycle, so reference counting frees all of it."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class LayoutError(RuntimeError):
    """A scenario's random generator could not place what it asks for."""


def area_origins(scenario: Scenario) -> np.ndarray:
    """(K, 2) centres of the areas on a square-ish grid, separated by the scenario's gap."""
    cols = math.ceil(math.sqrt(scenario.areas))
    pitch_x = scenario.arena.size_m[0] + scenario.area_gap_m
    pitch_y = scenario.arena.size_m[1] + scenario.area_gap_m
    k = np.arange(scenario.areas)
    return np.stack([(k % cols) * pitch_x, (k // cols) * pitch_y], axis=1).astype(float)


ObstaclePrototype = tuple[str, float, float]  # kind, size (radius or half side), box aspect ratio
POOL_FACTOR = 3  # prototypes per requested obstacle: variety across resets without creating bodies


def draw_obstacle_pool(scenario: Scenario, rng: np.random.Generator) -> list[ObstaclePrototype]:
    """Shapes an area draws its obstacles from. PyBullet bodies cannot be resized and creating a body is slow
    compared with moving one, so the world creates one body per prototype once and an area reset only
    moves them."""
    gen = scenario.arena.obstacles
    if gen is None:
        return []
    return [
        (
            gen.kinds[rng.integers(len(gen.kinds))],
            float(rng.uniform(*gen.size_m)),
            float(rng.uniform(0.5, 1.0)),
        )
        for _ in range(POOL_FACTOR * gen.count)
    ]


def generate_layout(
    brief: MissionBrief,
    index: int,
    rng: np.random.Generator,
    pool: list[ObstaclePrototype] | None = None,
) -> AreaLayout:
    """Walls, alleys, random obstacles and the brief's spawn points of one area (pure geometry, no PyBullet).

    The walls are the scenario's (`flightstack.scenario.arena_walls`) placed at the brief's origin. Obstacles
    are prototypes of `pool` (a fresh pool if None) placed at random, clear of the brief's spawn points and
    route; `layout.obstacle_prototypes` says which prototype each obstacle is, in the order they follow the
    fixed shapes."""
    scenario = brief.scenario
    arena = scenario.arena
    ox, oy = brief.origin_m
    h = arena.height_m
    shapes: list[Shape] = [
        Box((ox + w.center_m[0], oy + w.center_m[1], h / 2), (w.half_m[0], w.half_m[1], h / 2), 0.0, w.role)
        for w in arena_walls(arena)
    ]
    spawn = np.array(brief.spawn_m, dtype=float)
    used: list[int] = []
    if arena.obstacles is not None and arena.obstacles.count:
        pool = draw_obstacle_pool(scenario, rng) if pool is None else pool
        placed = _random_obstacles(brief, spawn, shapes, pool, rng)
        shapes += [shape for _, shape in placed]
        used = [prototype for prototype, _ in placed]
    return AreaLayout(index, (ox, oy), arena.size_m, h, tuple(shapes), spawn, tuple(used))


def _random_obstacles(
    brief: MissionBrief,
    spawn: np.ndarray,
    fixed: list[Shape],
    pool: list[ObstaclePrototype],
    rng,
) -> list[tuple[int, Shape]]:
    scenario = brief.scenario
    gen = scenario.arena.obstacles
    assert gen is not None
    sx, sy = scenario.arena.size_m
    ox, oy = brief.origin_m
    waypoints = [(ox + x, oy + y) for x, y, _ in scenario.mission.waypoints_m] + [w[:2] for w in brief.waypoints_m]
    keep_clear = [np.array(point) for point in dict.fromkeys(waypoints)] + list(spawn[:, :2])
    placed: list[tuple[int, Shape]] = []
    free = list(rng.permutation(len(pool)))
    for attempt in range(500 * gen.count):
        if not free:
            break
        prototype = free[attempt % len(free)]
        kind, size, aspect = pool[prototype]
        margin = size * (math.sqrt(2) if kind == "box" else 1.0)
        x = ox + rng.uniform(-sx / 2 + margin, sx / 2 - margin)
        y = oy + rng.uniform(-sy / 2 + margin, sy / 2 - margin)
        center = (x, y, gen.height_m / 2)
        if kind == "cylinder":
            shape: Shape = Cylinder(center, size, gen.height_m, "obstacle")
        else:
            half = (size, size * aspect, gen.height_m / 2)
            shape = Box(center, half, float(rng.uniform(-math.pi, math.pi)), "obstacle")
        if any(_distance_to_shape(q, shape) < gen.clearance_m for q in keep_clear):
            continue
        others = [s for _, s in placed] + [s for s in fixed if s.role != "boundary"]
        if any(_shape_gap(shape, other) < gen.min_gap_m for other in others):
            continue
        placed.append((int(prototype), shape))
        free.remove(prototype)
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
            col = pb.createCollisionShape(
                pb.GEOM_CYLINDER, radius=shape.radius_m, height=shape.height_m, physicsClientId=self.client
            )
            orn = (0.0, 0.0, 0.0, 1.0)
        else:
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=shape.half_extents_m, physicsClientId=self.client)
            orn = (0.0, 0.0, math.sin(shape.yaw_rad / 2), math.cos(shape.yaw_rad / 2))
        body = pb.createMultiBody(0, col, basePosition=shape.center_m, baseOrientation=orn, physicsClientId=self.client)
        self.register(body, _ROLE_CODE[shape.role], index)
        return body

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)


class World:
    """Every area's static geometry, twice: once for range rays, once with one sphere per drone for contacts.

    Two PyBullet clients because a ray batch pays for every dynamic body the broad phase has seen move: with
    the drone spheres in the ray scene every ray would pay for all of them, so the ray scene holds only
    static geometry and ray hits on drones are computed exactly as spheres instead (`raycast.add_drone_hits`).
    Walls, alleys and obstacle bodies are built once; an area reset moves its obstacles.
    """

    def __init__(self, scenario: Scenario, profile: VehicleProfile) -> None:
        self.scenario = scenario
        self.drones_per_area = scenario.swarm.drones
        self.count = scenario.areas * self.drones_per_area
        self.origins = area_origins(scenario)
        self.radius_m = profile.airframe.collision_radius_m
        self.rays = _Scene()
        self.touch = _Scene()
        # The floor the down rays see: one thin box per area rather than an infinite plane, whose bounding
        # box every horizontal ray would overlap, which every ray would then pay for.
        sx, sy = scenario.arena.size_m
        half = (sx / 2 + scenario.area_gap_m / 2, sy / 2 + scenario.area_gap_m / 2, 0.05)
        for ox, oy in self.origins:
            floor = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.rays.client)
            body = pb.createMultiBody(0, floor, basePosition=(ox, oy, -0.05), physicsClientId=self.rays.client)
            self.rays.register(body, GROUND, -1)
        sphere = pb.createCollisionShape(pb.GEOM_SPHERE, radius=self.radius_m, physicsClientId=self.touch.client)
        self.drone_bodies = []
        for d in range(self.count):
            body = pb.createMultiBody(
                1.0, sphere, basePosition=(float(d), 0.0, _PARK_Z), physicsClientId=self.touch.client
            )
            self.touch.register(body, DRONE, d)
            self.drone_bodies.append(body)
        self._parked = np.ones(self.count, dtype=bool)
        self._fixed_built = np.zeros(scenario.areas, dtype=bool)
        self._pools: list[list | None] = [None] * scenario.areas
        self._prototype_bodies: list[list[list[int]]] = [[] for _ in range(scenario.areas)]  # [ray, touch] ids
        self.layouts: list[AreaLayout | None] = [None] * scenario.areas

    def set_obstacle_pools(self, rngs: list[np.random.Generator]) -> None:
        """Draw every area's obstacle prototypes (one stream per area) and create their bodies, parked."""
        height = self.scenario.arena.obstacles.height_m if self.scenario.arena.obstacles else 0.0
        for area, rng in enumerate(rngs):
            for bodies in self._prototype_bodies[area]:
                for scene, body in zip((self.rays, self.touch), bodies, strict=True):
                    pb.removeBody(body, physicsClientId=scene.client)
                    scene.kind[body] = NONE
            self._pools[area] = draw_obstacle_pool(self.scenario, rng)
            self._prototype_bodies[area] = []
            for j, (kind, size, aspect) in enumerate(self._pools[area]):
                park = self._prototype_park(area, j)
                prototype: Shape = (
                    Cylinder(park, size, height, "obstacle")
                    if kind == "cylinder"
                    else Box(park, (size, size * aspect, height / 2), 0.0, "obstacle")
                )
                self._prototype_bodies[area].append(
                    [scene.add_shape(prototype, -1) for scene in (self.rays, self.touch)]
                )

    @staticmethod
    def _prototype_park(area: int, prototype: int) -> tuple[float, float, float]:
        return (float(area * 100 + 2 * prototype), 1000.0, _PARK_Z - 10.0)

    def build_area(self, area: int, brief: MissionBrief, rng: np.random.Generator) -> AreaLayout:
        """(Re)generate one area's obstacles around the brief's spawn points; the other areas are untouched.

        Walls are created on the first build; obstacles are the area's prototype bodies moved into place
        (unused ones wait below the floor)."""
        if self._pools[area] is None:
            raise RuntimeError("set_obstacle_pools must be called before build_area")
        layout = generate_layout(brief, area, rng, self._pools[area])
        fixed = [(i, shape) for i, shape in enumerate(layout.shapes) if shape.role != "obstacle"]
        if not self._fixed_built[area]:
            for i, shape in fixed:
                for scene in (self.rays, self.touch):
                    scene.add_shape(shape, i)
            self._fixed_built[area] = True
        placed = dict(zip(layout.obstacle_prototypes, range(len(fixed), len(layout.shapes)), strict=True))
        for j, bodies in enumerate(self._prototype_bodies[area]):
            if j in placed:
                shape = layout.shapes[placed[j]]
                position, yaw, index = shape.center_m, getattr(shape, "yaw_rad", 0.0), placed[j]
            else:
                position, yaw, index = self._prototype_park(area, j), 0.0, -1
            orientation = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
            for scene, body in zip((self.rays, self.touch), bodies, strict=True):
                pb.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=scene.client)
                scene.index[body] = index
        self.layouts[area] = layout
        return layout

    def contacts(self, pos: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Penetrating contacts of each active drone at `pos`: (kind, other) per drone.

        Drone-drone beats boundary beats obstacle when a drone touches several things at once, so that the
        most severe collision is the one reported (docs/reward-design.md, Priorities). Inactive
        drones are parked below the floor, out of everything.
        """
        client = self.touch.client
        identity = (0.0, 0.0, 0.0, 1.0)
        live = np.flatnonzero(active).tolist()
        for d, row in zip(live, pos[live].tolist(), strict=True):
            pb.resetBasePositionAndOrientation(self.drone_bodies[d], row, identity, physicsClientId=client)
        for d in np.flatnonzero(~active & ~self._parked).tolist():
            pb.resetBasePositionAndOrientation(
                self.drone_bodies[d], (float(d), 0.0, _PARK_Z), identity, physicsClientId=client
            )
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

    def cast_rays(self, start: list, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hit fraction along each segment start->end against the static geometry and floor (1 where nothing
        is hit), and what was hit. `start` is a list of [x, y, z] rows: rays from one drone share its row
        object, which halves the cost of handing 10^4 floats to PyBullet."""
        with _no_gc():
            # numThreads=0: every core (pybullet's default is one thread), since the rays are independent.
            hits = pb.rayTestBatch(start, end.tolist(), numThreads=0, physicsClientId=self.rays.client)
            ids = np.fromiter(map(_FIRST, hits), dtype=np.int64, count=len(hits))
            frac = np.fromiter(map(_THIRD, hits), dtype=np.float64, count=len(hits))
            del hits
        hit = ids >= 0
        kind = np.where(hit, self.rays.kind[np.maximum(ids, 0)], NONE).astype(np.int8)
        return np.where(hit, frac, 1.0), kind

    def close(self) -> None:
        self.rays.close()
        self.touch.close()
