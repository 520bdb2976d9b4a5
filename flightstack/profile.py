"""Vehicle profiles: the physical constants, controller gains and sensor noise of one airframe.

A profile is a YAML file, shipped as `calibration/profiles/<name>.yaml`, in which every leaf is
`{value: ..., unit: "...", source: "..."}`. On load each unit must equal the unit the field expects, the
value is converted to SI (degrees to radians) and range-checked, and unknown or missing keys are
rejected, so a typo or a unit slip is a `ConfigError` naming the file and the dotted key, never a
silently different vehicle.

The dataclass fields below are the one table of what a profile holds: each field's metadata names its
YAML key, expected unit, kind and allowed range (in the YAML unit).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.config import ConfigError, Section, check_number, check_vector, load_yaml_mapping

DEFAULT_PROFILE = "cf21"

# Units whose values are converted on load; every other unit is already the field's unit.
_TO_SI = {"deg": math.pi / 180.0, "deg/s": math.pi / 180.0}
_SPEC = "profile_param"


@dataclass(frozen=True)
class _Param:
    """How one YAML leaf is read. Bounds are in the YAML unit; `length` 0 means a scalar."""

    key: str
    unit: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    length: int = 0
    integer: bool = False
    choices: tuple[int, ...] | None = None

    def allowed(self) -> str:
        if self.choices is not None:
            what = "one of {" + ", ".join(str(c) for c in self.choices) + "}"
        elif self.lo is None and self.hi is None:
            what = "any finite number"
        else:
            lo = "-inf" if self.lo is None else f"{self.lo:g}"
            hi = "inf" if self.hi is None else f"{self.hi:g}"
            opening = "(" if self.lo_open or self.lo is None else "["
            what = f"{opening}{lo}, {hi}{']' if self.hi is not None else ')'}"
        kind = "integer" if self.integer else "number"
        if self.length:
            what = f"list of {self.length} {kind}s, each {what}"
        elif self.integer:
            what = f"integer in {what}"
        return f"{what} (unit {self.unit!r})"


def _param(
    key: str,
    unit: str,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    length: int = 0,
    integer: bool = False,
    choices: tuple[int, ...] | None = None,
) -> Any:
    spec = _Param(key, unit, lo, hi, lo_open, length, integer, choices)
    return field(metadata={_SPEC: spec})


def _positive(key: str, unit: str, hi: float, **kwargs: Any) -> Any:
    return _param(key, unit, 0.0, hi, lo_open=True, **kwargs)


def _nonnegative(key: str, unit: str, hi: float, **kwargs: Any) -> Any:
    return _param(key, unit, 0.0, hi, **kwargs)


@dataclass(frozen=True)
class Airframe:
    """Rigid body and geometry."""

    mass_kg: float = _positive("mass", "kg", 10.0)
    arm_length_m: float = _positive("arm_length", "m", 1.0)
    inertia_kg_m2: tuple[float, float, float] = _positive("inertia", "kg m^2", 1.0, length=3)
    propeller_radius_m: float = _positive("propeller_radius", "m", 0.5)
    collision_radius_m: float = _positive("collision_radius", "m", 2.0)
    rest_height_m: float = _positive("rest_height", "m", 0.5)


@dataclass(frozen=True)
class Motors:
    """Rotors in Bitcraze order (M1 front-right, M2 back-right, M3 back-left, M4 front-left).

    `angles_rad` are azimuths in body FLU, counter-clockwise from forward; `spin` is +1 where the
    propeller turns counter-clockwise seen from above. The PWM polynomials give per-motor thrust
    a PWM^2 + b PWM + c (CF2.0 in newtons, CF2.1 in grams).
    """

    kf_n_per_rpm2: float = _positive("kf", "N/rpm^2", 1e-6)
    km_nm_per_rpm2: float = _positive("km", "N m/rpm^2", 1e-7)
    thrust_to_weight: float = _param("thrust_to_weight", "1", 1.0, 10.0, lo_open=True)
    min_rpm: float = _nonnegative("min_rpm", "rpm", 1e5)
    time_constant_s: float = _positive("time_constant", "s", 0.5)
    angles_rad: tuple[float, float, float, float] = _param("angles", "deg", -180.0, 180.0, length=4)
    spin: tuple[int, int, int, int] = _param("spin", "1", length=4, integer=True, choices=(-1, 1))
    pwm_to_thrust_cf20_n: tuple[float, float, float] = _param("pwm_to_thrust_cf20", "N", length=3)
    pwm_to_thrust_cf21_g: tuple[float, float, float] = _param("pwm_to_thrust_cf21", "g", length=3)


@dataclass(frozen=True)
class Aerodynamics:
    """Ground effect, rotor drag and downwash, in the form gym-pybullet-drones uses."""

    ground_effect_coefficient: float = _nonnegative("ground_effect_coefficient", "1", 100.0)
    ground_effect_cutoff_m: float = _positive("ground_effect_cutoff", "m", 1.0)
    drag_xy: float = _nonnegative("drag_xy", "N s/(m rad)", 1e-3)
    drag_z: float = _nonnegative("drag_z", "N s/(m rad)", 1e-3)
    downwash_c1_n: float = _nonnegative("downwash_c1", "N", 1e5)
    downwash_c2: float = _nonnegative("downwash_c2", "1", 10.0)
    downwash_c3_m: float = _param("downwash_c3", "m", -1.0, 1.0)
    downwash_max_force_n: float = _positive("downwash_max_force", "N", 100.0)
    downwash_min_dz_m: float = _positive("downwash_min_dz", "m", 5.0)


@dataclass(frozen=True)
class Controller:
    """Gains and limits of the PX4-style cascade: position, velocity, attitude, body rate.

    `thrust_min` and `thrust_max` are fractions of the maximum collective thrust.
    """

    max_velocity_xy_m_s: float = _positive("max_velocity_xy", "m/s", 20.0)
    max_velocity_z_m_s: float = _positive("max_velocity_z", "m/s", 10.0)
    position_p_z: float = _positive("position_p_z", "1/s", 20.0)
    velocity_p_xy: float = _positive("velocity_p_xy", "1/s", 50.0)
    velocity_i_xy: float = _nonnegative("velocity_i_xy", "1/s^2", 50.0)
    velocity_d_xy: float = _nonnegative("velocity_d_xy", "1", 5.0)
    velocity_p_z: float = _positive("velocity_p_z", "1/s", 50.0)
    velocity_i_z: float = _nonnegative("velocity_i_z", "1/s^2", 50.0)
    velocity_d_z: float = _nonnegative("velocity_d_z", "1", 5.0)
    velocity_i_limit_m_s2: float = _nonnegative("velocity_i_limit", "m/s^2", 50.0)
    max_tilt_rad: float = _positive("max_tilt", "deg", 85.0)
    thrust_min: float = _nonnegative("thrust_min", "1", 1.0)
    thrust_max: float = _positive("thrust_max", "1", 1.0)
    attitude_p_rp: float = _positive("attitude_p_rp", "1/s", 50.0)
    attitude_p_yaw: float = _positive("attitude_p_yaw", "1/s", 50.0)
    max_rate_rp_rad_s: float = _positive("max_rate_rp", "deg/s", 2000.0)
    max_rate_yaw_rad_s: float = _positive("max_rate_yaw", "deg/s", 2000.0)
    rate_p_rp: float = _positive("rate_p_rp", "1/s", 500.0)
    rate_i_rp: float = _nonnegative("rate_i_rp", "1/s^2", 500.0)
    rate_d_rp: float = _nonnegative("rate_d_rp", "1", 10.0)
    rate_p_yaw: float = _positive("rate_p_yaw", "1/s", 500.0)
    rate_i_yaw: float = _nonnegative("rate_i_yaw", "1/s^2", 500.0)
    rate_i_limit_rad_s2: float = _nonnegative("rate_i_limit", "rad/s^2", 1000.0)


@dataclass(frozen=True)
class ImuNoise:
    """Gyro (rad/s) and accelerometer (m/s^2) white-noise densities and bias random walks."""

    rate_hz: float = _positive("rate_hz", "Hz", 10_000.0)
    gyro_noise_density: float = _nonnegative("gyro_noise_density", "rad/s/sqrt(Hz)", 0.1)
    gyro_bias_random_walk: float = _nonnegative("gyro_bias_random_walk", "rad/s^2/sqrt(Hz)", 0.1)
    accel_noise_density: float = _nonnegative("accel_noise_density", "m/s^2/sqrt(Hz)", 1.0)
    accel_bias_random_walk: float = _nonnegative("accel_bias_random_walk", "m/s^3/sqrt(Hz)", 1.0)


@dataclass(frozen=True)
class PoseNoise:
    """External pose (Lighthouse, motion capture): rate, 1-sigma noise, delay and loss."""

    rate_hz: float = _positive("rate_hz", "Hz", 1000.0)
    sigma_position_m: float = _nonnegative("sigma_position", "m", 1.0)
    sigma_yaw_rad: float = _nonnegative("sigma_yaw", "rad", 1.0)
    latency_s: float = _nonnegative("latency", "s", 1.0)
    dropout_probability: float = _nonnegative("dropout_probability", "1", 1.0)


@dataclass(frozen=True)
class RangeNoise:
    """One range sensor (downward time-of-flight, UWB two-way ranging): reach and 1-sigma noise."""

    max_range_m: float = _positive("max_range", "m", 100.0)
    sigma_m: float = _nonnegative("sigma", "m", 5.0)


@dataclass(frozen=True)
class RayNoise:
    """`count` horizontal range rays, evenly spaced in azimuth."""

    count: int = _param("count", "1", 1, 360, integer=True)
    max_range_m: float = _positive("max_range", "m", 100.0)
    sigma_m: float = _nonnegative("sigma", "m", 5.0)


@dataclass(frozen=True)
class Sensors:
    """Noise models of the simulated sensors; `range_down` and `uwb` share one form."""

    imu: ImuNoise
    pose: PoseNoise
    range_down: RangeNoise
    rays: RayNoise
    uwb: RangeNoise


@dataclass(frozen=True)
class Battery:
    """LiPo pack; the voltages are per cell.

    The drain model (sim_bullet.sitl.battery) draws `hover_current` when the rotors carry the weight, scaled
    with thrust^1.5 as rotor power is (momentum theory), plus `electronics_current` whenever powered; the
    open-circuit voltage runs through empty, critical, warning and full, the terminal voltage is that minus
    current times `internal_resistance`; `nominal_voltage` converts charge to energy.
    """

    cells: int = _param("cells", "1", 1, 14, integer=True)
    capacity_mah: float = _positive("capacity", "mAh", 1e5)
    full_voltage_v: float = _positive("full_voltage", "V", 5.0)
    nominal_voltage_v: float = _positive("nominal_voltage", "V", 5.0)
    warning_voltage_v: float = _positive("warning_voltage", "V", 5.0)
    critical_voltage_v: float = _positive("critical_voltage", "V", 5.0)
    empty_voltage_v: float = _positive("empty_voltage", "V", 5.0)
    hover_current_a: float = _positive("hover_current", "A", 500.0)
    electronics_current_a: float = _nonnegative("electronics_current", "A", 50.0)
    internal_resistance_ohm: float = _nonnegative("internal_resistance", "ohm", 1.0)


_GRAVITY = _Param("gravity", "m/s^2", 9.7, 9.9)


@dataclass(frozen=True)
class VehicleProfile:
    """One vehicle, all values in SI; `source` is the file it was loaded from."""

    name: str
    description: str
    source: str
    gravity_m_s2: float
    airframe: Airframe
    motors: Motors
    aerodynamics: Aerodynamics
    controller: Controller
    sensors: Sensors
    battery: Battery

    @property
    def weight_n(self) -> float:
        return self.airframe.mass_kg * self.gravity_m_s2

    @property
    def hover_rpm(self) -> float:
        """Rotor speed at which the four rotors together carry the weight."""
        return math.sqrt(self.weight_n / (4.0 * self.motors.kf_n_per_rpm2))

    @property
    def max_rpm(self) -> float:
        return math.sqrt(self.motors.thrust_to_weight * self.weight_n / (4.0 * self.motors.kf_n_per_rpm2))

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust of all four rotors at `max_rpm`."""
        return 4.0 * self.motors.kf_n_per_rpm2 * self.max_rpm**2

    @property
    def motor_positions_m(self) -> np.ndarray:
        """Rotor hubs in body FLU, shape (4, 3), in Bitcraze motor order; a fresh array per call."""
        angles = np.asarray(self.motors.angles_rad)
        return self.airframe.arm_length_m * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)

    def as_dict(self) -> dict[str, Any]:
        """Nested plain dict (lists, no tuples) of the SI values, for a run directory's resolved config."""
        return _plain(asdict(self))


def load_profile(name_or_path: str | Path = DEFAULT_PROFILE) -> VehicleProfile:
    """Load and validate a vehicle profile.

    A bare name (a `str` without "/" and not ending in ".yaml") is a profile shipped in
    `calibration/profiles/`; anything else, and any `Path`, is a file path.
    """
    if isinstance(name_or_path, str) and "/" not in name_or_path and not name_or_path.endswith(".yaml"):
        profiles = resources.files("calibration") / "profiles"
        resource = profiles / f"{name_or_path}.yaml"
        if not resource.is_file():
            shipped = sorted(p.name.removesuffix(".yaml") for p in profiles.iterdir() if p.name.endswith(".yaml"))
            raise ConfigError(name_or_path, "", f"no shipped profile of that name (shipped: {shipped})")
        with resources.as_file(resource) as path:
            return _load(path)
    return _load(Path(name_or_path))


def _load(path: Path) -> VehicleProfile:
    top = Section(load_yaml_mapping(path), path)
    name = top.string("name")
    if not name.strip():
        raise top.error("name", "must be a non-empty string")
    description = top.string("description")
    environment = top.section("environment")
    gravity = _read_param(environment, _GRAVITY)
    environment.finish()
    airframe = _read_group(Airframe, top.section("airframe"))
    motors = _read_group(Motors, top.section("motors"))
    aerodynamics = _read_group(Aerodynamics, top.section("aerodynamics"))
    controller = _read_group(Controller, top.section("controller"))
    sensor_section = top.section("sensors")
    sensors = Sensors(
        imu=_read_group(ImuNoise, sensor_section.section("imu")),
        pose=_read_group(PoseNoise, sensor_section.section("pose")),
        range_down=_read_group(RangeNoise, sensor_section.section("range_down")),
        rays=_read_group(RayNoise, sensor_section.section("rays")),
        uwb=_read_group(RangeNoise, sensor_section.section("uwb")),
    )
    sensor_section.finish()
    battery = _read_group(Battery, top.section("battery"))
    top.finish()
    profile = VehicleProfile(
        name=name,
        description=description,
        source=str(path),
        gravity_m_s2=gravity,
        airframe=airframe,
        motors=motors,
        aerodynamics=aerodynamics,
        controller=controller,
        sensors=sensors,
        battery=battery,
    )
    _check_consistency(profile)
    return profile


def _read_group(cls: type, section: Section) -> Any:
    values = {f.name: _read_param(section, f.metadata[_SPEC]) for f in fields(cls)}
    section.finish()
    return cls(**values)


def _read_param(section: Section, spec: _Param) -> Any:
    """Read one {value, unit, source} leaf: check unit, source, type and range; return the SI value."""
    raw = section.raw(spec.key)
    if not isinstance(raw, dict):
        raise section.error(spec.key, f"must be a mapping with value, unit and source, got {raw!r}")
    leaf = Section(raw, section.source, section.key(spec.key))
    unit = leaf.string("unit")
    if unit != spec.unit:
        raise leaf.error("unit", f"expected unit {spec.unit!r}, got {unit!r}")
    if not leaf.string("source").strip():
        raise leaf.error("source", "must say where the value comes from (or 'assumption: <why>')")
    value = leaf.raw("value")
    leaf.finish()
    try:
        numbers = _check_value(value, spec, leaf.source, leaf.key("value"))
    except ConfigError as exc:
        raise ConfigError(exc.source, exc.key, f"{exc.reason}; allowed: {spec.allowed()}") from None
    factor = _TO_SI.get(spec.unit)
    if factor is not None:
        numbers = tuple(v * factor for v in numbers)
    return numbers if spec.length else numbers[0]


def _check_value(value: Any, spec: _Param, source: str, key: str) -> tuple[Any, ...]:
    bounds: dict[str, Any] = {"lo": spec.lo, "hi": spec.hi, "lo_open": spec.lo_open}
    if not spec.length:
        return (check_number(value, source, key, integer=spec.integer, **bounds),)
    numbers = check_vector(value, spec.length, source, key, **bounds)
    if spec.integer:
        numbers = tuple(check_number(v, source, f"{key}[{i}]", integer=True) for i, v in enumerate(value))
    if spec.choices is not None:
        for i, v in enumerate(numbers):
            if v not in spec.choices:
                raise ConfigError(source, f"{key}[{i}]", f"must be one of {list(spec.choices)}, got {v!r}")
    return numbers


def _check_consistency(profile: VehicleProfile) -> None:
    """Relations between parameters that no single range can express."""
    airframe, motors, controller, battery = (
        profile.airframe,
        profile.motors,
        profile.controller,
        profile.battery,
    )
    ixx, iyy, izz = airframe.inertia_kg_m2
    checks = [
        (
            "motors.spin",
            sum(motors.spin) == 0,
            f"two rotors must turn each way (entries sum to 0), got {list(motors.spin)}",
        ),
        (
            "motors.min_rpm",
            motors.min_rpm < profile.hover_rpm,
            f"must be below the hover rpm {profile.hover_rpm:.0f}, got {motors.min_rpm:g}",
        ),
        (
            "airframe.inertia",
            ixx + iyy >= izz and iyy + izz >= ixx and izz + ixx >= iyy,
            f"principal moments must satisfy the triangle inequality, got {list(airframe.inertia_kg_m2)}",
        ),
        (
            "airframe.collision_radius",
            airframe.collision_radius_m >= airframe.arm_length_m,
            f"must reach the motors (airframe.arm_length {airframe.arm_length_m:g} m), "
            f"got {airframe.collision_radius_m:g}",
        ),
        (
            "controller.thrust_min",
            controller.thrust_min < controller.thrust_max,
            f"must be below controller.thrust_max {controller.thrust_max:g}, got {controller.thrust_min:g}",
        ),
        (
            "battery.warning_voltage",
            battery.full_voltage_v > battery.warning_voltage_v > battery.critical_voltage_v,
            "per-cell voltages must satisfy full > warning > critical, got "
            f"{battery.full_voltage_v:g}, {battery.warning_voltage_v:g}, {battery.critical_voltage_v:g}",
        ),
        (
            "battery.nominal_voltage",
            battery.full_voltage_v > battery.nominal_voltage_v > battery.empty_voltage_v
            and battery.critical_voltage_v > battery.empty_voltage_v,
            "per-cell voltages must satisfy full > nominal > empty and critical > empty, got "
            f"full {battery.full_voltage_v:g}, nominal {battery.nominal_voltage_v:g}, "
            f"critical {battery.critical_voltage_v:g}, empty {battery.empty_voltage_v:g}",
        ),
    ]
    for key, holds, message in checks:
        if not holds:
            raise ConfigError(profile.source, key, message)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
