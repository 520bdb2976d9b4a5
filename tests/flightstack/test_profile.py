"""The shipped Crazyflie 2.1 profile, its derived quantities, and the loader's rejection of bad profiles."""

from __future__ import annotations

import copy
import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from flightstack.config import ConfigError
from flightstack.profile import VehicleProfile, load_profile

URDF_GRAVITY = 9.8  # gym-pybullet-drones' g, which its HOVER_RPM and MAX_RPM are computed with


@pytest.fixture(scope="module")
def profile() -> VehicleProfile:
    return load_profile()


@pytest.fixture(scope="module")
def shipped_data() -> dict[str, Any]:
    text = (resources.files("calibration") / "profiles" / "cf21.yaml").read_text()
    return yaml.safe_load(text)


def test_default_profile_is_the_shipped_cf21(profile: VehicleProfile) -> None:
    assert profile.name == "cf21"
    assert Path(profile.source).name == "cf21.yaml"
    assert profile.description
    assert profile.gravity_m_s2 == 9.81
    assert profile.airframe.mass_kg == 0.027
    assert profile.sensors.rays.count == 12
    assert isinstance(profile.sensors.rays.count, int)
    assert profile.battery.cells == 1


def test_path_and_name_load_the_same_profile(profile: VehicleProfile) -> None:
    by_path = load_profile(Path(profile.source))
    assert by_path == profile
    assert load_profile(profile.source) == profile


def test_unknown_profile_name_lists_the_shipped_ones() -> None:
    with pytest.raises(ConfigError, match=r"no shipped profile.*'cf21'"):
        load_profile("cf99")


def test_hover_and_max_rpm_match_reference(profile: VehicleProfile) -> None:
    # gym-pybullet-drones' cf2x gives about 14,470 hover and 21,700 max rpm (rounded to 10 and 100 rpm),
    # computed with the urdf's g = 9.8. The profile uses g = 9.81, which raises rpm by sqrt(9.81/9.8) - 1 = 0.05 %.
    assert profile.hover_rpm == pytest.approx(14_470, rel=1e-3)
    assert profile.max_rpm == pytest.approx(21_700, rel=1e-3)
    # Undoing the gravity difference must land within the reference's rounding.
    to_urdf_gravity = math.sqrt(URDF_GRAVITY / profile.gravity_m_s2)
    assert profile.hover_rpm * to_urdf_gravity == pytest.approx(14_470, abs=5)
    assert profile.max_rpm * to_urdf_gravity == pytest.approx(21_700, abs=5)
    assert profile.max_rpm / profile.hover_rpm == pytest.approx(math.sqrt(2.25))


def test_thrust_and_weight(profile: VehicleProfile) -> None:
    assert profile.weight_n == pytest.approx(0.027 * 9.81)
    assert profile.max_thrust_n == pytest.approx(2.25 * profile.weight_n)
    hover_thrust = 4 * profile.motors.kf_n_per_rpm2 * profile.hover_rpm**2
    assert hover_thrust == pytest.approx(profile.weight_n)


def test_degrees_are_converted_to_radians(profile: VehicleProfile) -> None:
    assert profile.motors.angles_rad == pytest.approx(np.radians([-45, -135, 135, 45]))
    assert profile.controller.max_tilt_rad == pytest.approx(math.radians(35))
    assert profile.controller.max_rate_rp_rad_s == pytest.approx(math.radians(220))
    assert profile.controller.max_rate_yaw_rad_s == pytest.approx(math.radians(200))
    assert profile.controller.rate_i_limit_rad_s2 == 30.0  # already in rad, left alone


def test_motor_positions_form_an_x_at_arm_length(profile: VehicleProfile) -> None:
    positions = profile.motor_positions_m
    assert positions.shape == (4, 3)
    np.testing.assert_allclose(np.linalg.norm(positions, axis=1), profile.airframe.arm_length_m)
    np.testing.assert_allclose(positions[:, 2], 0.0)
    np.testing.assert_allclose(np.abs(positions[:, 0]), np.abs(positions[:, 1]))
    # Bitcraze order in FLU: M1 front-right, M2 back-right, M3 back-left, M4 front-left.
    expected_signs = np.array([[1, -1], [-1, -1], [-1, 1], [1, 1]])
    np.testing.assert_array_equal(np.sign(positions[:, :2]), expected_signs)


def test_yaw_torques_cancel_at_equal_rotor_speed(profile: VehicleProfile) -> None:
    assert sum(profile.motors.spin) == 0
    # Diagonal rotors turn the same way, so roll and pitch stay balanced when one pair speeds up.
    spin = profile.motors.spin
    assert spin[0] == spin[2] and spin[1] == spin[3]


def test_as_dict_is_plain_si_and_dumps(profile: VehicleProfile) -> None:
    data = profile.as_dict()
    assert data["motors"]["angles_rad"] == pytest.approx(list(np.radians([-45, -135, 135, 45])))
    assert isinstance(data["airframe"]["inertia_kg_m2"], list)
    assert data["sensors"]["uwb"]["max_range_m"] == 10.0
    assert yaml.safe_load(yaml.safe_dump(data)) == data


def test_faithful_copy_loads(tmp_path: Path, shipped_data: dict[str, Any], profile: VehicleProfile) -> None:
    # The bad-profile tests below mutate this copy; it must load unchanged for them to mean anything.
    path = tmp_path / "copy.yaml"
    path.write_text(yaml.safe_dump(shipped_data, allow_unicode=True))
    loaded = load_profile(path)
    assert loaded.source == str(path)
    assert loaded.as_dict() | {"source": ""} == profile.as_dict() | {"source": ""}


def _delete(key: str) -> Any:
    def mutate(data: dict[str, Any]) -> None:
        *parents, leaf = key.split(".")
        for part in parents:
            data = data[part]
        del data[leaf]

    return mutate


def _set(key: str, value: Any) -> Any:
    def mutate(data: dict[str, Any]) -> None:
        *parents, leaf = key.split(".")
        for part in parents:
            data = data[part]
        data[leaf] = value

    return mutate


BAD_PROFILES = [
    # missing keys
    pytest.param(_delete("airframe.mass"), "airframe.mass", "required key is missing", id="missing-leaf"),
    pytest.param(_delete("battery"), "battery", "required key is missing", id="missing-section"),
    pytest.param(_delete("sensors.pose.latency"), "sensors.pose.latency", "missing", id="missing-nested"),
    pytest.param(_delete("motors.kf.source"), "motors.kf.source", "missing", id="missing-source"),
    pytest.param(_delete("name"), "name", "missing", id="missing-name"),
    # unknown keys
    pytest.param(
        _set("airframe.masss", {"value": 1, "unit": "kg", "source": "x"}),
        "airframe.masss",
        "unknown key",
        id="unknown-leaf",
    ),
    pytest.param(_set("extras", {}), "extras", "unknown key", id="unknown-section"),
    pytest.param(_set("sensors.lidar", {}), "sensors.lidar", "unknown key", id="unknown-sensor"),
    pytest.param(_set("motors.kf.note", "hi"), "motors.kf.note", "unknown key", id="unknown-leaf-field"),
    # wrong units
    pytest.param(_set("airframe.mass.unit", "g"), "airframe.mass.unit", "expected unit 'kg'", id="unit-g"),
    pytest.param(_set("motors.angles.unit", "rad"), "motors.angles.unit", "'deg', got 'rad'", id="unit-rad"),
    pytest.param(
        _set("controller.max_rate_rp.unit", "rad/s"),
        "controller.max_rate_rp.unit",
        "expected unit 'deg/s'",
        id="unit-rate",
    ),
    pytest.param(_delete("motors.kf.unit"), "motors.kf.unit", "missing", id="unit-missing"),
    # wrong types
    pytest.param(_set("airframe.mass", 0.027), "airframe.mass", "must be a mapping", id="bare-number"),
    pytest.param(_set("airframe.mass.value", "light"), "airframe.mass.value", "number", id="string-value"),
    pytest.param(_set("battery.cells.value", True), "battery.cells.value", "number", id="bool-value"),
    pytest.param(_set("sensors.rays.count.value", 12.5), "sensors.rays.count.value", "integer", id="float-count"),
    pytest.param(
        _set("airframe.inertia.value", [1e-5, 1e-5]), "airframe.inertia.value", "list of 3", id="short-vector"
    ),
    pytest.param(_set("motors.kf.source", ""), "motors.kf.source", "where the value comes from", id="empty-source"),
    pytest.param(_set("motors.kf.source", 3), "motors.kf.source", "must be a string", id="source-not-string"),
    pytest.param(_set("name", ""), "name", "non-empty", id="empty-name"),
    # out of range
    pytest.param(_set("airframe.mass.value", -0.1), "airframe.mass.value", "(0, 10]", id="negative-mass"),
    pytest.param(_set("airframe.mass.value", 27), "airframe.mass.value", "<= 10", id="mass-in-grams"),
    pytest.param(_set("environment.gravity.value", 98.1), "environment.gravity.value", "9.9", id="gravity"),
    pytest.param(_set("motors.time_constant.value", 0.6), "motors.time_constant.value", "<= 0.5", id="time-constant"),
    pytest.param(
        _set("sensors.pose.dropout_probability.value", 1.5),
        "sensors.pose.dropout_probability.value",
        "[0, 1]",
        id="probability",
    ),
    pytest.param(_set("motors.angles.value", [-45, -135, 135, 200]), "motors.angles.value[3]", "180", id="angle"),
    pytest.param(_set("motors.thrust_to_weight.value", 0.9), "motors.thrust_to_weight.value", "> 1", id="cannot-hover"),
    pytest.param(_set("controller.thrust_min.value", 0.96), "controller.thrust_min", "thrust_max", id="thrust-order"),
    pytest.param(_set("battery.warning_voltage.value", 3.6), "battery.warning_voltage", "critical", id="voltage-order"),
    pytest.param(_set("airframe.inertia.value", [1e-5, 1e-5, 3e-5]), "airframe.inertia", "triangle", id="inertia"),
    pytest.param(
        _set("airframe.collision_radius.value", 0.02),
        "airframe.collision_radius",
        "arm_length",
        id="collision",
    ),
    pytest.param(_set("motors.min_rpm.value", 15_000), "motors.min_rpm", "hover rpm", id="min-rpm"),
    # bad spin sets
    pytest.param(_set("motors.spin.value", [1, 1, 1, 1]), "motors.spin", "sum to 0", id="spin-all-ccw"),
    pytest.param(_set("motors.spin.value", [1, -1, 0, 0]), "motors.spin.value[2]", "one of", id="spin-zero"),
    pytest.param(_set("motors.spin.value", [2, -2, 1, -1]), "motors.spin.value[0]", "one of", id="spin-two"),
    pytest.param(_set("motors.spin.value", [1.0, -1, 1, -1]), "motors.spin.value[0]", "integer", id="spin-float"),
    pytest.param(_set("motors.spin.value", [1, -1, 1]), "motors.spin.value", "list of 4", id="spin-three"),
]


@pytest.mark.parametrize(("mutate", "key", "reason"), BAD_PROFILES)
def test_bad_profile_is_rejected_naming_file_and_key(
    tmp_path: Path, shipped_data: dict[str, Any], mutate: Any, key: str, reason: str
) -> None:
    data = copy.deepcopy(shipped_data)
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, allow_unicode=True))
    with pytest.raises(ConfigError) as caught:
        load_profile(path)
    error = caught.value
    assert error.source == str(path)
    assert error.key.startswith(key)
    assert str(path) in str(error)
    assert key in str(error)
    assert reason in error.reason


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        pytest.param("name: cf21\nairframe: [1, 2\n", "not valid YAML", id="unclosed-list"),
        pytest.param("name: cf21\n\tairframe: {}\n", "not valid YAML", id="tab-indent"),
        pytest.param("- just\n- a list\n", "top level must be a mapping", id="not-a-mapping"),
        pytest.param("", "top level must be a mapping", id="empty-file"),
    ],
)
def test_malformed_yaml_is_rejected_naming_file(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "malformed.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_profile(path)
    assert str(path) in str(caught.value)
    assert caught.value.key == "<top level>"
    assert reason in caught.value.reason


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "absent.yaml"
    with pytest.raises(ConfigError, match="cannot read file") as caught:
        load_profile(path)
    assert str(path) in str(caught.value)
