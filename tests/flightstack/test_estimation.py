"""Own-state filter on simulated flights (accuracy, consistency, latency, dropout, downward range) and the
neighbour tracks (prediction to now, dropped messages, staleness, UWB ranges, batched = one by one)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from flightstack.estimation import (
    NeighbourConfig,
    NeighbourTracks,
    OwnStateConfig,
    OwnStateEstimator,
    PeerMessage,
)
from flightstack.profile import VehicleProfile

TICK_S = 0.02  # 50 Hz control loop
IMU_SAMPLES_PER_TICK = 10  # 500 Hz, the cf21 IMU rate
FIX_PERIOD_S = 0.01  # 100 Hz pose fixes


@pytest.fixture(scope="module")
def own_config(profile: VehicleProfile) -> OwnStateConfig:
    return OwnStateConfig.from_profile(profile)


@pytest.fixture(scope="module")
def neighbour_config(profile: VehicleProfile) -> NeighbourConfig:
    return NeighbourConfig.from_profile(profile)


class Trajectory:
    """Smooth 3-D flight: per axis c + A sin(w t + phase); speeds up to about 1 m/s, accelerations 2 m/s^2."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.centre = np.array([0.0, 0.0, 1.0])
        self.amplitude = rng.uniform(0.3, 0.5, 3)
        self.omega = rng.uniform(1.5, 2.5, 3)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, 3)

    def position(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)[..., None]
        return self.centre + self.amplitude * np.sin(self.omega * t + self.phase)

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)[..., None]
        return self.amplitude * self.omega * np.cos(self.omega * t + self.phase)

    def acceleration(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)[..., None]
        return -self.amplitude * self.omega**2 * np.sin(self.omega * t + self.phase)


@dataclasses.dataclass
class Flight:
    """Per tick (after the tick's fixes): true state, estimate, covariance, pose age."""

    truth: np.ndarray  # (T, 6)
    estimate: np.ndarray  # (T, 6)
    covariance: np.ndarray  # (T, 6, 6)
    pose_age_s: np.ndarray  # (T,)
    times_s: np.ndarray  # (T,)

    @property
    def error(self) -> np.ndarray:
        return self.estimate - self.truth


def fly(
    estimator: OwnStateEstimator,
    seconds: float,
    seed: int,
    *,
    latency_s: float,
    dropout: float,
    accel_density: float,
    accel_bias: float = 0.0,
    outage_s: tuple[float, float] | None = None,
    fixes_as_current: bool = False,
) -> Flight:
    """Fly the estimator along a random trajectory as the onboard loop would: each tick predict with the
    tick's mean accelerometer reading (500 Hz samples with white noise of accel_density and a bias), then
    hand over every pose fix (100 Hz, the config's sigma, dropped with probability `dropout` and during
    `outage_s`) that has arrived by then. fixes_as_current: the naive filter that ignores the latency."""
    rng = np.random.default_rng(seed)
    path = Trajectory(rng)
    cfg = estimator.config
    initial_error = rng.normal(0.0, [cfg.initial_position_sigma_m] * 3 + [cfg.initial_velocity_sigma_m_s] * 3)
    estimator.reset(path.position(0.0) + initial_error[:3], path.velocity(0.0) + initial_error[3:])
    ticks = round(seconds / TICK_S)
    fix_stamps = np.arange(0.0, seconds, FIX_PERIOD_S)
    fix_values = path.position(fix_stamps) + rng.normal(0.0, cfg.pose_sigma_m, (len(fix_stamps), 3))
    delivered = rng.random(len(fix_stamps)) >= dropout
    if outage_s is not None:
        delivered &= (fix_stamps < outage_s[0]) | (fix_stamps >= outage_s[1])
    sample_sigma = accel_density * math.sqrt(IMU_SAMPLES_PER_TICK / TICK_S)
    bias = accel_bias * rng.choice([-1.0, 1.0], 3)
    next_fix = 0
    truth, estimate, covariance, age, times = [], [], [], [], []
    for k in range(ticks):
        t0 = k * TICK_S
        samples = t0 + (np.arange(IMU_SAMPLES_PER_TICK) + 0.5) * (TICK_S / IMU_SAMPLES_PER_TICK)
        accel = path.acceleration(samples) + bias + rng.normal(0.0, sample_sigma, (IMU_SAMPLES_PER_TICK, 3))
        estimator.predict(TICK_S, accel.mean(axis=0))
        now = (k + 1) * TICK_S
        while next_fix < len(fix_stamps) and fix_stamps[next_fix] + latency_s <= now + 1e-9:
            if delivered[next_fix]:
                stamp = now if fixes_as_current else fix_stamps[next_fix]
                estimator.update_pose(fix_values[next_fix], stamp, now)
            next_fix += 1
        truth.append(np.concatenate([path.position(now), path.velocity(now)]))
        estimate.append(estimator.state)
        covariance.append(estimator.covariance)
        age.append(estimator.pose_age_s(now))
        times.append(now)
    return Flight(np.array(truth), np.array(estimate), np.array(covariance), np.array(age), np.array(times))


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))


# ------------------------------------------------------------------------------------------------ own state


def test_config_from_profile_takes_the_sensor_noise(profile: VehicleProfile) -> None:
    cfg = OwnStateConfig.from_profile(profile)
    sensors = profile.sensors
    assert cfg.pose_sigma_m == sensors.pose.sigma_position_m
    assert cfg.range_down_sigma_m == sensors.range_down.sigma_m
    assert cfg.range_down_max_m == sensors.range_down.max_range_m
    assert cfg.accel_noise_density == sensors.imu.accel_noise_density
    assert cfg.max_fix_delay_s > sensors.pose.latency_s
    assert OwnStateEstimator().config == cfg
    neighbours = NeighbourConfig.from_profile(profile)
    assert neighbours.uwb_sigma_m == sensors.uwb.sigma_m
    assert neighbours.uwb_max_range_m == sensors.uwb.max_range_m
    assert NeighbourTracks().config == neighbours


def test_converges_on_a_noisy_accelerating_flight(own_config: OwnStateConfig, profile: VehicleProfile) -> None:
    pose = profile.sensors.pose
    flight = fly(
        OwnStateEstimator(own_config),
        4.0,
        seed=1,
        latency_s=pose.latency_s,
        dropout=0.03,
        accel_density=own_config.accel_noise_density,
        accel_bias=0.03,
    )
    settled = flight.times_s >= 1.0
    position_rms = rms(flight.error[settled, :3])
    assert position_rms < 0.5 * own_config.pose_sigma_m
    assert rms(flight.error[settled, 3:]) < 0.03
    assert np.abs(flight.error[settled, :3]).max() < 2.0 * own_config.pose_sigma_m


def test_errors_lie_within_the_covariance_nees(own_config: OwnStateConfig, profile: VehicleProfile) -> None:
    """Mean NEES over 50 independent flights, at the last tick, inside the 95 % chi-square interval. The
    accelerometer error is simulated as the filter models it (white, of the total input density)."""
    runs = 50
    nees = []
    for seed in range(runs):
        flight = fly(
            OwnStateEstimator(own_config),
            1.5,
            seed=100 + seed,
            latency_s=profile.sensors.pose.latency_s,
            dropout=profile.sensors.pose.dropout_probability,
            accel_density=own_config.input_density,
        )
        error, covariance = flight.error[-1], flight.covariance[-1]
        nees.append(float(error @ np.linalg.solve(covariance, error)))
    low, high = chi2.ppf([0.025, 0.975], df=6 * runs) / runs
    assert low < np.mean(nees) < high, f"mean NEES {np.mean(nees):.2f} outside [{low:.2f}, {high:.2f}]"


def test_latency_is_compensated_better_than_fusing_fixes_as_current(own_config: OwnStateConfig) -> None:
    config = dataclasses.replace(own_config, max_fix_delay_s=0.1)
    kwargs = {"latency_s": 0.05, "dropout": 0.02, "accel_density": own_config.accel_noise_density}
    delayed = fly(OwnStateEstimator(config), 3.0, seed=2, **kwargs)
    naive = fly(OwnStateEstimator(config), 3.0, seed=2, fixes_as_current=True, **kwargs)
    settled = delayed.times_s >= 1.0
    delayed_rms, naive_rms = rms(delayed.error[settled, :3]), rms(naive.error[settled, :3])
    assert delayed_rms < own_config.pose_sigma_m
    assert delayed_rms < 0.25 * naive_rms, (delayed_rms, naive_rms)


def test_pose_outage_grows_covariance_and_age_then_recovers(own_config: OwnStateConfig) -> None:
    outage = (2.0, 2.5)
    flight = fly(
        OwnStateEstimator(own_config),
        3.5,
        seed=3,
        latency_s=0.01,
        dropout=0.0,
        accel_density=own_config.input_density,
        outage_s=outage,
    )
    trace = np.trace(flight.covariance, axis1=1, axis2=2)
    t = flight.times_s
    before = trace[np.argmin(np.abs(t - 1.9))]
    # Fixes stamped before the outage arrive until 10 ms into it; from then on nothing is fused.
    during = (t > outage[0] + 0.02) & (t <= outage[1])
    assert (np.diff(trace[during]) > 0).all()
    assert trace[during][-1] > 3.0 * before
    position_variance = np.trace(flight.covariance[:, :3, :3], axis1=1, axis2=2)
    assert position_variance[during][-1] > 20.0 * position_variance[np.argmin(np.abs(t - 1.9))]
    assert flight.pose_age_s[during][-1] > 0.45
    assert np.all(np.diff(flight.pose_age_s[during]) > 0)
    recovered = np.argmin(np.abs(t - 3.0))
    assert trace[recovered] < 1.5 * before
    assert flight.pose_age_s[recovered] < 0.03
    assert np.abs(flight.error[recovered, :3]).max() < 2.0 * own_config.pose_sigma_m


def test_late_and_out_of_order_fixes_give_the_on_time_filter(own_config: OwnStateConfig) -> None:
    """Re-filtering is exact: fixes handed over late, in reverse order, with a range in between, leave the
    filter where fusing each at its own time would."""
    accel = [np.array([0.5, -0.2, 0.1]), np.array([0.3, 0.0, -0.4])]
    fix_a, fix_b = np.array([0.01, 0.0, 1.0]), np.array([0.02, -0.01, 1.01])

    on_time = OwnStateEstimator(own_config, position=(0.0, 0.0, 1.0))
    on_time.predict(0.006, accel[0])
    on_time.update_pose(fix_a, 0.006, 0.006)
    on_time.predict(0.014, accel[0])
    on_time.update_range_down(1.0, 0.99)
    on_time.predict(0.005, accel[1])
    on_time.update_pose(fix_b, 0.025, 0.025)
    on_time.predict(0.015, accel[1])

    late = OwnStateEstimator(own_config, position=(0.0, 0.0, 1.0))
    late.predict(0.02, accel[0])
    late.update_range_down(1.0, 0.99)
    late.predict(0.02, accel[1])
    assert late.update_pose(fix_b, 0.025, 0.04)
    assert late.update_pose(fix_a, 0.006, 0.04)

    np.testing.assert_allclose(late.state, on_time.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(late.covariance, on_time.covariance, rtol=0, atol=1e-15)
    assert late.pose_age_s(0.04) == pytest.approx(0.015)


def test_fix_older_than_the_history_is_dropped(own_config: OwnStateConfig) -> None:
    estimator = OwnStateEstimator(own_config)
    for _ in range(20):
        estimator.predict(TICK_S)
    before = estimator.state
    assert not estimator.update_pose([1.0, 1.0, 1.0], 0.4 - own_config.max_fix_delay_s - 0.01, 0.4)
    assert not estimator.update_pose([np.nan, 0.0, 0.0], 0.39, 0.4)
    assert estimator.counters.fixes_too_old == 1 and estimator.counters.fixes_rejected == 1
    np.testing.assert_array_equal(estimator.state, before)
    assert estimator.pose_age_s(0.4) == math.inf


def test_range_down_pulls_altitude(own_config: OwnStateConfig) -> None:
    estimator = OwnStateEstimator(own_config, position=(0.5, -0.5, 1.0))
    tilt_cos = 0.9
    for _ in range(50):
        estimator.predict(TICK_S, np.zeros(3))
        assert estimator.update_range_down(1.2 / tilt_cos, tilt_cos)
    assert estimator.position[2] == pytest.approx(1.2, abs=0.005)
    assert estimator.position[:2] == pytest.approx([0.5, -0.5], abs=1e-9)
    assert math.sqrt(estimator.covariance[2, 2]) < own_config.range_down_sigma_m
    # A box under the drone, a steep tilt, a range out of reach: not fused.
    assert not estimator.update_range_down(0.7, 1.0)
    assert not estimator.update_range_down(1.2 / 0.5, 0.5)
    assert not estimator.update_range_down(own_config.range_down_max_m + 0.1, 1.0)
    assert estimator.position[2] == pytest.approx(1.2, abs=0.005)
    assert estimator.counters.ranges_fused == 50 and estimator.counters.ranges_rejected == 3


def test_diverged_on_poisoned_or_exploded_covariance(own_config: OwnStateConfig) -> None:
    estimator = OwnStateEstimator(own_config)
    estimator.predict(TICK_S, np.zeros(3))
    assert not estimator.diverged()
    estimator._filter.kf.P = np.full((6, 6), np.nan)  # poisoned from outside the API
    assert estimator.diverged()
    estimator.reset((0.0, 0.0, 1.0))
    assert not estimator.diverged()
    estimator._filter.kf.P = -np.eye(6) * 1e-3
    assert estimator.diverged()
    estimator.reset((0.0, 0.0, 1.0))
    estimator.predict(1.0)  # a second with neither accelerometer nor fixes
    assert estimator.diverged()


def test_prediction_without_accelerometer_is_less_certain(own_config: OwnStateConfig) -> None:
    with_accel, without = OwnStateEstimator(own_config), OwnStateEstimator(own_config)
    for _ in range(5):
        with_accel.predict(TICK_S, [1.0, 0.0, 0.0])
        without.predict(TICK_S)
    assert with_accel.velocity == pytest.approx([0.1, 0.0, 0.0])
    assert with_accel.position == pytest.approx([0.005, 0.0, 0.0])
    assert without.velocity == pytest.approx([0.0, 0.0, 0.0])
    assert np.trace(without.covariance) > np.trace(with_accel.covariance) + 0.05


# ----------------------------------------------------------------------------------------------- neighbours


def test_moving_neighbour_is_predicted_to_now(neighbour_config: NeighbourConfig) -> None:
    rng = np.random.default_rng(4)
    tracks = NeighbourTracks(neighbour_config)
    start, velocity = np.array([1.0, 2.0, 1.0]), np.array([0.8, -0.4, 0.1])
    for seq in range(50):
        stamp = seq * TICK_S
        noisy = start + velocity * stamp + rng.normal(0.0, neighbour_config.position_sigma_m, 3)
        assert tracks.update("cf2", stamp, seq, noisy, velocity + rng.normal(0.0, 0.02, 3), stamp + 0.01)
    now = 49 * TICK_S + 0.03
    ids, positions, velocities, ages = tracks.snapshot(now)
    assert ids == ("cf2",)
    assert positions.shape == (1, 3) and velocities.shape == (1, 3)
    truth = start + velocity * now
    assert np.abs(positions[0] - truth).max() < 0.01  # the last message alone is 2.4 cm behind
    assert velocities[0] == pytest.approx(velocity, abs=0.1)
    assert ages == pytest.approx([0.03])
    prediction = tracks.predict_all(now)
    assert prediction.covariances.shape == (1, 6, 6)
    assert prediction.covariances[0, 0, 0] > tracks.predict_all(49 * TICK_S).covariances[0, 0, 0]
    # The snapshot is the prediction without covariances, to the bit.
    np.testing.assert_array_equal(positions, prediction.positions)
    np.testing.assert_array_equal(velocities, prediction.velocities)
    np.testing.assert_array_equal(ages, prediction.ages_s)


def test_duplicate_and_out_of_order_messages_are_dropped(neighbour_config: NeighbourConfig) -> None:
    tracks = NeighbourTracks(neighbour_config)
    zero = np.zeros(3)
    assert tracks.update(7, 1.00, 10, [1.0, 0.0, 1.0], zero, 1.01)
    assert tracks.update(7, 1.02, 11, [1.0, 0.0, 1.0], zero, 1.03)
    before = tracks.predict_all(1.05)
    assert not tracks.update(7, 1.02, 11, [5.0, 0.0, 1.0], zero, 1.04)  # duplicate
    assert not tracks.update(7, 1.00, 10, [5.0, 0.0, 1.0], zero, 1.04)  # older seq
    assert not tracks.update(7, 1.01, 12, [5.0, 0.0, 1.0], zero, 1.04)  # newer seq, older stamp
    assert not tracks.update(7, 1.04 - neighbour_config.timeout_s - 0.01, 13, zero, zero, 1.04)  # too old
    counters = tracks.counters
    assert (counters.fused, counters.duplicates, counters.out_of_order, counters.too_old) == (2, 1, 2, 1)
    after = tracks.predict_all(1.05)
    np.testing.assert_array_equal(after.positions, before.positions)
    np.testing.assert_array_equal(after.covariances, before.covariances)


def test_a_message_of_the_wrong_shape_is_refused_by_its_shapes(neighbour_config: NeighbourConfig) -> None:
    tracks = NeighbourTracks(neighbour_config)
    for position, velocity, shapes in (
        ([1.0, 0.0], np.zeros(3), r"\(2,\) and \(3,\)"),
        (np.zeros((1, 3)), np.zeros(3), r"\(1, 3\) and \(3,\)"),
        ([1.0, [0.0, 1.0], 2.0], np.zeros(3), "a ragged sequence and"),
    ):
        with pytest.raises(ValueError, match="must have shape \\(3,\\) each, got " + shapes):
            tracks.update(7, 1.0, 1, position, velocity, 1.01)
    assert len(tracks) == 0 and tracks.counters.fused == 0
    # arrays and tuples both fuse
    assert tracks.update(7, 1.0, 1, np.array([1.0, 0.0, 1.0]), (0.0, 0.0, 0.0), 1.01)


def test_stale_track_is_removed_and_recreated(neighbour_config: NeighbourConfig) -> None:
    timeout = neighbour_config.timeout_s
    tracks = NeighbourTracks(neighbour_config)
    tracks.update("a", 0.0, 100, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], 0.0)
    tracks.update("b", 0.0, 5, [1.0, 0.0, 1.0], [0.0, 0.0, 0.0], 0.0)
    tracks.update("b", timeout, 6, [1.0, 0.0, 1.0], [0.0, 0.0, 0.0], timeout)
    assert tracks.snapshot(timeout - 0.01)[0] == ("a", "b")
    ids, positions, velocities, ages = tracks.snapshot(timeout + 0.01)
    assert ids == ("b",) and positions.shape == velocities.shape == (1, 3) and ages == pytest.approx([0.01])
    assert "a" not in tracks and tracks.counters.stale_removed == 1
    assert not tracks.update_range("a", 1.0, [0.0, 0.0, 1.0], timeout + 0.02)
    # The peer restarted: sequence numbers begin again and it is heard as new.
    assert tracks.update("a", timeout + 0.05, 0, [2.0, 0.0, 1.0], [0.0, 0.0, 0.0], timeout + 0.06)
    ids, positions, _, _ = tracks.snapshot(timeout + 0.06)
    assert ids == ("b", "a")
    assert positions[1] == pytest.approx([2.0, 0.0, 1.0])
    assert tracks.snapshot(10.0)[1].shape == (0, 3) and len(tracks) == 0


def test_uwb_range_reduces_the_error_along_the_line_of_sight(profile: VehicleProfile) -> None:
    config = dataclasses.replace(NeighbourConfig.from_profile(profile), position_sigma_m=0.3)
    own = np.array([0.0, 0.0, 1.0])
    truth = np.array([2.2, 0.0, 1.0])
    tracks = NeighbourTracks(config)
    tracks.update(3, 1.0, 1, [2.0, 0.25, 1.0], [0.0, 0.0, 0.0], 1.0)  # 20 cm short, 25 cm to the side
    before = tracks.predict_all(1.01)
    assert tracks.update_range(3, float(np.linalg.norm(truth - own)), own, 1.01)
    after = tracks.predict_all(1.01)
    # The line of sight is about x: its error shrinks, the sideways error stays.
    assert abs(after.positions[0, 0] - truth[0]) < 0.25 * abs(before.positions[0, 0] - truth[0])
    assert after.positions[0, 1] == pytest.approx(before.positions[0, 1], abs=0.03)
    assert after.covariances[0, 0, 0] < 0.2 * before.covariances[0, 0, 0]
    assert after.covariances[0, 1, 1] == pytest.approx(before.covariances[0, 1, 1], rel=0.05)
    # An uncertain own position along the line of sight makes the same range pull less.
    doubtful = NeighbourTracks(config)
    doubtful.update(3, 1.0, 1, [2.0, 0.25, 1.0], [0.0, 0.0, 0.0], 1.0)
    doubtful.update_range(3, float(np.linalg.norm(truth - own)), own, 1.01, own_covariance=np.eye(3) * 0.3**2)
    pulled = doubtful.predict_all(1.01).positions[0, 0] - before.positions[0, 0]
    assert (
        0.3 * (after.positions[0, 0] - before.positions[0, 0])
        < pulled
        < 0.7 * (after.positions[0, 0] - before.positions[0, 0])
    )
    # Non-line-of-sight outlier, out of reach, unknown peer: rejected.
    assert not tracks.update_range(3, 4.0, own, 1.02)
    assert not tracks.update_range(3, config.uwb_max_range_m + 1.0, own, 1.02)
    assert not tracks.update_range(99, 2.0, own, 1.02)
    assert tracks.counters.ranges_fused == 1 and tracks.counters.ranges_rejected == 3


def test_message_arriving_after_a_newer_range_is_fused_at_its_stamp(neighbour_config: NeighbourConfig) -> None:
    own = np.array([0.0, 0.0, 1.0])
    velocity = np.array([0.5, 0.2, 0.0])
    in_order, late = NeighbourTracks(neighbour_config), NeighbourTracks(neighbour_config)
    for tracks in (in_order, late):
        tracks.update(1, 0.00, 0, [2.0, 0.0, 1.0], velocity, 0.00)
    in_order.update(1, 0.02, 1, [2.012, 0.004, 1.0], velocity, 0.03)
    in_order.update_range(1, 2.03, own, 0.03)
    late.update_range(1, 2.03, own, 0.03)
    assert late.update(1, 0.02, 1, [2.012, 0.004, 1.0], velocity, 0.035)
    a, b = in_order.predict_all(0.04), late.predict_all(0.04)
    np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.covariances, a.covariances, rtol=0, atol=1e-15)


def test_batched_updates_equal_one_by_one(neighbour_config: NeighbourConfig) -> None:
    rng = np.random.default_rng(5)
    one_by_one, batched = NeighbourTracks(neighbour_config), NeighbourTracks(neighbour_config)
    own = np.array([0.0, 0.0, 1.0])
    base = rng.uniform(-3.0, 3.0, (15, 3))
    for tick in range(6):
        now = tick * TICK_S
        messages = []
        for i in range(15):
            # Peer 5 from the second tick on: 25 ms late, older than the range fused at the last tick.
            stamp = now - 0.025 if i == 5 and tick else now - rng.uniform(0.0, 0.015)
            messages.append(PeerMessage(i, stamp, tick, base[i] + rng.normal(0, 0.01, 3), rng.normal(0, 0.3, 3)))
        messages.append(messages[3])  # duplicate
        messages.append(messages[4]._replace(seq=tick + 100, stamp_s=now))  # a second one, then out of order
        fused_before = one_by_one.counters.fused
        for message in messages:
            one_by_one.update(*message, now)
        assert batched.update_many(messages, now) == one_by_one.counters.fused - fused_before
        ids = [*range(15), 2]
        ranges = np.linalg.norm(base[ids] - own, axis=1) + rng.normal(0.0, 0.1, len(ids))
        ranges[7] = 50.0  # out of reach
        ranges[9] += 3.0  # non-line-of-sight, outside the gate
        own_covariance = np.diag([0.01, 0.02, 0.005]) if tick % 2 else None
        fused_one = [one_by_one.update_range(i, r, own, now, own_covariance) for i, r in zip(ids, ranges, strict=True)]
        fused_batch = batched.update_ranges(ids, ranges, own, now, own_covariance)
        assert not fused_batch[9] and not fused_batch[7] and fused_batch.sum() >= 10
        assert fused_batch.tolist() == fused_one
    assert dataclasses.asdict(batched.counters) == dataclasses.asdict(one_by_one.counters)
    a, b = one_by_one.predict_all(0.12), batched.predict_all(0.12)
    assert a.ids == b.ids
    np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.velocities, a.velocities, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.covariances, a.covariances, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.ages_s, a.ages_s, rtol=0, atol=0)


def test_predicting_lazily_gives_the_eager_filter(own_config: OwnStateConfig) -> None:
    """Reading the state between steps (which predicts it then) changes nothing but float noise."""
    read, unread = OwnStateEstimator(own_config), OwnStateEstimator(own_config)
    rng = np.random.default_rng(2)
    for k in range(50):
        now = (k + 1) * TICK_S
        accel = rng.normal(0.0, 1.0, 3)
        fixes = [(rng.normal(0.0, 0.01, 3), now - rng.uniform(0.0, 0.03)) for _ in range(2)]
        for estimator in (read, unread):
            estimator.predict(TICK_S, accel)
            if estimator is read:
                _ = estimator.state  # predicts now, so the fixes below re-filter
            for position, stamp in fixes:
                estimator.update_pose(position, stamp, now)
            estimator.update_range_down(1.0, 1.0)
    np.testing.assert_allclose(read.state, unread.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(read.covariance, unread.covariance, rtol=0, atol=1e-14)
