"""SITL parts without sockets: frames, PX4 mode packing, parameters, battery, the commander's rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.config import ConfigError
from flightstack.profile import load_profile
from sim_bullet.sitl import frames
from sim_bullet.sitl.battery import BatteryModel
from sim_bullet.sitl.params import INT32, REAL32, ParamStore, decode_value, default_params, encode_value
from sim_bullet.sitl.px4_modes import (
    ACCEPTED,
    DENIED,
    Commander,
    Mode,
    OffboardSetpoint,
    VehicleState,
    mode_from_custom,
    mode_from_main_sub,
)


@pytest.fixture(scope="module")
def profile():
    return load_profile("cf21")


def test_world_and_body_frames():
    enu = np.array([1.0, 2.0, 3.0])  # 1 m east, 2 m north, 3 m up
    assert frames.enu_to_ned(enu).tolist() == [2.0, 1.0, -3.0]
    assert frames.ned_to_enu(frames.enu_to_ned(enu)).tolist() == enu.tolist()
    assert frames.flu_to_frd([1.0, 2.0, 3.0]).tolist() == [1.0, -2.0, -3.0]
    assert frames.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east = heading 90 deg
    assert frames.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north = heading 0
    # forward at 1 m/s while facing north (ENU yaw pi/2) is +y ENU
    assert frames.body_yaw_velocity_to_enu(np.array([1.0, 0.0, 0.0]), math.pi / 2) == pytest.approx([0, 1, 0])
    assert frames.body_yaw_velocity_to_enu(np.array([0.0, 1.0, 0.0]), 0.0) == pytest.approx([0, -1, 0])  # right


def test_quaternion_conversion_matches_euler_angles():
    level_east = np.array([0.0, 0.0, 0.0, 1.0])  # FLU aligned with ENU: nose east
    roll, pitch, yaw = frames.euler_from_wxyz(frames.quat_enu_flu_to_ned_frd(level_east))
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert yaw == pytest.approx(math.pi / 2)
    # nose up by 0.2 rad (a pitch about FLU y, counter-clockwise = nose down in FLU; so use -0.2)
    q = np.array([0.0, math.sin(-0.1), 0.0, math.cos(-0.1)])
    roll, pitch, yaw = frames.euler_from_wxyz(frames.quat_enu_flu_to_ned_frd(q))
    assert pitch == pytest.approx(0.2)
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        back = frames.quat_ned_frd_to_enu_flu(frames.quat_enu_flu_to_ned_frd(q))
        assert abs(abs(float(np.dot(back, q))) - 1.0) < 1e-9


def test_px4_custom_mode_packing():
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.AUTO_TAKEOFF.custom_mode == 4 << 16 | 2 << 24
    for mode in Mode:
        assert mode_from_custom(mode.custom_mode) is mode
        assert mode_from_main_sub(*mode.value) is mode
    assert mode_from_main_sub(6, 3) is Mode.OFFBOARD  # sub mode ignored outside AUTO
    assert mode_from_main_sub(9, 0) is None


def test_params_encode_ints_bytewise(profile):
    assert decode_value(encode_value(7, INT32), INT32) == 7
    assert encode_value(1.5, REAL32) == 1.5
    store = ParamStore(default_params(profile, 3), {"MIS_TAKEOFF_ALT": 1.7})
    assert store.get("MIS_TAKEOFF_ALT") == pytest.approx(1.7)
    assert store.get("MAV_SYS_ID") == 3
    assert store.set("MPC_XY_VEL_MAX", 100.0) and store.get("MPC_XY_VEL_MAX") == profile.controller.max_velocity_xy_m_s
    assert not store.set("COM_OF_LOSS_T", math.nan)


@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"NOT_A_PARAM": 1}, "unknown SITL parameter"),
        ({"MPC_XY_P": "abc"}, "must be a finite number"),
        ({"MPC_XY_P": True}, "must be a finite number"),
        ({"MPC_XY_P": math.inf}, "must be a finite number"),
        ({"MPC_XY_P": 50.0}, r"must be in \[0, 2\]"),
        ({"BAT_N_CELLS": 1.5}, "must be an integer"),
    ],
)
def test_parameter_defaults_are_refused_naming_the_parameter_not_clamped(profile, overrides, reason):
    """A default is what the user typed: out of range is an error (a ground station's PARAM_SET is clamped)."""
    with pytest.raises(ConfigError, match=reason) as caught:
        ParamStore(default_params(profile, 1), overrides)
    assert caught.value.key == next(iter(overrides))


def test_battery_drains_with_thrust(profile):
    battery = BatteryModel(profile, 3)
    weight = profile.weight_n
    for _ in range(600):  # 60 s
        battery.step(0.1, np.array([0.0, weight, 1.5 * weight]), np.array([False, True, True]))
    idle, hover, heavy = battery.soc
    assert idle > hover > heavy
    hover_used_mah = battery.consumed_mah[1]
    assert hover_used_mah == pytest.approx((profile.battery.hover_current_a + 0.05) * 60 / 3.6, rel=0.02)
    assert battery.voltage_v[2] < battery.voltage_v[1] < battery.voltage_v[0] <= profile.battery.full_voltage_v
    battery.soc[:] = 0.05
    assert battery.critical.all() and battery.low.all()


def _state(z: float = 0.015, alive: bool = True, vz: float = 0.0, rest: float = 0.015) -> VehicleState:
    return VehicleState(np.array([0.0, 0.0, z]), np.array([0.0, 0.0, vz]), 0.0, 0.0, z - rest, alive, False)


def _commander(profile, **params) -> Commander:
    return Commander(ParamStore(default_params(profile, 1), params), np.array([0.0, 0.0, 0.015]), 0.0, 3.0)


def test_offboard_needs_a_stream_first_and_fails_safe_after_loss(profile):
    c = _commander(profile, COM_OF_LOSS_T=0.5)
    c.update(0.0, _state())
    assert c.set_mode(Mode.OFFBOARD)[0] == DENIED  # no setpoint yet
    setpoint = OffboardSetpoint(None, np.array([0.0, 0.0, 0.5]), None, None)
    c.offboard_setpoint(setpoint)
    c.update(0.6, _state())
    assert c.set_mode(Mode.OFFBOARD)[0] == DENIED  # the stream is stale (newest setpoint older than 0.5 s)
    for k in range(3):
        c.now_s = 0.6 + 0.05 * k
        c.offboard_setpoint(setpoint)
    assert c.set_mode(Mode.OFFBOARD)[0] == ACCEPTED
    assert c.arm()[0] == ACCEPTED
    guidance = c.update(0.8, _state())
    assert guidance.motors_on and guidance.velocity_m_s[2] == pytest.approx(0.5)
    c.update(1.2, _state(0.5))
    assert c.mode is Mode.OFFBOARD
    c.update(1.3, _state(0.6))  # newest setpoint at 0.7 s, loss time 0.5 s
    assert c.mode is Mode.AUTO_LOITER and c.failsafe == "offboard lost"
    assert any("Failsafe" in text for _, text in c.messages)


def test_offboard_loss_action_land(profile):
    c = _commander(profile, COM_OF_LOSS_T=0.2, COM_OBL_RC_ACT=4)
    c.update(0.0, _state())
    for t in (0.0, 0.05):
        c.now_s = t
        c.offboard_setpoint(OffboardSetpoint(None, np.zeros(3), None, None))
    assert c.set_mode(Mode.OFFBOARD)[0] == ACCEPTED
    c.update(1.0, _state(1.0))
    assert c.mode is Mode.AUTO_LAND


def test_arming_checks_takeoff_and_auto_disarm(profile):
    c = _commander(profile, COM_DISARM_PRFLT=2.0)
    assert c.takeoff()[0] == DENIED  # not armed
    c.update(0.0, _state(alive=False))
    result, reason = c.arm()
    assert result == DENIED and "crashed" in reason
    c = _commander(profile, COM_DISARM_PRFLT=2.0)
    c.update(0.0, _state())
    assert c.set_mode(Mode.MANUAL)[0] == DENIED  # no RC
    assert c.arm()[0] == ACCEPTED
    c.update(2.5, _state())
    assert not c.armed  # no takeoff within COM_DISARM_PRFLT
    assert c.arm()[0] == ACCEPTED
    assert c.takeoff()[0] == ACCEPTED and c.mode is Mode.AUTO_TAKEOFF
    guidance = c.update(2.6, _state())
    assert guidance.velocity_m_s[2] == pytest.approx(c.params.get("MPC_TKO_SPEED"))
    c.update(3.0, _state(0.5, vz=0.5))
    assert c.disarm()[0] == DENIED  # in the air
    assert c.landed_state == mavlink2.MAV_LANDED_STATE_TAKEOFF
    c.update(5.0, _state(1.02))
    assert c.mode is Mode.AUTO_LOITER  # takeoff done: hold
    c.land()
    assert c.update(5.1, _state(0.5, vz=-0.4)).velocity_m_s[2] == pytest.approx(-c.params.get("MPC_LAND_SPEED"))
    for t in np.arange(6.0, 9.0, 0.05):
        c.update(float(t), _state())
    assert c.landed and not c.armed  # landed, then disarmed after COM_DISARM_LAND


def test_offboard_mixed_mask_velocity_xy_with_altitude(profile):
    c = _commander(profile)
    c.update(0.0, _state())
    c.offboard_setpoint(OffboardSetpoint(np.array([np.nan, np.nan, 1.0]), np.array([0.3, -0.2, np.nan]), None, None))
    assert c.set_mode(Mode.OFFBOARD)[0] == ACCEPTED and c.arm()[0] == ACCEPTED
    guidance = c.update(0.1, _state(0.6))
    expected_vz = c.params.get("MPC_Z_P") * (1.0 - 0.6)
    assert guidance.velocity_m_s == pytest.approx([0.3, -0.2, expected_vz])
