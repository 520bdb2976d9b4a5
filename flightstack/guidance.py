"""Scripted waypoint guidance: the leader's pilot, and the stand-in for a policy before one ships.

Each drone flies towards its current waypoint, keeps away from drones closer than a separation distance
and from anything its horizontal range rays see closer than a wall margin, and moves on to the next
waypoint inside an acceptance radius. Batched over drones; the same code flies simulated and real drones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GuidanceConfig:
    speed_m_s: float = 0.5
    accept_radius_m: float = 0.2
    separation_m: float = 0.45
    separation_gain: float = 0.8  # m/s of push at zero distance
    wall_margin_m: float = 0.2
    wall_gain: float = 0.8  # m/s of push at zero range
    slow_radius_m: float = 0.5  # speed ramps down inside this distance of the final waypoint
    cross_track_gain: float = 1.5  # 1/s, pull back onto the line from the previous waypoint
    align_m: float = 0.15  # forward speed falls linearly to 10 % at this distance off the line


def route_progress(waypoints_m: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """(G, N) how far along its route (G, W, 3) each drone (G, N, 3) is: the arc length, in metres along the
    polyline through the waypoints and counted from the first one, of the route's point nearest to the
    drone (horizontally). Before the first waypoint it is negative: the first segment's line extends
    backwards (with a single waypoint, minus the distance to it). Drones queued along a segment are ordered
    by it, the head of the queue first, wherever they stand across the line.
    """
    waypoints_m = np.asarray(waypoints_m, dtype=float)[..., :2]
    pos = np.asarray(pos_m, dtype=float)[..., :2]
    if waypoints_m.shape[1] == 1:
        return -np.linalg.norm(pos - waypoints_m[:, :1], axis=-1)
    start, end = waypoints_m[:, :-1], waypoints_m[:, 1:]  # (G, S, 2)
    segment = end - start
    length = np.linalg.norm(segment, axis=-1)  # (G, S)
    arc_start = np.concatenate([np.zeros((len(length), 1)), np.cumsum(length, axis=1)[:, :-1]], axis=1)
    rel = pos[:, :, None, :] - start[:, None, :, :]  # (G, N, S, 2)
    t = np.einsum("gnsc,gsc->gns", rel, segment) / np.maximum(length**2, 1e-12)[:, None, :]
    low = np.zeros(t.shape)
    low[:, :, 0] = -np.inf  # the first segment's line reaches back before the route
    t = np.clip(t, low, 1.0)
    nearest = start[:, None] + t[..., None] * segment[:, None]
    miss = np.linalg.norm(pos[:, :, None, :] - nearest, axis=-1)
    best = miss.argmin(axis=2)[..., None]
    arc = arc_start[:, None, :] + t * length[:, None, :]
    return np.take_along_axis(arc, best, axis=2)[..., 0]


def resume_index(waypoints_m: np.ndarray, progress_m: np.ndarray, accept_radius_m: float) -> np.ndarray:
    """(G,) the next waypoint of a route (G, W, 3) for a drone `progress_m` (G,) along it (`route_progress`):
    the first one more than `accept_radius_m` ahead. A drone that takes over the lead resumes the route from
    where it stands, not from where the failed leader was, so it never cuts a corner the route goes round.
    """
    waypoints_m = np.asarray(waypoints_m, dtype=float)[..., :2]
    legs = np.linalg.norm(np.diff(waypoints_m, axis=1), axis=-1)
    at = np.concatenate([np.zeros((len(waypoints_m), 1)), np.cumsum(legs, axis=1)], axis=1)  # (G, W)
    return (at <= np.asarray(progress_m, dtype=float)[:, None] + accept_radius_m).sum(axis=1)


class WaypointGuidance:
    """Velocity commands that walk each drone through a list of waypoints (per drone: (D, W, 3))."""

    def __init__(
        self, waypoints_m: np.ndarray, config: GuidanceConfig = GuidanceConfig(), start_s: np.ndarray | None = None
    ) -> None:
        waypoints_m = np.asarray(waypoints_m, dtype=float)
        if waypoints_m.ndim != 3 or waypoints_m.shape[2] != 3 or waypoints_m.shape[1] == 0:
            raise ValueError(f"waypoints must have shape (drones, waypoints >= 1, 3), got {waypoints_m.shape}")
        self.waypoints_m = waypoints_m
        self.config = config
        self.index = np.zeros(len(waypoints_m), dtype=int)
        # When each drone sets off; before that it holds its position (staggered departures through a gate).
        self.start_s = np.zeros(len(waypoints_m)) if start_s is None else np.asarray(start_s, dtype=float)

    @property
    def finished(self) -> np.ndarray:
        """(D,) the last waypoint was reached."""
        return self.index >= self.waypoints_m.shape[1]

    def targets(self) -> np.ndarray:
        last = self.waypoints_m.shape[1] - 1
        rows = np.arange(len(self.index))
        return self.waypoints_m[rows, np.minimum(self.index, last)]

    def advance(self, pos_m: np.ndarray) -> None:
        """Move each drone (D, 3) within accept_radius_m of its waypoint (horizontally) on to the next one:
        `command`'s first step, alone for a drone that follows another's progress without flying it."""
        distance = np.linalg.norm(self.targets()[:, :2] - pos_m[:, :2], axis=1)
        self.index += (distance < self.config.accept_radius_m) & ~self.finished

    def resume(self, pos_m: np.ndarray, rows: np.ndarray) -> None:
        """Restart the route of the drones in the (D,) bool mask `rows` from their positions (D, 3): each one's
        next waypoint is the first ahead of it along the route (`resume_index`)."""
        rows = np.asarray(rows, dtype=bool)
        if rows.any():
            waypoints = self.waypoints_m[rows]
            progress = route_progress(waypoints, np.asarray(pos_m, dtype=float)[rows][:, None])[:, 0]
            self.index[rows] = resume_index(waypoints, progress, self.config.accept_radius_m)

    def command(
        self,
        pos_m: np.ndarray,
        neighbours_m: np.ndarray,
        ray_ranges_m: np.ndarray | None = None,
        ray_dirs_world: np.ndarray | None = None,
        time_s: float = np.inf,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal velocity (D, 3) with z = 0 and an altitude setpoint (D,) for every drone.

        neighbours_m: (D, K, 3) positions of the other drones each drone knows of (NaN rows for none).
        ray_ranges_m / ray_dirs_world: (D, R) and (D, R, 3) horizontal range readings and their directions.
        time_s: mission time, compared with each drone's start time (default: everyone has started).
        """
        cfg = self.config
        last = self.waypoints_m.shape[1] - 1
        self.advance(pos_m)
        target = self.targets()
        offset = target[:, :2] - pos_m[:, :2]
        distance = np.linalg.norm(offset, axis=1)
        # On a segment (past the first waypoint) fly along it, held on its line by a cross-track pull and
        # slowed while off the line, so a drone lines up with a gate before it goes through.
        rows = np.arange(len(self.index))
        previous = self.waypoints_m[rows, np.clip(self.index - 1, 0, last), :2]
        segment = target[:, :2] - previous
        length = np.linalg.norm(segment, axis=1)
        on_segment = (self.index > 0) & (length > 1e-6)
        along = segment / np.maximum(length, 1e-9)[:, None]
        from_previous = pos_m[:, :2] - previous
        lateral = from_previous - (from_previous * along).sum(axis=1)[:, None] * along
        remaining = (offset * along).sum(axis=1)
        beeline = offset / np.maximum(distance, 1e-9)[:, None]
        direction = np.where(on_segment[:, None], along * np.sign(remaining)[:, None], beeline)
        off_line = np.linalg.norm(lateral, axis=1)
        align = np.where(on_segment, np.clip(1.0 - off_line / cfg.align_m, 0.1, 1.0), 1.0)
        ramp = np.where(self.index >= last, np.clip(distance / cfg.slow_radius_m, 0.0, 1.0), 1.0)
        # Queue: slow down behind a drone in my path within the separation distance, stopped at half of it.
        rel = np.nan_to_num(neighbours_m[:, :, :2] - pos_m[:, None, :2], nan=1e9)
        ahead = np.einsum("dkc,dc->dk", rel, direction)
        beside = np.linalg.norm(rel - ahead[:, :, None] * direction[:, None, :], axis=2)
        in_path = (ahead > 0.0) & (beside < 0.5 * cfg.separation_m)
        gap_ahead = np.where(in_path, np.linalg.norm(rel, axis=2), np.inf).min(axis=1, initial=np.inf)
        stop = 0.5 * cfg.separation_m
        queue = np.clip((gap_ahead - stop) / (cfg.separation_m - stop), 0.0, 1.0)
        queue = np.where(self.index >= last, 1.0, queue)  # no queueing for one's own final slot
        started = time_s >= self.start_s
        velocity = direction * (cfg.speed_m_s * ramp * queue * align * started)[:, None]
        velocity -= np.where((on_segment & started)[:, None], cfg.cross_track_gain * lateral, 0.0)
        # Separation from neighbours: a push growing linearly as they come closer.
        away = pos_m[:, None, :2] - neighbours_m[:, :, :2]
        gap = np.linalg.norm(away, axis=2)
        known = np.isfinite(gap)
        push = np.where(known & (gap < cfg.separation_m), 1.0 - gap / cfg.separation_m, 0.0)
        unit = np.where(known[:, :, None], away / np.maximum(np.nan_to_num(gap), 1e-9)[:, :, None], 0.0)
        velocity += cfg.separation_gain * np.einsum("dk,dkc->dc", push, unit)
        if ray_ranges_m is not None and ray_dirs_world is not None:
            close = np.clip(1.0 - ray_ranges_m / cfg.wall_margin_m, 0.0, 1.0)
            velocity -= cfg.wall_gain * np.einsum("dr,drc->dc", close, ray_dirs_world[:, :, :2])
        out = np.zeros((len(pos_m), 3))
        out[:, :2] = velocity
        return out, target[:, 2].copy()
