"""The reward table's per-step rewards, batched over G training areas of N drones (docs/reward-design.md).

Zone terms (as the Unity project's `Drone_Agent.OnActionReceived` counts them): each drone checks its own swarm
members (not every drone it senses) once per step, and each of the four zone flags pays its reward once if
any member lies in that zone (`flightstack.zones`). Swarmation pays once per addition to the drone's set
(`flightstack.swarm`), with the rebound reward in one of two forms:

- "report" (default, the research report's R_rebound = sum_i w_i R_swarm, w_i = 1): when drone i adds a drone,
  every other alive member of i's set (after the addition) receives rebound_factor * R_swarm, and i
  receives R_swarm.
- "code" (the Unity code): the joiner itself receives R_swarm + R_swarm * rebound_factor * (size - 1),
  size being its set size after the addition; nobody else receives anything.

Leader group (`leader_group`, off by default): the design's GoodRegionReward is "a reward for staying within
an optimal region around the leader", but its zone terms, as the Unity code computes them, pay for
any member nearby, so a group that leaves the leader behind is paid as well as one that follows it. With
a value v > 0 every follower in the leader's connected group (alive drones linked within the sensing
radius, true distances) receives v per step; no leader (before a takeover) pays nothing.

A collision pays its penalty once, on the step it happens, together with that step's other terms. The Unity
scene has no floor; a crash into the ground here counts like a boundary collision.

The Unity code's extra shaping (`Drone_Agent.AddNetReward`, not part of the research report) is off by default;
each term has its own switch. As in that code, the alive bonus, drone proximity, sensed-count change and obstacle
proximity terms are divided by (sensed drones + ray count) when that is positive; the lost penalty is
added after that division, undivided.
"""

from __future__ import annotations

import numpy as np

from flightstack.leadership import connected_components
from flightstack.reward_table import SHAPING_FIELDS, RewardTable
from flightstack.swarm import JoinEvents, SwarmMembership
from flightstack.zones import Zone, ZoneRadii, classify

from .world import BOUNDARY, DRONE, GROUND, OBSTACLE

# The Unity code's extra shaping constants (ananya183/Multi-Drone-RL, Assets/Scripts/Drone_Agent.cs, AddNetReward
# and the functions it calls).
ALIVE_BONUS = 0.1  # AddSurvivalReward: every step alive
LOST_PENALTY = -1.0  # AddLostReward: no drone sensed
SENSED_RISE_BONUS = 20.0  # current sensed count > previous
SENSED_SHORTFALL_PENALTY = -0.1  # per drone the current sensed count is below the largest so far
SWARM_SHORTFALL_PENALTY = -5.0  # own swarm set smaller than the largest sensed count so far
DRONE_PROXIMITY_BONUS = 1.0  # AddDroneProximityReward: per sensed drone closer than r_out
# AddObstacleProximityReward: per ray with range d < r_out, (1 / ratio) * (d / r_sense - ratio) with
# ratio = r_out / r_sense, i.e. linear from 0 at r_out to -1 at d = 0.

_COLLISION_COMPONENTS = {
    DRONE: "intra_swarm_collision",
    OBSTACLE: "obstacle_collision",
    BOUNDARY: "boundary_collision",
    GROUND: "ground_collision",
}
_ZONE_COMPONENTS = {
    Zone.GOOD: "good_region",
    Zone.SENSED: "sensing_zone",
    Zone.BAD: "bad_region",
    Zone.TOO_CLOSE: "too_close",
}
_NORMALISED_SHAPING = ("alive_bonus", "sensed_count_change", "obstacle_proximity", "drone_proximity")
REWARD_COMPONENTS = (
    "swarmation",
    "rebound",
    "good_region",
    "sensing_zone",
    "leader_group",
    "bad_region",
    "too_close",
    "intra_swarm_collision",
    "obstacle_collision",
    "boundary_collision",
    "ground_collision",
    *SHAPING_FIELDS,
    "total",
)


def compute_rewards(
    table: RewardTable,
    radii: ZoneRadii,
    *,
    distance_m: np.ndarray,
    alive: np.ndarray,
    membership: SwarmMembership,
    events: JoinEvents,
    collision: np.ndarray,
    sensed_prev: np.ndarray,
    sensed_now: np.ndarray,
    sensed_largest: np.ndarray,
    rays_m: np.ndarray,
    ray_range_m: float,
    leader: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Every reward component of one step, each (G, N) float64, keyed as REWARD_COMPONENTS.

    distance_m: (G, N, N) true distances between drones (diagonal ignored).
    alive: (G, N) alive at the start of the step; the others get all zeros.
    membership, events: the swarm sets after this step's `update`, and what that update did.
    collision: (G, N) this step's collision code (sim_bullet.world NONE .. DRONE).
    sensed_prev, sensed_now, sensed_largest: (G, N) drones sensed last step, this step, largest so far.
    rays_m: (G, N, R) obstacle ray ranges; a reading >= ray_range_m or not finite is no hit.
    leader: (G,) the leader's index in each area, -1 for none (only the leader_group term reads it).
    """
    alive = np.asarray(alive, dtype=bool)
    g, n = alive.shape
    distance_m = np.asarray(distance_m, dtype=float)
    rays_m = np.asarray(rays_m, dtype=float)
    if distance_m.shape != (g, n, n) or rays_m.shape[:2] != (g, n) or rays_m.ndim != 3:
        raise ValueError(
            f"distance_m must be {(g, n, n)} and rays_m {(g, n)} + (rays,), got {distance_m.shape} and {rays_m.shape}"
        )
    others = alive[:, None, :] & ~np.eye(n, dtype=bool)
    fellows = membership.member & others
    out = {name: np.zeros((g, n)) for name in REWARD_COMPONENTS}

    joined = np.asarray(events.joined, dtype=bool)
    out["swarmation"] = joined * table.swarmation
    if table.rebound_form == "report":
        out["rebound"] = (joined[:, :, None] & fellows).sum(axis=1) * (table.rebound_factor * table.swarmation)
    else:
        out["rebound"] = joined * (table.swarmation * table.rebound_factor * fellows.sum(axis=2))

    zone = classify(distance_m, radii)
    for code, name in _ZONE_COMPONENTS.items():
        out[name] = (fellows & (zone == code)).any(axis=2) * getattr(table, name)

    if table.leader_group and leader is not None:
        leader = np.asarray(leader)
        linked = others & alive[:, :, None] & (distance_m <= radii.sense_m)
        labels = connected_components(linked, alive)
        rows = np.flatnonzero(leader >= 0)
        group = np.zeros((g, n), dtype=bool)
        group[rows] = labels[rows] == labels[rows, leader[rows]][:, None]
        group[rows, leader[rows]] = False
        out["leader_group"] = (group & alive) * table.leader_group

    collision = np.asarray(collision)
    for code, name in _COLLISION_COMPONENTS.items():
        out[name] = (collision == code) * getattr(table, name)

    sensed_prev, sensed_now, sensed_largest = (np.asarray(a) for a in (sensed_prev, sensed_now, sensed_largest))
    if table.alive_bonus:
        out["alive_bonus"] = np.full((g, n), ALIVE_BONUS)
    if table.lost_penalty:
        out["lost_penalty"] = (sensed_now == 0) * LOST_PENALTY
    if table.sensed_count_change:
        out["sensed_count_change"] = (
            (sensed_now > sensed_prev) * SENSED_RISE_BONUS
            + np.where(sensed_now < sensed_largest, sensed_largest - sensed_now, 0) * SENSED_SHORTFALL_PENALTY
            + (membership.sizes() < sensed_largest) * SWARM_SHORTFALL_PENALTY
        )
    if table.obstacle_proximity:
        ratio = radii.good_outer_m / radii.sense_m
        with np.errstate(invalid="ignore"):
            near = np.isfinite(rays_m) & (rays_m < ray_range_m) & (rays_m < radii.good_outer_m)
        out["obstacle_proximity"] = np.where(near, (1 / ratio) * (rays_m / radii.sense_m - ratio), 0.0).sum(axis=2)
    if table.drone_proximity:
        with np.errstate(invalid="ignore"):
            close = others & (distance_m < radii.good_outer_m)
        out["drone_proximity"] = close.sum(axis=2) * DRONE_PROXIMITY_BONUS
    divisor = sensed_now + rays_m.shape[2]
    for name in _NORMALISED_SHAPING:
        out[name] = np.where(divisor > 0, out[name] / np.maximum(divisor, 1), out[name])

    parts = REWARD_COMPONENTS[:-1]
    for name in parts:
        out[name] = np.where(alive, out[name], 0.0).astype(np.float64)
    out["total"] = np.sum([out[name] for name in parts], axis=0)
    return out
