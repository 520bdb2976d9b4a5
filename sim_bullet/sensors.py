"""Seeded sensor models, batched over drones, with their noise parameters from the vehicle profile.

All sensors are sampled at the policy rate, which is when a drone's onboard loop reads them:
- IMU: gyro and accelerometer, white noise of the profile's density at the IMU's own output rate plus a
  bias that random-walks; the accelerometer reads specific force in FLU (+g on z at rest);
- external pose (motion capture / Lighthouse): position and yaw with Gaussian noise, delivered with a
  latency (quantised to policy ticks), at the pose rate, each fix dropped with a probability;
- downward range and horizontal range rays: the PyBullet ray distance plus Gaussian noise, saturated at
  the maximum range, which is what an out-of-range time-of-flight sensor reports;
- inter-drone range (UWB-like), between drones of the same area, NaN beyond range.
Noise draws always cover every drone, alive or not, so an event in one area never shifts another area's
random stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.profile import VehicleProfile
from flightstack.scenario import Sensors as SensorSwitches


@dataclass
class PoseFix:
    pos_m: np.ndarray  # (D, 3) latest fix held by the drone
    yaw_rad: np.ndarray  # (D,)
    fresh: np.ndarray  # (D,) bool, a new fix arrived this tick
    age_s: np.ndarray  # (D,) age of the held fix: latency plus ticks since it arrived


class SensorSuite:
    def __init__(
        self,
        profile: VehicleProfile,
        switches: SensorSwitches,
        count: int,
        tick_s: float,
        rng: np.random.Generator,
    ) -> None:
        self.noise = profile.sensors
        self.switches = switches
        self.count = count
        self.tick_s = tick_s
        self.rng = rng
        scale = 1.0 if switches.noise else 0.0
        imu = self.noise.imu
        self.gyro_sigma = scale * imu.gyro_noise_density * np.sqrt(imu.rate_hz)
        self.accel_sigma = scale * imu.accel_noise_density * np.sqrt(imu.rate_hz)
        self.gyro_walk = scale * imu.gyro_bias_random_walk * np.sqrt(tick_s)
        self.accel_walk = scale * imu.accel_bias_random_walk * np.sqrt(tick_s)
        pose = self.noise.pose
        self.pose_sigma = scale * pose.sigma_position_m
        self.yaw_sigma = scale * pose.sigma_yaw_rad
        self.pose_dropout = scale * pose.dropout_probability
        # Latency in ticks, split into whole ticks and a fraction: the fix interpolates the true pose between
        # the two recorded ticks around "latency ago", so latencies shorter than a tick are honoured too.
        self.pose_latency_s = pose.latency_s
        self._latency_whole, self._latency_frac = divmod(pose.latency_s / tick_s, 1.0)
        self._latency_whole = int(self._latency_whole)
        self.pose_every = max(1, round(1.0 / (pose.rate_hz * tick_s)))
        self.range_sigma = scale * self.noise.range_down.sigma_m
        self.ray_sigma = scale * self.noise.rays.sigma_m
        self.uwb_sigma = scale * self.noise.uwb.sigma_m
        self.ray_count = switches.ray_count or self.noise.rays.count
        self.ray_max_range_m = min(switches.ray_max_range_m or self.noise.rays.max_range_m, self.noise.rays.max_range_m)
        angles = np.linspace(0.0, 2 * np.pi, self.ray_count, endpoint=False)
        self.ray_directions_body = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        self.gyro_bias = np.zeros((count, 3))
        self.accel_bias = np.zeros((count, 3))
        self._history_pos = np.zeros((self._latency_whole + 2, count, 3))
        self._history_yaw = np.zeros((self._latency_whole + 2, count))
        self._tick = 0
        self.fix = PoseFix(np.zeros((count, 3)), np.zeros(count), np.zeros(count, bool), np.zeros(count))

    def reset(self, drones: np.ndarray, pos: np.ndarray, yaw: np.ndarray, rng: np.random.Generator) -> None:
        """New episode for these drones: fresh biases drawn from `rng` (their area's own stream, so that
        the shared noise stream is not shifted), pose history filled with the spawn pose."""
        n = len(drones)
        self.gyro_bias[drones] = rng.normal(0.0, 1.0, (n, 3)) * self.gyro_walk
        self.accel_bias[drones] = rng.normal(0.0, 1.0, (n, 3)) * self.accel_walk
        self._history_pos[:, drones] = pos[drones]
        self._history_yaw[:, drones] = yaw[drones]
        self.fix.pos_m[drones] = pos[drones]
        self.fix.yaw_rad[drones] = yaw[drones]
        self.fix.age_s[drones] = 0.0

    def imu(self, omega_body: np.ndarray, specific_force_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.gyro_bias += self.rng.normal(0.0, 1.0, (self.count, 3)) * self.gyro_walk
        self.accel_bias += self.rng.normal(0.0, 1.0, (self.count, 3)) * self.accel_walk
        gyro = omega_body + self.gyro_bias + self.rng.normal(0.0, 1.0, (self.count, 3)) * self.gyro_sigma
        accel = specific_force_body + self.accel_bias + self.rng.normal(0.0, 1.0, (self.count, 3)) * self.accel_sigma
        return gyro, accel

    def pose(self, pos: np.ndarray, yaw: np.ndarray) -> PoseFix:
        """Advance one tick: store the true pose, deliver the delayed, noisy, possibly dropped fix."""
        slot = self._tick % len(self._history_pos)
        self._history_pos[slot] = pos
        self._history_yaw[slot] = yaw
        newer = (self._tick - self._latency_whole) % len(self._history_pos)
        older = (newer - 1) % len(self._history_pos)
        f = self._latency_frac
        delayed_pos = (1.0 - f) * self._history_pos[newer] + f * self._history_pos[older]
        yaw_step = np.angle(np.exp(1j * (self._history_yaw[older] - self._history_yaw[newer])))
        delayed_yaw = self._history_yaw[newer] + f * yaw_step
        noise_pos = self.rng.normal(0.0, 1.0, (self.count, 3)) * self.pose_sigma
        noise_yaw = self.rng.normal(0.0, 1.0, self.count) * self.yaw_sigma
        kept = self.rng.random(self.count) >= self.pose_dropout
        due = self._tick % self.pose_every == 0
        fresh = kept & due
        self.fix.pos_m = np.where(fresh[:, None], delayed_pos + noise_pos, self.fix.pos_m)
        measured_yaw = np.angle(np.exp(1j * (delayed_yaw + noise_yaw)))
        self.fix.yaw_rad = np.where(fresh, measured_yaw, self.fix.yaw_rad)
        self.fix.age_s = np.where(fresh, self.pose_latency_s, self.fix.age_s + self.tick_s)
        self.fix.fresh = fresh
        self._tick += 1
        return self.fix

    def range_down(self, true_m: np.ndarray) -> np.ndarray:
        limit = self.noise.range_down.max_range_m
        noisy = true_m + self.rng.normal(0.0, 1.0, true_m.shape) * self.range_sigma
        return np.where(true_m >= limit, limit, np.clip(noisy, 0.0, limit))

    def rays(self, true_m: np.ndarray) -> np.ndarray:
        limit = self.ray_max_range_m
        noisy = true_m + self.rng.normal(0.0, 1.0, true_m.shape) * self.ray_sigma
        return np.where(true_m >= limit, limit, np.clip(noisy, 0.0, limit))

    def uwb(self, pos: np.ndarray, group_size: int) -> np.ndarray:
        """(D, N) ranges to the drones of the same area (own slot and out-of-range are NaN)."""
        grouped = pos.reshape(-1, group_size, 3)
        true = np.linalg.norm(grouped[:, :, None, :] - grouped[:, None, :, :], axis=-1).reshape(self.count, group_size)
        noisy = true + self.rng.normal(0.0, 1.0, true.shape) * self.uwb_sigma
        own = np.tile(np.eye(group_size, dtype=bool), (self.count // group_size, 1))
        return np.where(own | (true > self.noise.uwb.max_range_m), np.nan, noisy)
