"""The safety monitor on its own: each trigger, the hover-then-land timing, latches, priorities, recovery."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from flightstack.safety import Cause, Command, Geofence, SafetyConfig, SafetyDecision, SafetyMonitor, SafetyState

FENCE = Geofence(x_min=-2.0, x_max=2.0, y_min=-1.5, y_max=1.5, z_max=2.5)
CONFIG = SafetyConfig(
    pose_timeout_s=0.5, hover_before_land_s=2.0, peers_lost_timeout_s=1.0, geofence=FENCE, geofence_margin_m=0.2
)
NOMINAL_INPUTS: dict[str, Any] = {
    "estimator_diverged": False,
    "pose_age_s": 0.02,
    "peers_heard": 2,
    "peers_expected": 2,
    "position": np.array([0.0, 0.0, 1.0]),
    "policy_ok": True,
    "estop": False,
}
# One input change per cause, chosen so that none implies another.
TRIGGERS: dict[Cause, dict[str, Any]] = {
    Cause.ESTOP: {"estop": True},
    Cause.ESTIMATOR_DIVERGED: {"estimator_diverged": True},
    Cause.POSE_LOST: {"pose_age_s": 0.8},
    Cause.GEOFENCE: {"position": np.array([1.9, 0.0, 1.0])},
    Cause.POLICY: {"policy_ok": False},
    Cause.PEERS_LOST: {"peers_heard": 0},
}


def step(monitor: SafetyMonitor, now_s: float, **changes: Any):
    return monitor.step(now_s, **{**NOMINAL_INPUTS, **changes})


def summary(decision: SafetyDecision) -> tuple[SafetyState, Command, tuple[Cause, ...]]:
    return decision.state, decision.command, decision.causes


@pytest.fixture
def monitor() -> SafetyMonitor:
    return SafetyMonitor(CONFIG)


def test_nominal_flies_the_policy(monitor):
    decision = step(monitor, 0.0)
    assert summary(decision) == (SafetyState.NOMINAL, Command.NONE, ())
    assert decision.hold_position_m is None
    assert monitor.state is SafetyState.NOMINAL


@pytest.mark.parametrize(
    ("changes", "cause"),
    [
        ({"estimator_diverged": True}, Cause.ESTIMATOR_DIVERGED),
        ({"position": np.array([0.0, math.nan, 1.0])}, Cause.ESTIMATOR_DIVERGED),
        ({"position": np.array([0.0, 0.0])}, Cause.ESTIMATOR_DIVERGED),
        ({"pose_age_s": 0.51}, Cause.POSE_LOST),
        ({"pose_age_s": math.nan}, Cause.POSE_LOST),
        ({"pose_age_s": math.inf}, Cause.POSE_LOST),
    ],
)
def test_bad_position_hovers_then_lands_after_the_hover_time(monitor, changes, cause):
    first = step(monitor, 10.0, **changes)
    assert summary(first)[:2] == (SafetyState.HOVER, Command.HOVER)
    assert first.causes == (cause,) and first.hold_position_m is None
    assert step(monitor, 11.99, **changes).state is SafetyState.HOVER
    landing = step(monitor, 12.0, **changes)
    assert summary(landing)[:2] == (SafetyState.LAND, Command.LAND)
    assert "landing" in landing.reason


@pytest.mark.parametrize("changes", [{"position": None}, {"position": "here"}, {"pose_age_s": None}])
def test_inputs_that_are_not_numbers_read_as_failures_not_errors(monitor, changes):
    assert step(monitor, 0.0, **changes).state is SafetyState.HOVER


def test_pose_age_at_the_timeout_is_still_fresh(monitor):
    assert step(monitor, 0.0, pose_age_s=0.5).state is SafetyState.NOMINAL


def test_zero_hover_time_lands_at_once():
    monitor = SafetyMonitor(SafetyConfig(hover_before_land_s=0.0, geofence=FENCE))
    assert step(monitor, 0.0, estimator_diverged=True).state is SafetyState.LAND


def test_land_latches_when_the_pose_comes_back(monitor):
    step(monitor, 0.0, pose_age_s=1.0)
    assert step(monitor, 2.0, pose_age_s=1.0).state is SafetyState.LAND
    for t in (2.1, 5.0, 60.0):
        decision = step(monitor, t)
        assert summary(decision) == (SafetyState.LAND, Command.LAND, ())


def test_hover_recovers_and_its_timer_restarts(monitor):
    assert step(monitor, 0.0, estimator_diverged=True).state is SafetyState.HOVER
    assert step(monitor, 1.5).state is SafetyState.NOMINAL
    assert step(monitor, 1.6, estimator_diverged=True).state is SafetyState.HOVER
    assert step(monitor, 3.5, estimator_diverged=True).state is SafetyState.HOVER
    assert step(monitor, 3.6, estimator_diverged=True).state is SafetyState.LAND


def test_switching_between_estimator_and_pose_causes_keeps_the_hover_timer(monitor):
    step(monitor, 0.0, estimator_diverged=True)
    step(monitor, 1.0, pose_age_s=2.0)
    assert step(monitor, 2.0, pose_age_s=2.0).state is SafetyState.LAND


def test_all_peers_lost_holds_position_after_the_timeout_and_recovers(monitor):
    position = np.array([0.3, -0.4, 1.2])
    assert step(monitor, 0.0, peers_heard=0, position=position).state is SafetyState.NOMINAL
    assert step(monitor, 0.99, peers_heard=0, position=position).state is SafetyState.NOMINAL
    hold = step(monitor, 1.0, peers_heard=0, position=position)
    assert summary(hold) == (SafetyState.HOLD, Command.HOLD_POSITION, (Cause.PEERS_LOST,))
    assert hold.hold_position_m == pytest.approx(position.tolist())
    assert step(monitor, 1.1, peers_heard=1).state is SafetyState.NOMINAL
    # The silence timer restarted with the peer that was heard.
    assert step(monitor, 1.2, peers_heard=0).state is SafetyState.NOMINAL
    assert step(monitor, 2.2, peers_heard=0).state is SafetyState.HOLD


def test_a_solo_flight_never_loses_its_peers(monitor):
    for t in (0.0, 5.0, 100.0):
        assert step(monitor, t, peers_heard=0, peers_expected=0).state is SafetyState.NOMINAL


@pytest.mark.parametrize(
    "position",
    [
        (2.5, 0.0, 1.0),  # outside
        (-1.85, 0.0, 1.0),  # in the margin of x_min
        (1.81, 0.0, 1.0),  # in the margin of x_max
        (0.0, -1.4, 1.0),  # in the margin of y_min
        (0.0, 1.35, 1.0),  # in the margin of y_max
        (0.0, 0.0, 2.6),  # above z_max
        (0.0, 0.0, 2.4),  # in the margin of the ceiling
    ],
)
def test_geofence_breach_stops_and_holds_inside_the_fence(monitor, position):
    decision = step(monitor, 0.0, position=np.array(position))
    assert summary(decision) == (SafetyState.STOP_HOLD, Command.STOP, (Cause.GEOFENCE,))
    lower, upper = np.array([-1.8, -1.3, -np.inf]), np.array([1.8, 1.3, 2.3])
    hold = np.array(decision.hold_position_m)
    assert np.all(hold >= lower - 1e-12) and np.all(hold <= upper + 1e-12)
    assert hold == pytest.approx(np.clip(position, lower, upper))


def test_inside_the_inner_box_is_no_breach(monitor):
    for position in [(1.8, 1.3, 2.3), (-1.8, -1.3, 0.0), (0.0, 0.0, -0.1)]:
        assert step(monitor, 0.0, position=np.array(position)).state is SafetyState.NOMINAL


def test_geofence_hold_clears_once_back_inside(monitor):
    assert step(monitor, 0.0, position=np.array([1.95, 0.0, 1.0])).state is SafetyState.STOP_HOLD
    assert step(monitor, 0.5, position=np.array([1.85, 0.0, 1.0])).state is SafetyState.STOP_HOLD
    assert step(monitor, 1.0, position=np.array([1.8, 0.0, 1.0])).state is SafetyState.NOMINAL


def test_policy_failure_holds_and_recovers(monitor):
    decision = step(monitor, 0.0, policy_ok=False, position=np.array([0.1, 0.2, 0.9]))
    assert summary(decision) == (SafetyState.HOLD, Command.HOLD_POSITION, (Cause.POLICY,))
    assert decision.hold_position_m == pytest.approx([0.1, 0.2, 0.9])
    assert step(monitor, 0.02).state is SafetyState.NOMINAL


def test_the_hold_point_stays_where_the_hold_began(monitor):
    first = step(monitor, 0.0, policy_ok=False, peers_heard=0, position=np.array([0.1, 0.2, 0.9]))
    drifted = step(monitor, 0.5, policy_ok=False, peers_heard=0, position=np.array([0.3, 0.2, 0.9]))
    assert drifted.hold_position_m == first.hold_position_m
    # Another hold cause with the same state keeps the point; a new hold state takes a new one.
    peers = step(monitor, 1.0, peers_heard=0, position=np.array([0.4, 0.2, 0.9]))
    assert peers.causes == (Cause.PEERS_LOST,)
    assert peers.state is SafetyState.HOLD and peers.hold_position_m == first.hold_position_m
    fence = step(monitor, 1.1, position=np.array([1.9, 0.2, 0.9]))
    assert fence.hold_position_m == pytest.approx([1.8, 0.2, 0.9])


def test_estop_lands_now_and_latches_until_reset(monitor):
    decision = step(monitor, 0.0, estop=True)
    assert summary(decision) == (SafetyState.LAND_NOW, Command.LAND, (Cause.ESTOP,))
    for t in (0.1, 10.0, 1000.0):
        assert step(monitor, t).state is SafetyState.LAND_NOW
    monitor.reset()
    assert monitor.state is SafetyState.NOMINAL
    assert step(monitor, 1000.1).state is SafetyState.NOMINAL


def test_reset_with_estop_still_pressed_latches_again(monitor):
    step(monitor, 0.0, estop=True)
    monitor.reset()
    assert step(monitor, 0.1, estop=True).state is SafetyState.LAND_NOW


def test_estop_replaces_a_latched_land_and_nothing_replaces_land_now(monitor):
    step(monitor, 0.0, estimator_diverged=True)
    assert step(monitor, 2.0, estimator_diverged=True).state is SafetyState.LAND
    assert step(monitor, 2.1, estimator_diverged=True, estop=True).state is SafetyState.LAND_NOW
    assert step(monitor, 10.0, estimator_diverged=True).state is SafetyState.LAND_NOW


PRIORITY = [Cause.ESTOP, Cause.ESTIMATOR_DIVERGED, Cause.POSE_LOST, Cause.GEOFENCE, Cause.POLICY, Cause.PEERS_LOST]
STATE_OF_CAUSE = {
    Cause.ESTOP: SafetyState.LAND_NOW,
    Cause.ESTIMATOR_DIVERGED: SafetyState.HOVER,
    Cause.POSE_LOST: SafetyState.HOVER,
    Cause.GEOFENCE: SafetyState.STOP_HOLD,
    Cause.POLICY: SafetyState.HOLD,
    Cause.PEERS_LOST: SafetyState.HOLD,
}


@pytest.mark.parametrize("strongest", range(len(PRIORITY)))
def test_the_strongest_of_coinciding_causes_decides(strongest):
    active = PRIORITY[strongest:]
    changes: dict[str, Any] = {}
    for cause in active:
        changes.update(TRIGGERS[cause])
    if Cause.PEERS_LOST not in active:
        changes["peers_heard"] = 2
    monitor = SafetyMonitor(CONFIG)
    step(monitor, 0.0, **changes)  # starts the peers' silence timer
    decision = step(monitor, 1.0, **changes)
    assert decision.causes == tuple(active)
    assert decision.state is STATE_OF_CAUSE[active[0]]
    assert active[0].value.split("_")[0] in decision.reason.replace(" ", "_")


def test_geofence_is_not_checked_on_a_position_that_is_not_trusted(monitor):
    decision = step(monitor, 0.0, estimator_diverged=True, position=np.array([5.0, 0.0, 1.0]))
    assert decision.state is SafetyState.HOVER
    assert decision.causes == (Cause.ESTIMATOR_DIVERGED, Cause.GEOFENCE)


def test_a_clock_running_backwards_neither_cancels_nor_raises(monitor):
    step(monitor, 5.0, estimator_diverged=True)
    assert step(monitor, 1.0, estimator_diverged=True).state is SafetyState.HOVER
    assert step(monitor, math.nan, estimator_diverged=True).state is SafetyState.HOVER
    assert step(monitor, 7.0, estimator_diverged=True).state is SafetyState.LAND


@pytest.mark.parametrize(
    "changes",
    [
        {"pose_timeout_s": -0.1},
        {"hover_before_land_s": math.nan},
        {"peers_lost_timeout_s": math.inf},
        {"geofence_margin_m": 2.0},
        {"geofence_margin_m": -0.1},
    ],
)
def test_config_rejects_bad_values(changes):
    with pytest.raises(ValueError, match=next(iter(changes))):
        SafetyConfig(**{"geofence": FENCE, **changes})


def test_geofence_rejects_an_empty_box():
    with pytest.raises(ValueError, match="x_min < x_max"):
        Geofence(x_min=1.0, x_max=1.0, y_min=-1.0, y_max=1.0, z_max=2.0)
