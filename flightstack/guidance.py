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


class WaypointGuidance:
    """Velocity commands that walk each drone through a list of waypoints (per drone: (D, W, 3))."""

    def __init__(self, waypoints_m: np.ndarray, config: GuidanceConfig = GuidanceConfig()) -> None:
        waypoints_m = np.asarray(waypoints_m, dtype=float)
        if waypoints_m.ndim != 3 or waypoints_m.shape[2] != 3 or waypoints_m.shape[1] == 0:
            raise ValueError(f"waypoints must have shape (drones, waypoints >= 1, 3), got {waypoints_m.shape}")
        self.waypoints_m = waypoints_m
        self.config = config
        self.index = np.zeros(len(waypoints_m), dtype=int)

    @property
    def finished(self) -> np.ndarray:
        """(D,) the last waypoint was reached."""
        return self.index >= self.waypoints_m.shape[1]

    def targets(self) -> np.ndarray:
        last = self.waypoints_m.shape[1] - 1
        rows = np.arange(len(self.index))
        return self.waypoints_m[rows, np.minimum(self.index, last)]

    def command(
        self,
        pos_m: np.ndarray,
        neighbours_m: np.ndarray,
        ray_ranges_m: np.ndarray | None = None,
        ray_dirs_world: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal velocity (D, 3) with z = 0 and an altitude setpoint (D,) for every drone.

        neighbours_m: (D, K, 3) positions of the other drones each drone knows of (NaN rows for none).
        ray_ranges_m / ray_dirs_world: (D, R) and (D, R, 3) horizontal range readings and their directions.
        """
        cfg = self.config
        last = self.waypoints_m.shape[1] - 1
        target = self.targets()
        offset = target[:, :2] - pos_m[:, :2]
        distance = np.linalg.norm(offset, axis=1)
        reached = (distance < cfg.accept_radius_m) & ~self.finished
        self.index += reached
        target = self.targets()
        offset = target[:, :2] - pos_m[:, :2]
        distance = np.linalg.norm(offset, axis=1)
        ramp = np.where(self.index >= last, np.clip(distance / cfg.slow_radius_m, 0.0, 1.0), 1.0)
        direction = offset / np.maximum(distance, 1e-9)[:, None]
        # Queue: slow down behind a drone that is ahead within the separation distance, stop at half of it.
        rel = neighbours_m[:, :, :2] - pos_m[:, None, :2]
        rel = np.nan_to_num(rel, nan=1e9)
        ahead = np.einsum("dkc,dc->dk", rel, direction)
        beside = np.linalg.norm(rel - ahead[:, :, None] * direction[:, None, :], axis=2)
        in_path = (ahead > 0.0) & (beside < 0.5 * cfg.separation_m)
        gap_ahead = np.where(in_path, np.linalg.norm(rel, axis=2), np.inf).min(axis=1)
        stop = 0.5 * cfg.separation_m
        queue = np.clip((gap_ahead - stop) / (cfg.separation_m - stop), 0.0, 1.0)
        velocity = direction * (cfg.speed_m_s * ramp * queue)[:, None]
        # Cross-track: once past the first waypoint, fly the segment from the previous one, not a beeline.
        rows = np.arange(len(self.index))
        previous = self.waypoints_m[rows, np.clip(self.index - 1, 0, last), :2]
        segment = target[:, :2] - previous
        length = np.linalg.norm(segment, axis=1)
        along = segment / np.maximum(length, 1e-9)[:, None]
        from_previous = pos_m[:, :2] - previous
        lateral = from_previous - (from_previous * along).sum(axis=1)[:, None] * along
        on_segment = (self.index > 0) & (length > 1e-6)
        velocity -= np.where(on_segment[:, None], cfg.cross_track_gain * lateral, 0.0)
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
