"""The swarm policy's observation: one layout, one normalisation, one neighbour-slot policy, one version id.

Training (batched over every drone of every training area) and a real drone (one group) build observations
with the same function, from the estimated, noisy quantities the caller hands in. Arrays are groups G x
drones N; what drone i knows of drone j is j's own estimate, as a peer message delivers it.

Every vector is expressed in the observer's heading frame (world ENU rotated by minus the observer's
estimated yaw), so a policy that sees it cannot depend on which way the drone happens to point. Two blocks
stay in world terms on purpose: `boundary` (the geofence's sides are world axes) and `heading` itself.

Neighbour slots follow the reward design (docs/reward-design.md, Neighbour slots): a variable number of
sensed neighbours goes into K fixed slots, each sensed neighbour into one slot chosen at random on every call
("random-slots"), instead of zero-fill, which the design's authors found misleads the network. "zero-fill"
and "nearest-first" exist for comparison.
"""

from __future__ import annotations

import json
import math
import operator
from dataclasses import dataclass

import numpy as np

from .specs import number_text, spec_from_metadata

SLOT_POLICIES = ("random-slots", "zero-fill", "nearest-first")
OBSERVATION_VERSION = "swarm-obs-v1"
METADATA_PREFIX = "observation."
_FLOAT_FIELDS = ("sense_m", "max_speed_m_s", "ray_range_m")
_INT_FIELDS = ("neighbour_slots", "rays", "dims")


class ObservationSpecError(ValueError):
    """An observation spec, its metadata or an observation does not fit: the message names the field."""


@dataclass(frozen=True)
class ObservationSpec:
    """Layout and normalisation of one drone's observation vector."""

    neighbour_slots: int
    """K: neighbours the observation has room for; more sensed ones than K keep the K nearest."""
    rays: int
    """R: horizontal range rays, body frame, counter-clockwise from forward."""
    dims: int = 2
    """2: planar vectors (x, y) and planar neighbour distance; 3: with altitude (x, y, z)."""
    slot_policy: str = "random-slots"
    """How sensed neighbours are placed in the K slots; one of SLOT_POLICIES."""
    sense_m: float = 2.0
    """Sensing radius: neighbours within it are observed; positions and boundary distances are divided by it."""
    max_speed_m_s: float = 1.0
    """Velocities are divided by it."""
    ray_range_m: float = 2.0
    """Ray ranges are divided by it and clipped to [0, 1]; 1 means nothing within range."""

    def __post_init__(self) -> None:
        for name in _INT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool):
                raise ObservationSpecError(f"{name}: must be an integer, got {value!r}")
            try:
                value = operator.index(value)
            except TypeError:
                raise ObservationSpecError(f"{name}: must be an integer, got {value!r}") from None
            object.__setattr__(self, name, value)
        if self.neighbour_slots < 1:
            raise ObservationSpecError(f"neighbour_slots: must be >= 1, got {self.neighbour_slots}")
        if self.rays < 0:
            raise ObservationSpecError(f"rays: must be >= 0, got {self.rays}")
        if self.dims not in (2, 3):
            raise ObservationSpecError(f"dims: must be 2 or 3, got {self.dims}")
        if self.slot_policy not in SLOT_POLICIES:
            raise ObservationSpecError(f"slot_policy: must be one of {SLOT_POLICIES}, got {self.slot_policy!r}")
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise ObservationSpecError(f"{name}: must be a number, got {value!r}")
            value = float(value)
            if not (math.isfinite(value) and value > 0.0):
                raise ObservationSpecError(f"{name}: must be finite and > 0, got {value}")
            object.__setattr__(self, name, value)

    def layout(self) -> list[tuple[str, int]]:
        """Named blocks of the observation vector, in order, with their sizes."""
        k, d = self.neighbour_slots, self.dims
        return [
            ("own_velocity", d),
            ("neighbour_position", k * d),
            ("neighbour_velocity", k * d),
            ("neighbour_mask", k),
            ("rays", self.rays),
            ("boundary", 4),
            ("heading", 2),
            ("formation", 3),
            ("leader", 2 * d + 1),
            ("role", 2),
        ]

    def slices(self) -> dict[str, slice]:
        """Where each named block lies in the observation vector."""
        out: dict[str, slice] = {}
        start = 0
        for name, size in self.layout():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def size(self) -> int:
        return sum(size for _, size in self.layout())

    @property
    def spec_id(self) -> str:
        """Changes whenever the layout or the meaning of a value changes; numbers are written exactly."""
        return (
            f"{OBSERVATION_VERSION}/K{self.neighbour_slots}/R{self.rays}/D{self.dims}/{self.slot_policy}"
            f"/s{number_text(self.sense_m)}/v{number_text(self.max_speed_m_s)}/r{number_text(self.ray_range_m)}"
        )

    def to_metadata(self) -> dict[str, str]:
        """String entries for an exported policy's metadata (ONNX metadata_props), keys under METADATA_PREFIX."""
        entries = {
            "spec_id": self.spec_id,
            "version": OBSERVATION_VERSION,
            "layout": json.dumps(self.layout()),
            "neighbour_slots": str(self.neighbour_slots),
            "rays": str(self.rays),
            "dims": str(self.dims),
            "slot_policy": self.slot_policy,
            "sense_m": repr(self.sense_m),
            "max_speed_m_s": repr(self.max_speed_m_s),
            "ray_range_m": repr(self.ray_range_m),
        }
        return {METADATA_PREFIX + key: value for key, value in entries.items()}

    @classmethod
    def from_metadata(cls, metadata: dict[str, str]) -> ObservationSpec:
        """The spec `to_metadata` wrote. Other keys are ignored; an unknown version, a missing or malformed
        entry, or a spec id or layout that disagrees with the fields raises ObservationSpecError naming the key."""

        converters = {name: int for name in _INT_FIELDS} | {name: float for name in _FLOAT_FIELDS}
        spec, entry = spec_from_metadata(
            cls,
            metadata,
            prefix=METADATA_PREFIX,
            version=OBSERVATION_VERSION,
            what="observation",
            error=ObservationSpecError,
            converters=converters,
        )
        try:
            layout = [(str(name), int(size)) for name, size in json.loads(entry("layout"))]
        except (ValueError, TypeError):
            raise ObservationSpecError(f"{METADATA_PREFIX}layout: malformed value {entry('layout')!r}") from None
        if layout != spec.layout():
            raise ObservationSpecError(f"{METADATA_PREFIX}layout: disagrees with the fields ({spec.layout()})")
        return spec


@dataclass
class ObservationInputs:
    """What every drone of every group knows this tick: its own estimates, shared with its peers.

    Entries of dead drones are never read (they may be NaN)."""

    pos_m: np.ndarray
    """(G, N, 3) each drone's own position estimate, world ENU."""
    vel_m_s: np.ndarray
    """(G, N, 3) each drone's own velocity estimate, world ENU."""
    yaw_rad: np.ndarray
    """(G, N) each drone's estimated yaw (heading of body x, counter-clockwise from east)."""
    alive: np.ndarray
    """(G, N) bool: the drone flies and its state is current."""
    rays_m: np.ndarray
    """(G, N, R) body-frame ray ranges; +inf for no hit is allowed."""
    geofence_m: np.ndarray
    """(G, 4) [x_min, x_max, y_min, y_max] of each group's geofence."""
    sensed_counts: np.ndarray
    """(G, N, 3) int: previous, current and largest sensed neighbour count (see update_sensed_counts)."""
    leader: np.ndarray
    """(G,) int: index of each group's leader, or -1 for none."""
    leader_waypoint_m: np.ndarray
    """(G, 3) the leader's next waypoint, world ENU."""
    role: np.ndarray
    """(G, N) int: 0 follower, 1 leader."""

    @property
    def shape(self) -> tuple[int, int]:
        """(G, N)."""
        groups, drones = np.shape(self.pos_m)[:2]
        return groups, drones


def _checked(spec: ObservationSpec, inputs: ObservationInputs) -> dict[str, np.ndarray]:
    """Inputs as arrays of the right shapes, dead drones' entries replaced by zeros."""
    pos = np.asarray(inputs.pos_m, dtype=float)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise ValueError(f"pos_m: must have shape (groups, drones, 3), got {pos.shape}")
    groups, drones = pos.shape[:2]
    expected = {
        "vel_m_s": (groups, drones, 3),
        "yaw_rad": (groups, drones),
        "alive": (groups, drones),
        "rays_m": (groups, drones, spec.rays),
        "geofence_m": (groups, 4),
        "sensed_counts": (groups, drones, 3),
        "leader": (groups,),
        "leader_waypoint_m": (groups, 3),
        "role": (groups, drones),
    }
    arrays = {"pos_m": pos}
    for name, shape in expected.items():
        value = np.asarray(getattr(inputs, name))
        if value.shape != shape:
            raise ValueError(f"{name}: must have shape {shape}, got {value.shape}")
        arrays[name] = value
    if arrays["alive"].dtype != bool:
        raise ValueError(f"alive: must be bool, got {arrays['alive'].dtype}")
    for name in ("sensed_counts", "leader", "role"):
        if arrays[name].dtype.kind not in "iu":  # np.issubdtype(..., np.integer), at a tenth of its cost
            raise ValueError(f"{name}: must be integers, got {arrays[name].dtype}")
    alive = arrays["alive"]
    leader = arrays["leader"]
    if ((leader < -1) | (leader >= drones)).any():
        raise ValueError(f"leader: indices must lie in [-1, {drones}), got {leader.tolist()}")
    role = arrays["role"]
    if (((role != 0) & (role != 1)) & alive).any():
        raise ValueError("role: must be 0 (follower) or 1 (leader)")
    all_alive = bool(alive.all())
    for name in ("pos_m", "vel_m_s", "yaw_rad"):
        value = np.asarray(arrays[name], dtype=float)
        if all_alive and np.isfinite(value).all():  # the common case: nothing to count, nothing to zero
            arrays[name] = value
            continue
        finite = np.isfinite(value) if value.ndim == 2 else np.isfinite(value).all(axis=-1)
        bad = int(np.count_nonzero(alive & ~finite))
        if bad:
            raise ValueError(f"{name}: {bad} alive drones have non-finite estimates")
        mask = alive if value.ndim == 2 else alive[..., None]
        arrays[name] = np.where(mask, value, 0.0)
    rays = np.asarray(arrays["rays_m"], dtype=float)
    if (np.isnan(rays) & alive[..., None]).any():
        raise ValueError("rays_m: NaN ranges for alive drones (use +inf for no hit)")
    arrays["rays_m"] = rays
    for name in ("geofence_m", "leader_waypoint_m"):
        arrays[name] = np.asarray(arrays[name], dtype=float)
    return arrays


def _clip_norm(vectors: np.ndarray, limit: float = 1.0) -> np.ndarray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors * (limit / np.maximum(norm, limit))


def _sensed(spec: ObservationSpec, pos: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World offsets p_j - p_i (G, N, N, 3), their distance (G, N, N) in spec.dims, and which j i senses."""
    offsets = pos[:, None, :, :] - pos[:, :, None, :]
    distance = np.linalg.norm(offsets[..., : spec.dims], axis=-1)
    drones = pos.shape[1]
    sensed = alive[:, :, None] & alive[:, None, :] & ~np.eye(drones, dtype=bool) & (distance <= spec.sense_m)
    return offsets, distance, sensed


def count_neighbours(spec: ObservationSpec, pos_m: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(G, N) int: how many alive drones each alive drone senses (all of them, not capped at K)."""
    alive = np.asarray(alive, dtype=bool)
    pos = np.where(alive[..., None], np.asarray(pos_m, dtype=float), 0.0)
    return _sensed(spec, pos, alive)[2].sum(axis=-1)


def update_sensed_counts(counts: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Next (G, N, 3) formation counts: the old current becomes previous, `current` (G, N) the new current,
    largest keeps the maximum so far."""
    counts = np.asarray(counts)
    current = np.asarray(current, dtype=counts.dtype)
    return np.stack([counts[..., 1], current, np.maximum(counts[..., 2], current)], axis=-1)


def _slot_neighbours(
    spec: ObservationSpec, distance: np.ndarray, sensed: np.ndarray, rng: np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray]:
    """Which drone fills each of the K slots of each observer (G, N, K) and whether the slot is filled."""
    groups, drones = sensed.shape[:2]
    slots = spec.neighbour_slots
    # Sensed drones first, nearest first (stable: equal distances keep index order); the rest after them.
    order = np.argsort(np.where(sensed, distance, np.inf), axis=-1, kind="stable")
    kept = min(slots, drones)
    chosen = order[..., :kept]
    filled = np.take_along_axis(sensed, chosen, axis=-1)
    if kept < slots:
        pad = ((0, 0), (0, 0), (0, slots - kept))
        chosen = np.pad(chosen, pad)
        filled = np.pad(filled, pad)
    if spec.slot_policy == "zero-fill":
        by_index = np.argsort(np.where(filled, chosen, drones), axis=-1, kind="stable")
        chosen = np.take_along_axis(chosen, by_index, axis=-1)
        filled = np.take_along_axis(filled, by_index, axis=-1)
    elif spec.slot_policy == "random-slots":
        if rng is None:
            raise ValueError("random-slots needs a random generator (rng)")
        # An independent random permutation of the K slots per observer: candidate m goes to slot perm[m].
        perm = rng.permuted(np.broadcast_to(np.arange(slots), (groups, drones, slots)), axis=-1)
        placed = np.empty_like(chosen)
        placed_filled = np.empty_like(filled)
        np.put_along_axis(placed, perm, chosen, axis=-1)
        np.put_along_axis(placed_filled, perm, filled, axis=-1)
        chosen, filled = placed, placed_filled
    return chosen, filled


def build_observations(
    spec: ObservationSpec, inputs: ObservationInputs, rng: np.random.Generator | None = None
) -> np.ndarray:
    """(G, N, spec.size) float32 observations of every drone; dead drones get all zeros.

    rng draws the random slot arrangement (a fresh one every call); only "random-slots" needs it."""
    arrays = _checked(spec, inputs)
    pos, vel, yaw, alive = arrays["pos_m"], arrays["vel_m_s"], arrays["yaw_rad"], arrays["alive"]
    groups, drones = alive.shape
    dims = spec.dims
    cos, sin = np.cos(yaw), np.sin(yaw)

    def heading_frame(world: np.ndarray) -> np.ndarray:
        """World vectors (G, N, ..., 3) of each observer, rotated by minus its yaw; first `dims` components."""
        extra = (slice(None), slice(None)) + (None,) * (world.ndim - 3)
        c, s = cos[extra], sin[extra]
        x, y = world[..., 0], world[..., 1]
        return np.stack([c * x + s * y, c * y - s * x, world[..., 2]], axis=-1)[..., :dims]

    offsets, distance, sensed = _sensed(spec, pos, alive)
    slot, filled = _slot_neighbours(spec, distance, sensed, rng)
    slot_offsets = np.take_along_axis(offsets, slot[..., None], axis=2)  # (G, N, K, 3)
    slot_vel = np.take_along_axis(np.broadcast_to(vel[:, None], offsets.shape), slot[..., None], axis=2)
    neighbour_position = np.where(filled[..., None], heading_frame(slot_offsets) / spec.sense_m, 0.0)
    neighbour_velocity = np.where(
        filled[..., None], heading_frame(slot_vel - vel[:, :, None]) / spec.max_speed_m_s, 0.0
    )

    geofence = arrays["geofence_m"][:, None, :]  # (G, 1, 4)
    boundary = np.stack(
        [
            geofence[..., 1] - pos[..., 0],
            pos[..., 0] - geofence[..., 0],
            geofence[..., 3] - pos[..., 1],
            pos[..., 1] - geofence[..., 2],
        ],
        axis=-1,
    )

    leader = arrays["leader"]
    leader_index = np.maximum(leader, 0)
    group_rows = np.arange(groups)
    has_leader = (leader >= 0) & alive[group_rows, leader_index]
    knows_leader = has_leader[:, None] & (np.arange(drones)[None, :] != leader[:, None]) & alive
    to_leader = heading_frame(pos[group_rows, leader_index][:, None, :] - pos) / spec.sense_m
    to_waypoint = heading_frame(arrays["leader_waypoint_m"][:, None, :] - pos) / spec.sense_m
    leader_block = np.concatenate(
        [
            np.where(knows_leader[..., None], _clip_norm(to_leader), 0.0),
            np.where(knows_leader[..., None], _clip_norm(to_waypoint), 0.0),
            knows_leader[..., None].astype(float),
        ],
        axis=-1,
    )

    blocks = {
        "own_velocity": heading_frame(vel) / spec.max_speed_m_s,
        "neighbour_position": neighbour_position.reshape(groups, drones, -1),
        "neighbour_velocity": neighbour_velocity.reshape(groups, drones, -1),
        "neighbour_mask": filled.astype(float),
        "rays": np.clip(arrays["rays_m"] / spec.ray_range_m, 0.0, 1.0),
        "boundary": np.clip(boundary / spec.sense_m, 0.0, 1.0),
        "heading": np.stack([cos, sin], axis=-1),
        "formation": arrays["sensed_counts"] / spec.neighbour_slots,
        "leader": leader_block,
        "role": np.stack([arrays["role"] == 0, arrays["role"] == 1], axis=-1).astype(float),
    }
    obs = np.concatenate([blocks[name] for name, _ in spec.layout()], axis=-1)
    return np.where(alive[..., None], obs, 0.0).astype(np.float32)


def _clip01(value: float) -> float:
    """np.clip(value, 0.0, 1.0) on one Python float, to the bit (a -0.0 stays -0.0, NaN stays NaN)."""
    if value < 0.0:
        return 0.0
    return 1.0 if value > 1.0 else value


def _turn(cos: float, sin: float, dims: int, x: float, y: float, z: float) -> list[float]:
    """A world vector rotated by minus the observer's yaw, its first `dims` components (heading frame)."""
    return [cos * x + sin * y, cos * y - sin * x, z][:dims]


def _norm(vector: list[float]) -> float:
    """np.linalg.norm of a short vector, to the bit: the squares summed in order, then the square root."""
    total = 0.0
    for v in vector:
        total += v * v
    return math.sqrt(total)


def build_own_observation(
    spec: ObservationSpec, inputs: ObservationInputs, drone: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """(spec.size,) float32: the observation of one drone of a single group, what a drone builds of itself.

    Equal to `build_observations(spec, inputs, rng)[0, drone]`, bit for bit, and it advances rng exactly as
    that call does (random-slots draws the whole group's slot permutations, which costs a few microseconds,
    and keeps this drone's), so the two can be swapped without changing a flight. It does only this
    drone's share of the work (its distances to the others, N not N x N, one sort, one rotation of the
    vectors it observes), on Python floats: for one drone's handful of numbers that is a third of the
    time of numpy's per-call overhead, and the same IEEE operations in the same order give the same bits."""
    arrays = _checked(spec, inputs)
    alive_all = arrays["alive"]
    groups, drones = alive_all.shape
    if groups != 1:
        raise ValueError(f"build_own_observation: inputs must hold one group, got {groups}")
    drone = operator.index(drone)
    if not 0 <= drone < drones:
        raise ValueError(f"drone: must lie in [0, {drones}), got {drone}")
    slots, dims, sense_m, speed = spec.neighbour_slots, spec.dims, spec.sense_m, spec.max_speed_m_s
    perm = None
    if spec.slot_policy == "random-slots":
        if rng is None:
            raise ValueError("random-slots needs a random generator (rng)")
        perm = rng.permuted(np.broadcast_to(np.arange(slots), (1, drones, slots)), axis=-1)[0, drone].tolist()
    alive = alive_all[0].tolist()
    if not alive[drone]:
        return np.zeros(spec.size, dtype=np.float32)
    pos, vel = arrays["pos_m"][0].tolist(), arrays["vel_m_s"][0].tolist()
    (px, py, pz), (vx, vy, vz) = pos[drone], vel[drone]

    # The operations of the batched builder on this drone's row, in its order, so the floats agree.
    offsets = [(x - px, y - py, z - pz) for x, y, z in pos]
    if dims == 2:  # _norm written out: (0 + a) + b is a + b for squares
        distance = [math.sqrt(x * x + y * y) for x, y, _ in offsets]
    else:
        distance = [math.sqrt(x * x + y * y + z * z) for x, y, z in offsets]
    sensed = [a and d <= sense_m for a, d in zip(alive, distance, strict=True)]
    sensed[drone] = False
    order = sorted(range(drones), key=lambda j: distance[j] if sensed[j] else math.inf)  # stable, as argsort's
    kept = min(slots, drones)
    chosen = order[:kept] + [0] * (slots - kept)
    filled = [sensed[j] for j in order[:kept]] + [False] * (slots - kept)
    if spec.slot_policy == "zero-fill":
        by_index = sorted(range(slots), key=lambda m: chosen[m] if filled[m] else drones)
        chosen, filled = [chosen[m] for m in by_index], [filled[m] for m in by_index]
    elif perm is not None:
        placed, placed_filled = [0] * slots, [False] * slots
        for m, slot in enumerate(perm):
            placed[slot], placed_filled[slot] = chosen[m], filled[m]
        chosen, filled = placed, placed_filled

    yaw = np.asarray(arrays["yaw_rad"][0])
    cos, sin = float(np.cos(yaw)[drone]), float(np.sin(yaw)[drone])
    zero = [0.0] * dims
    neighbour_position: list[float] = []
    neighbour_velocity: list[float] = []
    for j, full in zip(chosen, filled, strict=True):
        if full:
            ox, oy, oz = offsets[j]
            x, y, z = vel[j]
            neighbour_position += [v / sense_m for v in _turn(cos, sin, dims, ox, oy, oz)]
            neighbour_velocity += [v / speed for v in _turn(cos, sin, dims, x - vx, y - vy, z - vz)]
        else:
            neighbour_position += zero
            neighbour_velocity += zero

    leader = int(arrays["leader"][0])
    leader_index = max(leader, 0)
    if leader >= 0 and alive[leader_index] and drone != leader:
        lx, ly, lz = pos[leader_index]
        wx, wy, wz = arrays["leader_waypoint_m"][0].tolist()
        leader_block = []
        for x, y, z in ((lx - px, ly - py, lz - pz), (wx - px, wy - py, wz - pz)):
            guide = [v / sense_m for v in _turn(cos, sin, dims, x, y, z)]
            scale = 1.0 / max(_norm(guide), 1.0)
            leader_block += [v * scale for v in guide]
        leader_block.append(1.0)
    else:
        leader_block = [0.0] * (2 * dims + 1)

    x_min, x_max, y_min, y_max = arrays["geofence_m"][0].tolist()
    boundary = (x_max - px, px - x_min, y_max - py, py - y_min)
    role = int(arrays["role"][0, drone])
    blocks = {
        "own_velocity": [v / speed for v in _turn(cos, sin, dims, vx, vy, vz)],
        "neighbour_position": neighbour_position,
        "neighbour_velocity": neighbour_velocity,
        "neighbour_mask": [float(full) for full in filled],
        "rays": [_clip01(r / spec.ray_range_m) for r in arrays["rays_m"][0, drone].tolist()],
        "boundary": [_clip01(b / sense_m) for b in boundary],
        "heading": [cos, sin],
        "formation": [c / slots for c in arrays["sensed_counts"][0, drone].tolist()],
        "leader": leader_block,
        "role": [float(role == 0), float(role == 1)],
    }
    values: list[float] = []
    for name, _ in spec.layout():
        values += blocks[name]
    return np.array(values, dtype=np.float32)


def decode(spec: ObservationSpec, obs: np.ndarray) -> dict[str, np.ndarray]:
    """Split observations (..., spec.size) into their named blocks.

    Vector blocks come back as (..., dims), neighbour blocks as (..., K, dims) and (..., K); "leader" is
    split further into "leader_vector" (..., dims), "waypoint_vector" (..., dims) and "leader_known" (...)."""
    obs = np.asarray(obs)
    if obs.shape[-1:] != (spec.size,):
        raise ObservationSpecError(f"observation: last axis must be {spec.size} for {spec.spec_id}, got {obs.shape}")
    lead = obs.shape[:-1]
    k, d = spec.neighbour_slots, spec.dims
    out = {name: obs[..., where] for name, where in spec.slices().items()}
    out["neighbour_position"] = out["neighbour_position"].reshape(*lead, k, d)
    out["neighbour_velocity"] = out["neighbour_velocity"].reshape(*lead, k, d)
    out["leader_vector"] = out["leader"][..., :d]
    out["waypoint_vector"] = out["leader"][..., d : 2 * d]
    out["leader_known"] = out["leader"][..., 2 * d]
    return out
