"""The classical baseline every results table carries: flocking with potential fields, on the observation.

Reynolds' three rules in Olfati-Saber's pairwise form, plus potential-field repulsion from obstacles and
the geofence and an attraction to the leader. It reads exactly what a learned policy reads (one observation
vector per drone, decoded by `flightstack.observation.decode`) and answers in the policy's action space, so
it runs through the same environment, action mapping and metrics, and a table row "baseline" differs from
a row "PPO" only in the function from observation to action. It needs nothing but numpy and flightstack,
so a drone's onboard loop flies it exactly as the environment does (the default policy until one ships).

Per drone, in its heading frame (every vector of the observation is in that frame), the velocity setpoint is
the sum of
- a pair term along each filled neighbour slot: attraction beyond the desired spacing, proportional to the
  excess and averaged over the neighbours (cohesion: a pull towards the group, not one pull per
  neighbour), and repulsion inside it that grows like 1/(d - too_close) and is summed (separation: two
  crowding neighbours are twice the danger). It is zero exactly at the desired spacing;
- alignment: a share of the neighbours' mean velocity (own velocity plus their mean relative velocity);
  a velocity setpoint has no memory of its own, so matching the neighbours has to name their velocity;
- obstacle repulsion: every ray shorter than the margin pushes opposite to its direction, with the same
  1/range growth, averaged over the rays that see something close so that the push does not depend on
  the ray count and walls on both sides of an alley cancel;
- sliding: before the separation and obstacle pushes are added, the part of every other term that points
  along a close ray is removed, in proportion to how close (all of it at contact, none at the margin). Crowding
  neighbours, the pull to the leader and cohesion then move a drone along a wall instead of into it:
  in a 0.5 m alley a sideways shove from a neighbour is what puts drones into the walls;
- geofence repulsion from the four sides, in world axes, rotated into the heading frame;
- for a follower that knows a leader: attraction to within a standoff distance of the leader, and a
  feed-forward velocity along the leader's course to its next waypoint, fading as the leader arrives;
- without a leader: a pull towards the geofence's centre, or, for a drone that senses nobody, a search
  (out of the arena's middle, then counter-clockwise on a ring inside the geofence, from where it senses
  the middle: the boundary block saturates at the sensing radius, so the centre is unknown there);
then limited to the speed limit and divided by the action's maximum speed.

`FlockingGains.chain` (off here; the imitation teacher of `sim_bullet.imitation` turns it on) makes the
leader-follower part a chain: each follower follows its predecessor, the nearest neighbour closer to the
leader, yields to every neighbour closer to the leader, does not overtake the leader near obstacles, and
slows down near walls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .action import ActionSpec
from .observation import ObservationSpec, decode
from .zones import ZoneRadii

# Distances in a 1/d term are floored at this fraction of the term's own range, so a contact gives a
# large but finite push (which the speed limit then caps).
_FLOOR_FRACTION = 0.05


@dataclass(frozen=True)
class FlockingGains:
    """Gains and distances of the flocking baseline, defaults sized for Crazyflie-class drones.

    The desired spacing and the too-close distance are not gains: they come from the scenario's zones
    (`FlockingBaseline.from_zones` takes the middle of the good region), so the baseline aims at the
    same region the reward pays for.
    """

    separation_gain_m_s: float = 0.4
    """Repulsion from one neighbour halfway in from the desired spacing to too-close; it doubles two thirds
    of the way in (0.25 m with the default zones), which is the speed limit, and grows without bound
    below that, so a crowding neighbour always wins over cohesion, alignment and the leader."""
    cohesion_gain_per_s: float = 0.8
    """m/s of pull per metre the neighbours lie beyond the desired spacing (on average): a lone neighbour
    at the edge of sensing (2 m) pulls with 1.24 m/s, past the speed limit, one in the good region's outer
    half with at most 0.12 m/s, so the flock gathers quickly but settles softly."""
    alignment_gain: float = 0.3
    """Share of the neighbours' mean velocity added to the setpoint (dimensionless); below 1 so that a
    flock without a leader slows down instead of drifting forever."""
    obstacle_gain_m_s: float = 0.5
    """Obstacle repulsion at half the margin (1/range growth, zero at the margin)."""
    yield_m: float = 0.5
    """A drone slows down for a neighbour ahead of it (within 45 degrees of where it is going) closer than
    this, to a stop at too-close: drones queue through a gap instead of arriving side by side."""
    obstacle_slide: float = 1.0
    """Share of the into-the-obstacle component removed from the other terms at contact (0 turns sliding
    off); it falls linearly to zero at the obstacle margin."""
    obstacle_margin_m: float = 0.5
    """Rays shorter than this push: the drone's own size (about 0.065 m to a propeller tip) plus the
    distance to brake from the speed limit with margin. Must stay below the ray range, where a ray reads
    "nothing seen"."""
    boundary_gain_m_s: float = 0.4
    """Geofence repulsion at half the margin, per side."""
    boundary_margin_m: float = 0.3
    """Distance to a geofence side below which it pushes (same reasoning as the obstacle margin); must stay
    below the sensing radius, where the boundary block saturates."""
    leader_gain_per_s: float = 0.8
    """m/s of pull towards the leader per metre beyond the standoff."""
    leader_standoff_m: float = 0.6
    """Followers are pulled to within this distance of the leader: the good region around the leader
    ends here (r_out, docs/reward-design.md, Zones)."""
    waypoint_gain_m_s: float = 0.3
    """Feed-forward speed along the leader's course (from the leader to its next waypoint), so followers
    move with the leader instead of only chasing it; the pull supplies the rest."""
    waypoint_fade_m: float = 0.5
    """When the leader is within this distance of its waypoint the feed-forward falls linearly to zero."""
    rendezvous_gain_per_s: float = 0.25
    """Without a leader, m/s of pull per metre towards the geofence's centre (estimated from the boundary
    block): groups that cannot sense each other meet there instead of forming separate flocks."""
    search_speed_m_s: float = 0.6
    """A drone that senses nobody and follows no leader searches at this speed instead of heading for the
    geofence's centre: the boundary block saturates at the sensing radius, so the centre can only be
    estimated near a side, and two groups resting in the arena's middle more than a sensing radius apart
    would never meet. The searcher leaves the middle (east, in world axes) and circles the arena
    counter-clockwise on a ring `search_ring_m` inside the geofence, from where it senses the middle."""
    search_ring_m: float = 1.2
    """Distance from the nearest geofence side at which a searching drone circles; below the sensing
    radius (where the boundary block saturates)."""
    rendezvous_corner_m: float = 0.0
    """When > 0, drones without a leader (alone or in a group) meet at the point this far inside the
    geofence's north-east corner instead of at its centre (a lone drone at the search speed, a group
    steering its centroid with the rendezvous gain): the corner can be found from anywhere (the middle
    reads saturated, so the way out of it is north-east), and every group flows to the same fixed point,
    where a ring search keeps lone drones apart forever (two drones circling at one speed never close
    their gap) and groups resting in the middle more than a sensing radius apart never merge. Must stay
    below the sensing radius. 0: the centre and the ring search."""
    chain: bool = False
    """Leader-follower chain (off in the baseline; the imitation teacher's option): a follower is pulled
    to its predecessor, the nearest neighbour closer to the leader than itself, instead of to the leader,
    and yields to every neighbour closer to the leader, so the swarm files through a gap in the order of
    its distance to the leader instead of arriving side by side; near obstacles a follower also stays
    behind the leader along its course (one that overtook it at a gap would enter first and hold it up)."""
    cautious_share: float = 1.0
    """With `chain`: the share of the speed limit left at contact with an obstacle (1: no slowing)."""
    speed_limit_m_s: float = 0.8
    """Horizontal speed limit of the setpoint (further limited by the action's maximum speed): leaves a
    follower 0.3 m/s to catch up with a 0.5 m/s leader."""

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if isinstance(value, bool):
                continue
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"FlockingGains.{name} must be finite and >= 0, got {value!r}")
        for name in ("obstacle_margin_m", "boundary_margin_m", "waypoint_fade_m", "speed_limit_m_s", "search_ring_m"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"FlockingGains.{name} must be > 0, got {getattr(self, name)!r}")


class FlockingBaseline:
    """Observation (M, size) -> action (M, dims) float32 in [-1, 1], batched over any M drones."""

    def __init__(
        self,
        obs_spec: ObservationSpec,
        action_spec: ActionSpec,
        desired_spacing_m: float,
        too_close_m: float,
        gains: FlockingGains = FlockingGains(),
    ) -> None:
        if not 0.0 < too_close_m < desired_spacing_m:
            raise ValueError(
                f"need 0 < too_close_m < desired_spacing_m, got too_close_m={too_close_m}, "
                f"desired_spacing_m={desired_spacing_m}"
            )
        if not gains.obstacle_margin_m < obs_spec.ray_range_m:
            raise ValueError(
                f"obstacle_margin_m {gains.obstacle_margin_m} must be below the ray range {obs_spec.ray_range_m}"
            )
        if not gains.boundary_margin_m < obs_spec.sense_m:
            raise ValueError(
                f"boundary_margin_m {gains.boundary_margin_m} must be below the sensing radius {obs_spec.sense_m}"
            )
        if not gains.rendezvous_corner_m < obs_spec.sense_m:
            raise ValueError(
                f"rendezvous_corner_m {gains.rendezvous_corner_m} must be below the sensing radius {obs_spec.sense_m}"
            )
        if not gains.search_ring_m < obs_spec.sense_m:
            raise ValueError(f"search_ring_m {gains.search_ring_m} must be below the sensing radius {obs_spec.sense_m}")
        if action_spec.dims != obs_spec.dims:
            raise ValueError(f"action dims {action_spec.dims} differ from observation dims {obs_spec.dims}")
        self.obs_spec = obs_spec
        self.action_spec = action_spec
        self.desired_spacing_m = float(desired_spacing_m)
        self.too_close_m = float(too_close_m)
        self.gains = gains
        angles = 2.0 * np.pi * np.arange(obs_spec.rays) / max(obs_spec.rays, 1)
        self._ray_directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (R, 2), heading frame

    @classmethod
    def from_zones(
        cls,
        obs_spec: ObservationSpec,
        action_spec: ActionSpec,
        zones: ZoneRadii,
        gains: FlockingGains = FlockingGains(),
    ) -> FlockingBaseline:
        """Desired spacing in the middle of the good region, repulsion steepening towards too-close."""
        desired = 0.5 * (zones.good_inner_m + zones.good_outer_m)
        return cls(obs_spec, action_spec, desired, zones.too_close_m, gains)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=float)
        if obs.ndim != 2:
            raise ValueError(f"observations must have shape (M, size), got {obs.shape}")
        blocks = decode(self.obs_spec, obs)
        cohesion, separation = self._pairs(blocks)
        steer = (
            cohesion
            + self._alignment(blocks)
            + self._boundary(blocks)
            + self._leader(blocks)
            + self._rendezvous(blocks)
        )
        steer = self._yield(blocks, steer)
        if self.gains.chain:
            steer = self._behind_leader(blocks, steer)
        return self._to_action(self._slide(blocks, steer) + separation + self._obstacles(blocks), self._caution(blocks))

    def _neighbours(self, blocks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Filled-slot mask (M, K), and relative positions (M, K, dims) m and velocities m/s, zero in
        empty slots whatever they hold."""
        spec = self.obs_spec
        filled = blocks["neighbour_mask"] > 0.5
        position = np.where(filled[..., None], blocks["neighbour_position"] * spec.sense_m, 0.0)
        velocity = np.where(filled[..., None], blocks["neighbour_velocity"] * spec.max_speed_m_s, 0.0)
        return filled, position, velocity

    def _pairs(self, blocks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(cohesion, separation) velocities: the pair term's attraction and repulsion parts."""
        gains = self.gains
        filled, offset, _ = self._neighbours(blocks)
        distance = np.linalg.norm(offset, axis=-1)
        unit = offset / np.where(distance > 1e-9, distance, np.inf)[..., None]
        span = self.desired_spacing_m - self.too_close_m
        clearance = np.maximum(distance - self.too_close_m, _FLOOR_FRACTION * span)
        repulsion = np.where(
            distance < self.desired_spacing_m, gains.separation_gain_m_s * (span / clearance - 1.0), 0.0
        )
        count = np.maximum(filled.sum(axis=-1, keepdims=True), 1)
        attraction = gains.cohesion_gain_per_s * np.maximum(distance - self.desired_spacing_m, 0.0) / count
        cohesion = np.einsum("mk,mkd->md", np.where(filled, attraction, 0.0), unit)
        separation = np.einsum("mk,mkd->md", np.where(filled, -repulsion, 0.0), unit)
        return cohesion, separation

    def _alignment(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        filled, _, relative = self._neighbours(blocks)
        count = filled.sum(axis=-1)
        own = blocks["own_velocity"] * self.obs_spec.max_speed_m_s
        mean_neighbour = own + relative.sum(axis=1) / np.maximum(count, 1)[:, None]
        return np.where((count > 0)[:, None], self.gains.alignment_gain * mean_neighbour, 0.0)

    def _obstacles(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        gains = self.gains
        ranges = blocks["rays"] * self.obs_spec.ray_range_m
        margin = gains.obstacle_margin_m
        close = ranges < margin
        strength = np.where(
            close, gains.obstacle_gain_m_s * (margin / np.maximum(ranges, _FLOOR_FRACTION * margin) - 1.0), 0.0
        )
        count = np.maximum(close.sum(axis=-1, keepdims=True), 1)
        push = -(strength / count) @ self._ray_directions
        return self._planar(push)

    def _yield(self, blocks: dict[str, np.ndarray], velocity: np.ndarray) -> np.ndarray:
        """velocity slowed for a neighbour ahead (within 45 degrees of its direction, closer than yield_m)."""
        yield_m = self.gains.yield_m
        if yield_m <= self.too_close_m:
            return velocity
        filled, offset, _ = self._neighbours(blocks)
        speed = np.linalg.norm(velocity[:, :2], axis=1, keepdims=True)
        direction = velocity[:, :2] / np.maximum(speed, 1e-9)
        along = np.einsum("mkd,md->mk", offset[..., :2], direction)
        lateral = np.linalg.norm(offset[..., :2] - along[..., None] * direction[:, None, :], axis=-1)
        distance = np.linalg.norm(offset, axis=-1)
        ahead = (along > 0) & (lateral < along)
        if self.gains.chain:
            ahead |= self._closer_to_leader(blocks) & (along > 0)
        ahead &= filled & (distance < yield_m)
        room = np.clip((distance - self.too_close_m) / (yield_m - self.too_close_m), 0.0, 1.0)
        factor = np.where(ahead, room, 1.0).min(axis=1, initial=1.0)
        return velocity * factor[:, None]

    def _behind_leader(self, blocks: dict[str, np.ndarray], velocity: np.ndarray) -> np.ndarray:
        """velocity less its component along the leader's course (leader to waypoint) as a follower comes
        level with the leader: all of it level or ahead, none a desired spacing behind; only near
        obstacles (fully with a ray inside the obstacle margin, not at all beyond twice it), where a
        follower that overtook the leader at a gap would enter first and hold the leader up in it. In the
        open, holding back followers level with the leader would leave them in its way at its turns."""
        sense_m = self.obs_spec.sense_m
        to_leader = blocks["leader_vector"] * sense_m
        course = blocks["waypoint_vector"] * sense_m - to_leader
        length = np.linalg.norm(course[:, :2], axis=-1, keepdims=True)
        heading = course[:, :2] / np.maximum(length, 1e-9)
        follows = (blocks["leader_known"] > 0.5) & (blocks["role"][..., 0] > 0.5)
        along = -np.einsum("md,md->m", to_leader[:, :2], heading)  # < 0: behind the leader
        held = np.clip(1.0 + along / self.desired_spacing_m, 0.0, 1.0)
        held *= np.clip(length[:, 0] / self.gains.waypoint_fade_m, 0.0, 1.0) * follows
        if self.obs_spec.rays:  # only near obstacles (fully within the margin, not at all at twice it)
            nearest = (blocks["rays"] * self.obs_spec.ray_range_m).min(axis=-1)
            held *= np.clip(2.0 - nearest / self.gains.obstacle_margin_m, 0.0, 1.0)
        forward = np.maximum(np.einsum("md,md->m", velocity[:, :2], heading), 0.0)
        horizontal = velocity[:, :2] - (held * forward)[:, None] * heading
        return np.concatenate([horizontal, velocity[:, 2:]], axis=1)

    def _slide(self, blocks: dict[str, np.ndarray], velocity: np.ndarray) -> np.ndarray:
        """velocity less its components towards close rays, each weighted by the ray's closeness."""
        margin = self.gains.obstacle_margin_m
        ranges = blocks["rays"] * self.obs_spec.ray_range_m
        closeness = self.gains.obstacle_slide * np.clip(1.0 - ranges / margin, 0.0, 1.0)  # (M, R)
        into = np.maximum(velocity[:, :2] @ self._ray_directions.T, 0.0)  # (M, R)
        horizontal = velocity[:, :2] - (closeness * into) @ self._ray_directions
        return np.concatenate([horizontal, velocity[:, 2:]], axis=1)

    def _boundary(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        gains = self.gains
        margin = gains.boundary_margin_m
        distance = blocks["boundary"] * self.obs_spec.sense_m  # east, west, north, south sides
        strength = np.where(
            distance < margin,
            gains.boundary_gain_m_s * (margin / np.maximum(distance, _FLOOR_FRACTION * margin) - 1.0),
            0.0,
        )
        east, west, north, south = np.moveaxis(strength, -1, 0)
        push_x, push_y = west - east, south - north  # world axes: away from the nearer sides
        return self._planar(_world_to_heading(blocks, np.stack([push_x, push_y], axis=-1)))

    def _closer_to_leader(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        """(M, K): filled slots whose neighbour is closer to the leader than the drone (by a tenth of the
        desired spacing, so that two drones level with each other do not both yield); False for drones
        that follow no leader."""
        filled, offset, _ = self._neighbours(blocks)
        to_leader = blocks["leader_vector"] * self.obs_spec.sense_m
        follows = (blocks["leader_known"] > 0.5) & (blocks["role"][..., 0] > 0.5)
        own = np.linalg.norm(to_leader, axis=-1)
        theirs = np.linalg.norm(to_leader[:, None, :] - offset, axis=-1)
        return filled & follows[:, None] & (theirs < own[:, None] - 0.1 * self.desired_spacing_m)

    def _leader(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        gains = self.gains
        sense_m = self.obs_spec.sense_m
        to_leader = blocks["leader_vector"] * sense_m  # both saturate at the sensing radius
        to_waypoint = blocks["waypoint_vector"] * sense_m
        follows = (blocks["leader_known"] > 0.5) & (blocks["role"][..., 0] > 0.5)
        target, standoff = to_leader, np.full((len(to_leader), 1), gains.leader_standoff_m)
        if gains.chain:
            _, offset, _ = self._neighbours(blocks)
            ahead = self._closer_to_leader(blocks)
            gap = np.where(ahead, np.linalg.norm(offset, axis=-1), np.inf)
            nearest = gap.argmin(axis=1)
            has = np.isfinite(gap.min(axis=1, initial=np.inf))[:, None]
            target = np.where(has, offset[np.arange(len(offset)), nearest], to_leader)
            standoff = np.where(has, self.desired_spacing_m, standoff)
        distance = np.linalg.norm(target, axis=-1, keepdims=True)
        pull = gains.leader_gain_per_s * np.maximum(distance - standoff, 0.0)
        pull_velocity = pull * target / np.where(distance > 1e-9, distance, np.inf)
        # Feed-forward along the leader's own course (leader to its waypoint), the same for every follower,
        # so followers fly parallel to the leader instead of converging on its waypoint.
        course = to_waypoint - to_leader
        course_length = np.linalg.norm(course, axis=-1, keepdims=True)
        feed_forward = gains.waypoint_gain_m_s * course / np.maximum(course_length, gains.waypoint_fade_m)
        return np.where(follows[:, None], pull_velocity + feed_forward, 0.0)

    def _rendezvous(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        """Towards the geofence centre, half the east-west and north-south distance differences (world),
        for drones that follow no leader."""
        east, west, north, south = np.moveaxis(blocks["boundary"] * self.obs_spec.sense_m, -1, 0)
        world = 0.5 * np.stack([east - west, north - south], axis=-1) * self.gains.rendezvous_gain_per_s
        heading_frame = _world_to_heading(blocks, world)
        leaderless = blocks["leader_known"] < 0.5
        if self.gains.rendezvous_corner_m > 0.0:
            return self._planar(np.where(leaderless[:, None], self._corner(blocks), 0.0))
        alone = (blocks["neighbour_mask"] < 0.5).all(axis=-1)
        search = self.gains.search_speed_m_s > 0.0
        toward = np.where(np.logical_and(search, alone)[:, None], self._search(blocks), heading_frame)
        return self._planar(np.where(leaderless[:, None], toward, 0.0))

    def _corner(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        """(M, 2) heading-frame velocity that brings the centroid of the drone and the neighbours it senses
        to the point `rendezvous_corner_m` inside the north-east corner, at the search speed, slowing
        within the waypoint fade of it. Steering the centroid, not each drone, moves a group as a whole
        instead of squeezing it onto the point against the separation term."""
        gains = self.gains
        east, _, north, _ = np.moveaxis(blocks["boundary"] * self.obs_spec.sense_m, -1, 0)
        to_point = _world_to_heading(blocks, np.stack([east, north], axis=-1) - gains.rendezvous_corner_m)
        filled, offset, _ = self._neighbours(blocks)
        centroid = offset[..., :2].sum(axis=1) / (1.0 + filled.sum(axis=-1, keepdims=True))
        error = to_point - centroid
        length = np.linalg.norm(error, axis=-1, keepdims=True)
        alone = ~filled.any(axis=-1, keepdims=True)
        grouped = np.minimum(gains.rendezvous_gain_per_s * length, gains.search_speed_m_s)
        speed = np.where(alone, gains.search_speed_m_s, grouped)
        return speed * error / np.maximum(length, np.where(alone, gains.waypoint_fade_m, 1e-9))

    def _search(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        """(M, 2) heading-frame velocity of a drone that senses nobody: east out of the middle (where every
        side reads saturated), then counter-clockwise on the ring `search_ring_m` inside the nearest side."""
        gains = self.gains
        sides = blocks["boundary"] * self.obs_spec.sense_m  # east, west, north, south
        nearest = sides.argmin(axis=-1)
        outward = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])[nearest]  # towards that side
        tangent = np.stack([-outward[:, 1], outward[:, 0]], axis=-1)  # counter-clockwise about the centre
        error = sides.min(axis=-1, keepdims=True) - gains.search_ring_m  # > 0: too far in
        radial = np.clip(error / gains.search_ring_m, -1.0, 1.0) * outward
        direction = tangent + radial
        world = gains.search_speed_m_s * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
        middle = (sides >= 0.999 * self.obs_spec.sense_m).all(axis=-1)
        world = np.where(middle[:, None], [gains.search_speed_m_s, 0.0], world)
        return _world_to_heading(blocks, world)

    def _planar(self, horizontal: np.ndarray) -> np.ndarray:
        """(M, 2) horizontal vector as (M, dims): zero altitude component when dims is 3."""
        if self.obs_spec.dims == 2:
            return horizontal
        return np.concatenate([horizontal, np.zeros_like(horizontal[:, :1])], axis=1)

    def _caution(self, blocks: dict[str, np.ndarray]) -> np.ndarray:
        """(M, 1) share of the speed limit allowed: with `chain`, falling with the nearest ray inside the
        obstacle margin to `cautious_share` at contact (slow near walls, where crowding turns into crashes)."""
        share = self.gains.cautious_share
        if not self.gains.chain or share >= 1.0 or self.obs_spec.rays == 0:
            return np.ones((len(blocks["rays"]), 1))
        nearest = (blocks["rays"] * self.obs_spec.ray_range_m).min(axis=-1, keepdims=True)
        return share + (1.0 - share) * np.clip(nearest / self.gains.obstacle_margin_m, 0.0, 1.0)

    def _to_action(self, velocity: np.ndarray, caution: np.ndarray) -> np.ndarray:
        spec = self.action_spec
        limit = min(self.gains.speed_limit_m_s, spec.max_speed_xy_m_s) * caution
        speed = np.linalg.norm(velocity[:, :2], axis=1, keepdims=True)
        horizontal = velocity[:, :2] * np.minimum(1.0, limit / np.maximum(speed, 1e-12))
        action = horizontal / spec.max_speed_xy_m_s
        if spec.dims == 3:
            action = np.concatenate([action, velocity[:, 2:3] / spec.max_speed_z_m_s], axis=1)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def _world_to_heading(blocks: dict[str, np.ndarray], world: np.ndarray) -> np.ndarray:
    """(M, 2) horizontal world (ENU) vectors turned into each drone's heading frame."""
    cos_yaw, sin_yaw = np.moveaxis(blocks["heading"], -1, 0)
    return np.stack(
        [cos_yaw * world[:, 0] + sin_yaw * world[:, 1], -sin_yaw * world[:, 0] + cos_yaw * world[:, 1]], axis=-1
    )


# The baseline's gain sets by name (`sim-bullet eval --policy NAME`, the imitation teacher `pretrain.teacher`):
# the flocking baseline every results table carries, and the chain the imitation teacher flies, which also
# slows down near walls, pushes away from them harder and yields earlier. On 64 narrow_alley episodes
# (seeds from 1000003) the chain passed 0.95 of the drones with no crash; the chain with the baseline's
# other gains passed 0.65 and crashed 18 % of the followers; the baseline passes 0.39. Without a leader the
# chain meets at the north-east corner: formation success on 100 episodes 0.98 / 1.00 / 0.96 with 3 / 6 / 12
# drones, against 0.93 / 0.94 / 1.00 with the baseline's centre and ring search.
FLOCKING_VARIANTS = {
    "baseline": FlockingGains(),
    "chain": FlockingGains(chain=True, cautious_share=0.3, obstacle_gain_m_s=0.8, yield_m=0.7, rendezvous_corner_m=1.5),
}
