"""Episode metrics of the swarm environment, per training area, from ground truth.

Formation: at a tick the swarm is *in formation* when every alive drone has at least one alive neighbour in
its good region (r_in < d <= r_out, the zone boundaries of docs/reward-design.md) and the graph of alive
drones linked within the sensing radius is connected. An episode is a *formation success* when the swarm is in
formation on at least `FORMATION_HOLD` of the ticks of its last `formation_window_s` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flightstack.leadership import connected_components
from flightstack.zones import Zone, ZoneRadii, classify

from .world import BOUNDARY, DRONE, GROUND, OBSTACLE

FORMATION_HOLD = 0.9  # fraction of the final window's ticks that must be in formation
COLLISION_NAMES = {DRONE: "intra_swarm", OBSTACLE: "obstacle", BOUNDARY: "boundary", GROUND: "ground"}


def pairs_alive(alive: np.ndarray) -> np.ndarray:
    """(G, N, N): both drones alive and distinct."""
    n = alive.shape[1]
    return alive[:, :, None] & alive[:, None, :] & ~np.eye(n, dtype=bool)


def in_formation(distance_m: np.ndarray, alive: np.ndarray, radii: ZoneRadii) -> np.ndarray:
    """(G,) the formation condition for each group; distance_m (G, N, N), alive (G, N)."""
    both = pairs_alive(alive)
    zones = classify(distance_m, radii)
    has_good = np.any((zones == Zone.GOOD) & both, axis=2)
    linked = both & (distance_m <= radii.sense_m)
    labels = connected_components(linked, alive)
    first = np.where(alive, labels, np.iinfo(np.int64).max).min(axis=1, keepdims=True)
    connected = np.all(~alive | (labels == first), axis=1)
    enough = alive.sum(axis=1) >= 2
    return enough & connected & np.all(has_good | ~alive, axis=1)


@dataclass
class AreaEpisode:
    """Running statistics of one area's current episode."""

    initial_drones: int
    ticks: int = 0
    formation_ticks: list[bool] = field(default_factory=list)
    first_formation_s: float | None = None
    collisions: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COLLISION_NAMES.values(), 0))
    drones_lost: int = 0
    min_spacing_m: float = np.inf
    spacing_sum_m: float = 0.0
    spacing_count: int = 0
    follower_good_ticks: int = 0
    follower_ticks: int = 0
    passed_alley: np.ndarray | None = None
    leader_failed_s: float | None = None
    takeover_s: float | None = None
    waypoints_total: int = 0
    waypoints_reached: int = 0
    mission_done_s: float | None = None
    reward: dict[str, float] = field(default_factory=dict)


class EpisodeTracker:
    """Accumulates per-area statistics tick by tick and turns an area's episode into a metrics dict."""

    def __init__(
        self,
        groups: int,
        drones: int,
        radii: ZoneRadii,
        tick_s: float,
        window_s: float,
        alley_exit_x: np.ndarray | None,
    ) -> None:
        self.groups, self.drones = groups, drones
        self.radii = radii
        self.tick_s = tick_s
        self.window_ticks = max(1, round(window_s / tick_s))
        self.alley_exit_x = alley_exit_x  # (G,) world x beyond which a drone has passed the alley, or None
        self.areas = [AreaEpisode(drones) for _ in range(groups)]

    def start(self, group: int, waypoints_total: int) -> None:
        self.areas[group] = AreaEpisode(self.drones, waypoints_total=waypoints_total)
        if self.alley_exit_x is not None:
            self.areas[group].passed_alley = np.zeros(self.drones, dtype=bool)

    def update(
        self,
        *,
        pos_m: np.ndarray,
        alive: np.ndarray,
        distance_m: np.ndarray,
        collision: np.ndarray,
        crashed: np.ndarray,
        excused: np.ndarray,
        leader: np.ndarray,
        rewards: dict[str, np.ndarray],
        time_s: np.ndarray,
    ) -> None:
        """One tick of every area. Arrays are grouped: pos (G,N,3), alive (G,N) after the step, distance
        (G,N,N), collision/crashed (G,N) of this step, excused (G,N) drones whose loss is a scripted event
        (the failed leader) and not counted as lost, leader (G,), rewards {name: (G,N)}, time_s (G,)."""
        crashed = crashed & ~excused
        formed = in_formation(distance_m, alive, self.radii)
        zones = classify(distance_m, self.radii)
        both = pairs_alive(alive)
        good = np.any((zones == Zone.GOOD) & both, axis=2)
        followers = alive.copy()
        rows = np.flatnonzero(leader >= 0)
        followers[rows, leader[rows]] = False
        for g, area in enumerate(self.areas):
            area.ticks += 1
            area.formation_ticks.append(bool(formed[g]))
            if formed[g] and area.first_formation_s is None:
                area.first_formation_s = float(time_s[g])
            for code, name in COLLISION_NAMES.items():
                area.collisions[name] += int(np.count_nonzero(crashed[g] & (collision[g] == code)))
            area.drones_lost += int(crashed[g].sum())
            pair = both[g]
            if pair.any():
                spacing = distance_m[g][pair]
                area.min_spacing_m = min(area.min_spacing_m, float(spacing.min()))
                area.spacing_sum_m += float(spacing.sum())
                area.spacing_count += int(spacing.size)
            area.follower_ticks += int(followers[g].sum())
            area.follower_good_ticks += int((followers[g] & good[g]).sum())
            if area.passed_alley is not None:
                area.passed_alley |= alive[g] & (pos_m[g, :, 0] > self.alley_exit_x[g])
            for name, values in rewards.items():
                area.reward[name] = area.reward.get(name, 0.0) + float(values[g].sum())

    def finish(self, group: int) -> dict:
        """The metrics of the episode that just ended in `group`."""
        a = self.areas[group]
        window = a.formation_ticks[-self.window_ticks :]
        metrics = {
            "formation_success": bool(window and np.mean(window) >= FORMATION_HOLD),
            "formation_fraction_final_window": float(np.mean(window)) if window else 0.0,
            "time_to_formation_s": a.first_formation_s,
            "collisions": dict(a.collisions),
            "intra_swarm_collisions": a.collisions["intra_swarm"],
            "drones_lost": a.drones_lost,
            "drones_lost_fraction": a.drones_lost / a.initial_drones,
            "min_inter_drone_m": None if a.spacing_count == 0 else a.min_spacing_m,
            "mean_inter_drone_m": None if a.spacing_count == 0 else a.spacing_sum_m / a.spacing_count,
            "followers_in_good_region_fraction": (
                a.follower_good_ticks / a.follower_ticks if a.follower_ticks else None
            ),
            "waypoints_reached": a.waypoints_reached,
            "waypoints_total": a.waypoints_total,
            "mission_completed": (a.waypoints_reached == a.waypoints_total) if a.waypoints_total else None,
            "mission_time_s": a.mission_done_s,
            "leader_failed_s": a.leader_failed_s,
            "leader_takeover_s": a.takeover_s,
            "episode_s": a.ticks * self.tick_s,
            "reward": {name: value / a.initial_drones for name, value in a.reward.items()},
        }
        if a.passed_alley is not None:
            metrics["alley_passage_fraction"] = float(a.passed_alley.mean())
        return metrics
