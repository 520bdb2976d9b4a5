"""Sensor models: noise magnitudes against the profile, pose latency and dropout, ranges against geometry.

How the truth is obtained: sensor noise never feeds back into the physics and comes from its own random
stream, so a twin simulator with `sensors.noise: false` and the same seed flies bit-identical drones and
its readings are the noise-free truth of every sensor. Noise statistics use >= 10k samples each, which
puts the sample standard deviation within about 1 % (1 sigma) of the true one, against a 10 % tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from flightstack.profile import VehicleProfile
from flightstack.scenario import Sensors as SensorSwitches
from sim_bullet.sensors import SensorSuite
from sim_bullet.sim import SensorFrame, SwarmSim, yaw_of
from sim_bullet.world import BOUNDARY

MIN_SAMPLES = 10_000
SIGMA_TOLERANCE = 0.10
ALL_ON = SensorSwitches(
    noise=True,
    imu=True,
    pose=True,
    range_down=True,
    rays=True,
    ray_count=None,
    ray_max_range_m=None,
    uwb=True,
)


def wrapped(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def assert_sigma(errors: np.ndarray, sigma: float) -> None:
    errors = errors[np.isfinite(errors)]
    assert errors.size >= MIN_SAMPLES
    assert sigma > 0
    assert errors.std() == pytest.approx(sigma, rel=SIGMA_TOLERANCE)
    assert abs(errors.mean()) < 4 * sigma / math.sqrt(errors.size) + 1e-12


def record(sim: SwarmSim, ticks: int) -> list[SensorFrame]:
    """Hover in place (altitude hold at the spawn height) and keep every tick's readings, copied."""
    altitude = sim.state.pos[:, 2].copy()
    frames = []
    for _ in range(ticks):
        s = sim.step(np.zeros((sim.count, 3)), altitude_sp=altitude).sensors
        pose = replace(
            s.pose,
            pos_m=s.pose.pos_m.copy(),
            yaw_rad=s.pose.yaw_rad.copy(),
            fresh=s.pose.fresh.copy(),
            age_s=s.pose.age_s.copy(),
        )
        frames.append(replace(s, pose=pose))
    return frames


def stack(frames: list[SensorFrame], name: str) -> np.ndarray:
    return np.array([getattr(f, name) for f in frames])


def test_every_sensor_noise_matches_the_profile_sigma(
    write_scenario: Callable[..., str], profile: VehicleProfile
) -> None:
    """8 drones hovering in a closed 3 x 2 m arena (every ray ends on a wall or a drone, well inside the
    4 m ray range), 1300 ticks, noise on against the noise-off twin.

    IMU: the error is bias + white noise. The white-noise sigma is density * sqrt(imu rate). The bias
    random-walks by walk * sqrt(tick) per tick, i.e. by ~5e-5 rad/s over the run against a 5e-3 rad/s white
    sigma, but it would still correlate consecutive samples, so the test differences consecutive errors:
    the bias cancels up to one walk increment (~1e-6) and std(diff) / sqrt(2) is the white sigma.
    """
    ticks = 1300
    scenario = {"swarm.drones": 8, "swarm.spawn.size_m": [2.4, 1.4], "sensors.uwb": True}
    noisy = SwarmSim(write_scenario(**scenario, **{"sensors.noise": True}, file_name="noisy.yaml"))
    clean = SwarmSim(write_scenario(**scenario, file_name="clean.yaml"))
    noisy_frames, clean_frames = record(noisy, ticks), record(clean, ticks)
    assert np.array_equal(noisy.state.pos, clean.state.pos)  # sensing never changes the flight

    imu = profile.sensors.imu
    for name, density in (("gyro_rad_s", imu.gyro_noise_density), ("accel_m_s2", imu.accel_noise_density)):
        error = stack(noisy_frames, name) - stack(clean_frames, name)
        assert_sigma(np.diff(error, axis=0).ravel() / math.sqrt(2), density * math.sqrt(imu.rate_hz))

    fresh = np.array([f.pose.fresh for f in noisy_frames])
    assert fresh.mean() > 0.9
    pos_error = np.array([n.pose.pos_m - c.pose.pos_m for n, c in zip(noisy_frames, clean_frames, strict=True)])
    assert_sigma(pos_error[fresh].ravel(), profile.sensors.pose.sigma_position_m)
    pairs = list(zip(noisy_frames, clean_frames, strict=True))
    yaw_error = wrapped(np.array([n.pose.yaw_rad - c.pose.yaw_rad for n, c in pairs]))
    assert_sigma(yaw_error[fresh].ravel(), profile.sensors.pose.sigma_yaw_rad)

    rays_clean = stack(clean_frames, "rays_m")
    assert rays_clean.max() < profile.sensors.rays.max_range_m - 0.2
    assert_sigma((stack(noisy_frames, "rays_m") - rays_clean).ravel(), profile.sensors.rays.sigma_m)
    assert_sigma(
        (stack(noisy_frames, "range_down_m") - stack(clean_frames, "range_down_m")).ravel(),
        profile.sensors.range_down.sigma_m,
    )
    uwb_clean = stack(clean_frames, "uwb_m")
    assert np.isnan(uwb_clean[:, np.arange(8), np.arange(8)]).all()  # own slot
    assert_sigma((stack(noisy_frames, "uwb_m") - uwb_clean).ravel(), profile.sensors.uwb.sigma_m)


def test_imu_white_noise_from_density_and_imu_rate(profile: VehicleProfile) -> None:
    """One reading of 4000 drones right after construction: biases start at zero and take one walk
    increment (~1e-6) before the first reading, so the error is the white noise alone."""
    count = 4000
    suite = SensorSuite(profile, ALL_ON, count, 1 / 48, np.random.default_rng(1))
    omega = np.random.default_rng(2).normal(0, 1, (count, 3))
    force = np.tile([0.0, 0.0, profile.gravity_m_s2], (count, 1))
    gyro, accel = suite.imu(omega, force)
    imu = profile.sensors.imu
    assert_sigma((gyro - omega).ravel(), imu.gyro_noise_density * math.sqrt(imu.rate_hz))
    assert_sigma((accel - force).ravel(), imu.accel_noise_density * math.sqrt(imu.rate_hz))


def test_imu_bias_random_walk_grows_with_the_square_root_of_time(profile: VehicleProfile) -> None:
    """White noise set to zero in a profile copy: the error is the bias alone. Drawn at reset and then
    walked once per reading by walk * sqrt(tick), after k readings its spread is walk * sqrt((k + 1) tick)."""
    imu = replace(profile.sensors.imu, gyro_noise_density=0.0, accel_noise_density=0.0)
    quiet = replace(profile, sensors=replace(profile.sensors, imu=imu))
    count, tick_s, readings = 4000, 1 / 48, 99
    suite = SensorSuite(quiet, ALL_ON, count, tick_s, np.random.default_rng(3))
    everyone = np.arange(count)
    suite.reset(everyone, np.zeros((count, 3)), np.zeros(count), np.random.default_rng(4))
    zeros = np.zeros((count, 3))
    for _ in range(readings):
        gyro, accel = suite.imu(zeros, zeros)
    elapsed_s = (readings + 1) * tick_s
    assert_sigma(gyro.ravel(), imu.gyro_bias_random_walk * math.sqrt(elapsed_s))
    assert_sigma(accel.ravel(), imu.accel_bias_random_walk * math.sqrt(elapsed_s))


def test_out_of_range_readings_saturate_or_vanish(profile: VehicleProfile) -> None:
    """Time-of-flight sensors report their maximum range when nothing is within it (never more, never a
    noisy value around it); UWB reports NaN beyond its range and for a drone's own slot."""
    suite = SensorSuite(profile, ALL_ON, 4, 1 / 48, np.random.default_rng(5))
    ray_max, down_max = profile.sensors.rays.max_range_m, profile.sensors.range_down.max_range_m
    rays = suite.rays(np.tile([ray_max, ray_max + 3.0, 1.0], (4, 1)))
    assert np.all(rays[:, :2] == ray_max) and np.all(rays[:, 2] < ray_max)
    assert np.all(suite.range_down(np.full(4, down_max + 1.0)) == down_max)
    assert np.all(suite.rays(np.full((4, 3), ray_max - 1e-3)) <= ray_max)
    far = profile.sensors.uwb.max_range_m + 1.0
    pos = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0], [far, 0.0, 1.0]])
    uwb = suite.uwb(pos, 2)  # two areas of two drones
    assert np.isnan(uwb[[0, 1, 2, 3], [0, 1, 0, 1]]).all()
    assert np.isnan(uwb[2, 1]) and np.isnan(uwb[3, 0])
    assert uwb[0, 1] == pytest.approx(1.0, abs=5 * profile.sensors.uwb.sigma_m)


def test_pose_dropout_fraction_matches_the_profile(profile: VehicleProfile) -> None:
    """12k drones over 10 ticks (every tick is a pose tick at 48 Hz): 1200 expected losses, sd ~34."""
    count, ticks = 12_000, 10
    suite = SensorSuite(profile, ALL_ON, count, 1 / 48, np.random.default_rng(4))
    assert suite.pose_every == 1
    pos, yaw = np.zeros((count, 3)), np.zeros(count)
    lost = [~suite.pose(pos, yaw).fresh for _ in range(ticks)]
    expected = profile.sensors.pose.dropout_probability
    assert np.mean(lost) == pytest.approx(expected, rel=0.15)


def test_pose_fix_is_the_true_pose_from_latency_ago(write_scenario: Callable[..., str], profile) -> None:
    """At 200 Hz the profile's 10 ms latency is exactly 2 ticks and its 100 Hz rate every 2nd tick.
    Flying and yawing, each fresh fix equals the true pose of 2 ticks earlier (noise off); between fixes
    the held fix ages by one tick per tick."""
    sim = SwarmSim(write_scenario(**{"physics.rate_hz": 400, "physics.policy_rate_hz": 200}))
    latency_s = profile.sensors.pose.latency_s
    lag = round(latency_s / sim.tick_s)
    assert lag * sim.tick_s == pytest.approx(latency_s)
    truth_pos, truth_yaw = [sim.state.pos[0].copy()], [yaw_of(sim.state.quat)[0]]
    fresh_count = 0
    for tick in range(1, 101):
        pose = sim.step(np.array([[0.5, -0.3, 0.2]]), yaw_rate_sp=np.array([0.8])).sensors.pose
        truth_pos.append(sim.state.pos[0].copy())
        truth_yaw.append(yaw_of(sim.state.quat)[0])
        if pose.fresh[0]:
            fresh_count += 1
            assert np.array_equal(pose.pos_m[0], truth_pos[tick - lag])
            assert pose.yaw_rad[0] == pytest.approx(truth_yaw[tick - lag], abs=1e-12)
            assert pose.age_s[0] == pytest.approx(latency_s)
        else:
            assert pose.age_s[0] == pytest.approx(latency_s + sim.tick_s)
    assert fresh_count == 50
    assert np.linalg.norm(truth_pos[-1] - truth_pos[-1 - lag]) > 1e-3  # the pose really moved meanwhile


def expected_wall_distances(x0: float, y0: float, angles: np.ndarray, half_x: float, half_y: float) -> np.ndarray:
    """Distance from (x0, y0) along each azimuth to the inner faces of walls at |x| = half_x, |y| = half_y."""
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half_x - x0) / c, np.where(c < 0, (-half_x - x0) / c, np.inf))
        ty = np.where(s > 0, (half_y - y0) / s, np.where(s < 0, (-half_y - y0) / s, np.inf))
    return np.minimum(tx, ty)


@pytest.mark.parametrize("noise", [False, True])
def test_rays_read_the_distance_to_the_walls_inner_faces(
    write_scenario: Callable[..., str], profile, noise: bool
) -> None:
    """One drone spawned exactly at (0.4, -0.3, 1.0) of a 3 x 2 m arena with 0.2 m thick walls (the
    inner faces stay at +-1.5 and +-1 m), yaw as spawned. Ray k points at yaw + 2 pi k / 12. Noise off the
    reading is exact; noise on, the mean of 100 readings is within 3 sigma / sqrt(100) of it.
    The down range reads the altitude the same way."""
    sim = SwarmSim(
        write_scenario(**{"swarm.spawn.center_m": [0.4, -0.3], "arena.wall_thickness_m": 0.2, "sensors.noise": noise})
    )
    assert sim.state.pos[0] == pytest.approx([0.4, -0.3, 1.0])
    count = profile.sensors.rays.count
    angles = yaw_of(sim.state.quat)[0] + 2 * np.pi * np.arange(count) / count
    expected = expected_wall_distances(0.4, -0.3, angles, 1.5, 1.0)
    readings, down = [], []
    for _ in range(100 if noise else 1):
        frame = sim.sense()
        assert np.all(frame.ray_hit[0] == BOUNDARY)
        readings.append(frame.rays_m[0].copy())
        down.append(frame.range_down_m[0])
    readings, down = np.array(readings), np.array(down)
    sigma, down_sigma = profile.sensors.rays.sigma_m, profile.sensors.range_down.sigma_m
    if not noise:
        assert readings[0] == pytest.approx(expected, abs=1e-6)
        assert down[0] == pytest.approx(1.0, abs=1e-6)
        return
    assert np.abs(readings - expected).max() < 4.5 * sigma  # 1200 readings: ~3 of them beyond 3 sigma
    assert readings.mean(axis=0) == pytest.approx(expected, abs=3 * sigma / 10)
    assert down.mean() == pytest.approx(1.0, abs=3 * down_sigma / 10)


def test_down_range_follows_the_altitude(write_scenario: Callable[..., str]) -> None:
    """Climbing from 1.0 to 1.6 m with altitude hold, noise off: the down range is the body height."""
    sim = SwarmSim(write_scenario())
    for _ in range(150):
        frame = sim.step(np.zeros((1, 3)), altitude_sp=np.array([1.6])).sensors
        assert frame.range_down_m[0] == pytest.approx(sim.state.pos[0, 2], abs=1e-6)
    assert sim.state.pos[0, 2] == pytest.approx(1.6, abs=0.02)


@pytest.mark.parametrize("latency_s", [0.0, 0.010, 1 / 48, 0.035])
def test_pose_latency_shorter_or_not_a_whole_number_of_ticks_is_honoured(
    profile: VehicleProfile, latency_s: float
) -> None:
    """Noise off, 48 Hz ticks (20.8 ms), three drones at constant but different velocities and yaw rates:
    every fix is the true pose from exactly `latency_s` ago, pos - v * latency (10 ms is 0.48 tick, 35 ms is
    1.68 ticks), and its age is the latency. The first ticks after the reset are skipped: the history
    before them is the spawn pose, as for a drone that was at rest."""
    pose = replace(profile.sensors.pose, latency_s=latency_s)
    delayed = replace(profile, sensors=replace(profile.sensors, pose=pose))
    switches = replace(ALL_ON, noise=False)
    tick_s, count = 1 / 48, 3
    suite = SensorSuite(delayed, switches, count, tick_s, np.random.default_rng(6))
    start = np.array([[0.0, 0.0, 1.0], [2.0, -1.0, 0.5], [-3.0, 4.0, 1.5]])
    velocity = np.array([[0.5, -0.3, 0.2], [-1.2, 0.7, 0.0], [0.0, 0.0, -0.4]])
    yaw_rate = np.array([0.8, 2.5, 0.0])  # drone 1 crosses +-pi after 17 ms
    yaw0 = np.array([0.1, 3.1, -1.0])
    suite.reset(np.arange(count), start, yaw0, np.random.default_rng(7))
    warm_up = int(latency_s / tick_s) + 1
    for tick in range(warm_up + 20):
        t = tick * tick_s
        fix = suite.pose(start + velocity * t, wrapped(yaw0 + yaw_rate * t))
        assert fix.fresh.all()
        assert fix.age_s == pytest.approx(np.full(count, latency_s), abs=1e-15)
        if tick < warm_up:
            continue
        assert np.abs(fix.pos_m - (start + velocity * (t - latency_s))).max() < 1e-9
        assert np.abs(wrapped(fix.yaw_rad - (yaw0 + yaw_rate * (t - latency_s)))).max() < 1e-9
