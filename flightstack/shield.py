"""The wall shield: a follower's velocity command never drives it into what its range rays see close by.

A policy steers by its rays, but it was trained to trade a small chance of touching a wall against the
swarm's other rewards, and a drone squeezed against a corner by its neighbours may still drift into it. The
shield is the last step before the setpoint, in the simulator as on the vehicle. For each horizontal ray,
the velocity commanded along it may be at most `GAIN_PER_S` times the ray's range beyond `STOP_M`: a drone
can still close in on a wall, but only as fast as it can stop before the margin, and inside the margin the
limit turns negative and moves it away. The gain is what stops a vehicle that follows a new velocity with
a lag of about a quarter of a second (the simulated Crazyflie's, a PX4 velocity loop's) without overshoot:
a closed loop of gain g around a lag tau is critically damped at g = 1 / (4 tau). Motion along the wall or
away from it passes untouched, and so does anything slower than the limit: a drone in the middle of the
demo's alley (0.25 m to either wall) may drift sideways at up to 0.13 m/s before the shield takes anything
off, so the policy flies as it was trained wherever a collision is not close. The drone's radius is
0.065 m.

The rays see whatever is there, neighbouring drones included (as a real range sensor does), so the shield
also slows a drone closing in fast on a neighbour; the swarm closes up a little more slowly for it. The
leader's waypoint guidance has its own wall push and is not shielded.
"""

from __future__ import annotations

import numpy as np

STOP_M = 0.12
"""Inside this range of a ray no velocity towards it gets through, and the drone is moved away."""
GAIN_PER_S = 1.0
"""The speed allowed towards a ray per metre of its range beyond STOP_M (1 / s)."""


def shield_velocity(
    velocity_m_s: np.ndarray,
    ranges_m: np.ndarray,
    directions: np.ndarray,
    stop_m: float = STOP_M,
    gain_per_s: float = GAIN_PER_S,
) -> np.ndarray:
    """(D, 3) world velocities with their horizontal speed towards each ray held to
    `gain_per_s * (range - stop_m)` (module docstring).

    ranges_m: (D, R) horizontal ray readings (inf or NaN: nothing seen); directions: (D, R, 3) the rays'
    world directions (their z is ignored). The rays are applied one after the other, so two rays on the
    same wall do not take the same part out twice.
    """
    if not (stop_m >= 0.0 and gain_per_s > 0.0):
        raise ValueError(f"the shield needs stop_m >= 0 and gain_per_s > 0, got {stop_m} and {gain_per_s}")
    out = np.array(velocity_m_s, dtype=float, copy=True)
    ranges = np.asarray(ranges_m, dtype=float)
    ranges = np.where(np.isnan(ranges), np.inf, ranges)
    if out.ndim != 2 or ranges.ndim != 2 or len(out) != len(ranges):
        raise ValueError(f"velocity (D, 3) and ranges (D, R) expected, got {out.shape} and {ranges.shape}")
    limit = gain_per_s * (ranges - stop_m)  # (D, R) the most speed allowed towards each ray
    speed = np.linalg.norm(out[:, :2], axis=1)
    binding = limit < speed[:, None]  # only these rays can change anything
    if not binding.any():
        return out
    flat = np.asarray(directions, dtype=float)[..., :2]
    unit = flat / np.maximum(np.linalg.norm(flat, axis=-1, keepdims=True), 1e-9)
    for ray in np.flatnonzero(binding.any(axis=0)).tolist():
        towards = (out[:, :2] * unit[:, ray]).sum(axis=1)
        excess = np.where(binding[:, ray], np.maximum(towards - limit[:, ray], 0.0), 0.0)
        out[:, :2] -= excess[:, None] * unit[:, ray]
    return out


__all__ = ["GAIN_PER_S", "STOP_M", "shield_velocity"]
