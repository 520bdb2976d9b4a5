"""Ray geometry around PyBullet's `rayTestBatch`, compiled: endpoints of every drone's rays, and exact hits
on the other drones' collision spheres (the drones are not in the ray scene, see world.World)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .dynamics import quat_to_matrix


@njit(cache=True)
def ray_batch(pos, quat, live, dirs_body, ray_range_m, down_range_m, with_rays, with_down):
    """End points of the horizontal rays (body frame `dirs_body`) and of the down ray of each live drone;
    every ray starts at its drone's centre.

    Returns (end (M, 3), world directions of the horizontal rays (D, R, 3), zero for the dead).
    Rows: live drone 0's R rays, live drone 1's, ..., then one down ray per live drone.
    """
    count = pos.shape[0]
    rays = dirs_body.shape[0] if with_rays else 0
    n_live = live.shape[0]
    total = n_live * rays + (n_live if with_down else 0)
    end = np.empty((total, 3))
    world = np.zeros((count, dirs_body.shape[0], 3))
    rot = np.empty((3, 3))
    for k in range(n_live):
        d = live[k]
        quat_to_matrix(quat[d], rot)
        for r in range(rays):
            row = k * rays + r
            for a in range(3):
                w = rot[a, 0] * dirs_body[r, 0] + rot[a, 1] * dirs_body[r, 1] + rot[a, 2] * dirs_body[r, 2]
                world[d, r, a] = w
                end[row, a] = pos[d, a] + w * ray_range_m
        if with_down:
            row = n_live * rays + k
            for a in range(3):
                end[row, a] = pos[d, a] - rot[a, 2] * down_range_m
    return end, world


@njit(cache=True)
def add_drone_hits(pos, active, dirs_world, group_size, radius_m, ranges, hit, drone_code):
    """Shorten each ray that meets another active drone of its group before what it hit so far.

    ranges, hit (D, R) are updated in place; a sphere that contains the ray's origin is not seen.
    """
    count, rays = ranges.shape
    r2 = radius_m * radius_m
    for i in range(count):
        if not active[i]:
            continue
        first = (i // group_size) * group_size
        for j in range(first, first + group_size):
            if j == i or not active[j]:
                continue
            rx, ry, rz = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1], pos[j, 2] - pos[i, 2]
            dist2 = rx * rx + ry * ry + rz * rz
            if dist2 <= r2:
                continue
            for r in range(rays):
                along = rx * dirs_world[i, r, 0] + ry * dirs_world[i, r, 1] + rz * dirs_world[i, r, 2]
                if along <= 0.0:
                    continue
                half_chord2 = r2 - (dist2 - along * along)
                if half_chord2 < 0.0:
                    continue
                entry = along - math.sqrt(half_chord2)
                if entry < ranges[i, r]:
                    ranges[i, r] = entry
                    hit[i, r] = drone_code
