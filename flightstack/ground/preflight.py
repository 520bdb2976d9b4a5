"""Preflight of a fleet (`flightstack fleet check`): every vehicle's link, health, battery, estimator, pose,
PX4 parameters and geofence checked against the fleet file, all vehicles at once, each check with its
value, its threshold and a verdict; then who may fly, by the file's `on_vehicle_failure` and `min_vehicles`.

Each vehicle gets its own MAVSDK instance on its own link (`FleetVehicle.link`), so a vehicle that never
answers costs its own timeout and nobody else's, and a fleet is checked in the time of its slowest
vehicle. What a check needs that this ground station cannot see from MAVLink alone (the onboard process's
clock offset, the Zenoh mesh) is reported `skip` with the reason, never `pass`.

The policy is checked once per vehicle type: the type's policy must load for the swarm that would fly (its
observation slots and size fit the number of vehicles), as the onboard process will load it.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..brief import action_spec, observation_spec, zone_radii
from ..config import ConfigError
from ..frames import ned_to_enu
from ..policy_runtime import load_policy
from ..profile import load_profile
from .fleet import Fleet, FleetVehicle
from .fleet_ops import connected

SAMPLE_S = 2.2  # how long link rate, position spread and pose are sampled: three beats of a 1 Hz heartbeat
PARAM_RTOL = 1e-4
GEOFENCE_TOL_DEG = 2e-7  # about 2 cm: what degE7 rounding leaves
PASS, FAIL, SKIP = "pass", "fail", "skip"


@dataclass
class Check:
    name: str
    value: str
    threshold: str
    verdict: str  # pass, fail or skip


@dataclass
class VehicleReport:
    id: int
    link: str
    checks: list[Check] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def passed(self) -> bool:
        return all(c.verdict != FAIL for c in self.checks)

    @property
    def failures(self) -> list[str]:
        return [f"{c.name}: {c.value} (needs {c.threshold})" for c in self.checks if c.verdict == FAIL]


@dataclass
class PreflightReport:
    sha256: str
    vehicles: list[VehicleReport]
    fleet_checks: list[Check]
    flying: list[int]
    excluded: dict[int, str]
    go: bool
    reason: str
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        for report, row in zip(self.vehicles, data["vehicles"], strict=True):
            row["passed"] = report.passed
        return data


def geofence_points(fleet: Fleet) -> tuple[list[tuple[float, float]], list[tuple[float, float, float]]]:
    """The fleet's geofence in latitude and longitude: the polygon's vertices and the exclusion circles
    (lat, lon, radius m), as PX4 is given them."""
    polygon = [_to_global(fleet, east, north) for east, north in fleet.geofence.polygon_m]
    circles = [(*_to_global(fleet, e, n), r) for e, n, r in fleet.geofence.exclusion_circles_m]
    return polygon, circles


def _to_global(fleet: Fleet, east: float, north: float) -> tuple[float, float]:
    lat, lon, _ = fleet.origin.to_global(np.array([east, north, 0.0]))
    return lat, lon


def check_policies(fleet: Fleet, flying: int) -> list[Check]:
    """Each vehicle type's policy against the observation the onboard processes build: the scenario's, whose
    neighbour slots are fixed by the swarm it was written for (fewer neighbours are padded, more keep the
    nearest), so a policy fits whether 4 or 16 vehicles fly."""
    scenario = fleet.scenario
    checks = []
    for name, vehicle_type in sorted(fleet.types.items()):
        if not any(v.type is vehicle_type for v in fleet.enabled):
            continue
        profile = load_profile(vehicle_type.profile)
        obs, action = observation_spec(scenario, profile), action_spec(scenario)
        zones = zone_radii(scenario)
        try:
            load_policy(vehicle_type.policy, obs, action, zones, argument=f"types.{name}.policy")
            verdict, value = PASS, vehicle_type.policy
        except ConfigError as exc:
            verdict, value = FAIL, exc.reason
        fits = f"{obs.neighbour_slots} neighbour slots, {obs.size} inputs; {flying} vehicles fly"
        checks.append(Check(f"policy ({name})", value, fits, verdict))
    return checks


async def check_vehicle(
    fleet: Fleet,
    vehicle: FleetVehicle,
    *,
    set_params: bool = False,
    upload_geofence: bool = False,
    timeout_s: float | None = None,
) -> VehicleReport:
    """Every MAVLink check of one vehicle; a link that does not answer within the preflight timeout fails
    the link check and skips the rest."""
    started = time.monotonic()
    report = VehicleReport(vehicle.id, vehicle.link.mavsdk_url)
    timeout = fleet.preflight.timeout_s if timeout_s is None else timeout_s
    async with connected(vehicle, timeout) as system:
        if system is None:
            report.checks.append(Check("link", f"no autopilot within {timeout:g} s", "a heartbeat", FAIL))
            _skip_rest(report, "no link")
        else:
            await _checks(fleet, vehicle, system, report, set_params, upload_geofence)
    report.elapsed_s = time.monotonic() - started
    return report


_LATER = ("heartbeat", "health", "battery", "estimator", "pose", "parameters", "geofence")


def _skip_rest(report: VehicleReport, why: str) -> None:
    for name in _LATER:
        report.checks.append(Check(name, why, "", SKIP))
    _skip_onboard(report)


def _skip_onboard(report: VehicleReport) -> None:
    report.checks.append(Check("clock offset", "needs the onboard process", "", SKIP))
    report.checks.append(Check("zenoh mesh", "needs the onboard processes", "", SKIP))


async def _checks(fleet, vehicle, system, report, set_params, upload_geofence) -> None:
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    telemetry, param = TelemetryAsync(system), ParamAsync(system)
    report.checks.append(Check("link", "autopilot found", "a heartbeat", PASS))
    p = fleet.preflight
    beats, positions = await asyncio.gather(
        _arrivals(MavlinkDirectAsync(system).subscribe_message("HEARTBEAT"), SAMPLE_S),
        _collect(telemetry.subscribe_position_velocity_ned(), SAMPLE_S),
    )
    rate = (len(beats) - 1) / (beats[-1] - beats[0]) if len(beats) >= 2 and beats[-1] > beats[0] else 0.0
    report.checks.append(
        Check("heartbeat", f"{rate:.2f} Hz", f">= {p.heartbeat_min_hz:g} Hz", _verdict(rate >= p.heartbeat_min_hz))
    )
    health = await telemetry.health()
    healthy = health.is_local_position_ok and health.is_armable
    position = "ok" if health.is_local_position_ok else "NOT ok"
    value = f"local position {position}, {'armable' if health.is_armable else 'NOT armable'}"
    report.checks.append(Check("health", value, "local position ok, armable", _verdict(healthy)))
    await _battery(vehicle, telemetry, param, report)
    _estimator_and_pose(fleet, vehicle, positions, report)
    await _parameters(vehicle, param, report, set_params, fleet)
    await _geofence(fleet, system, param, report, upload_geofence)
    _skip_onboard(report)


async def _arrivals(stream, seconds: float) -> list[float]:
    """When each message of `stream` arrived over `seconds`: a rate from the intervals, not from a count
    that a window's edges can shift by one."""
    times: list[float] = []
    deadline = time.monotonic() + seconds
    try:
        while (left := deadline - time.monotonic()) > 0:
            await asyncio.wait_for(anext(stream), left)
            times.append(time.monotonic())
    except TimeoutError:
        pass
    finally:
        await stream.aclose()
    return times


async def _collect(stream, seconds: float) -> list[np.ndarray]:
    samples: list[np.ndarray] = []
    deadline = time.monotonic() + seconds
    try:
        while (left := deadline - time.monotonic()) > 0:
            pv = await asyncio.wait_for(anext(stream), left)
            p = pv.position
            samples.append(ned_to_enu(np.array([p.north_m, p.east_m, p.down_m])))
    except TimeoutError:
        pass
    finally:
        await stream.aclose()
    return samples


async def _battery(vehicle, telemetry, param, report) -> None:
    thresholds = vehicle.type.battery
    battery = await telemetry.battery()
    try:
        cells = await param.get_param_int("BAT_N_CELLS")
    except Exception:  # a vehicle without the parameter: the profile's cell count
        cells = load_profile(vehicle.type.profile).battery.cells
    cell_v = battery.voltage_v / max(cells, 1)
    remaining = battery.remaining_percent / 100.0
    ok = cell_v >= thresholds.min_cell_v and remaining >= thresholds.min_remaining
    value = f"{cell_v:.2f} V/cell, {remaining:.0%}"
    threshold = f">= {thresholds.min_cell_v:g} V/cell, >= {thresholds.min_remaining:.0%}"
    report.checks.append(Check("battery", value, threshold, _verdict(ok)))


def _estimator_and_pose(fleet, vehicle, positions, report) -> None:
    p = fleet.preflight
    if len(positions) < 3:
        report.checks.append(Check("estimator", f"{len(positions)} position samples", ">= 3 in the window", FAIL))
        report.checks.append(Check("pose", "no position", f"within {p.start_tolerance_m:g} m of the start", FAIL))
        return
    samples = np.array(positions)
    variance = float(samples.var(axis=0).sum())
    ok = variance <= p.position_variance_max_m2
    report.checks.append(
        Check(
            "estimator", f"position variance {variance:.2e} m^2", f"<= {p.position_variance_max_m2:g} m^2", _verdict(ok)
        )
    )
    mean = samples.mean(axis=0)
    off = float(math.dist(mean[:2], vehicle.start_m[:2]))
    value = f"({mean[0]:.2f}, {mean[1]:.2f}), {off:.2f} m from the start"
    report.checks.append(Check("pose", value, f"<= {p.start_tolerance_m:g} m", _verdict(off <= p.start_tolerance_m)))


async def _parameters(vehicle, param, report, set_params: bool, fleet) -> None:
    wanted = dict(vehicle.type.px4_params)
    wanted["GF_ACTION"] = float(fleet.geofence.gf_action)
    wrong = []
    for name, value in sorted(wanted.items()):
        have = await _get_param(param, name)
        if have is not None and math.isclose(have, value, rel_tol=PARAM_RTOL, abs_tol=1e-6):
            continue
        if set_params and have is not None:
            await _set_param(param, name, value, is_int=float(have).is_integer() and float(value).is_integer())
            have = await _get_param(param, name)
            if have is not None and math.isclose(have, value, rel_tol=PARAM_RTOL, abs_tol=1e-6):
                continue
        wrong.append(f"{name}={'missing' if have is None else f'{have:g}'}")
    value = "all match" if not wrong else ", ".join(wrong)
    report.checks.append(Check("parameters", value, f"{len(wanted)} as the file says", _verdict(not wrong)))


async def _get_param(param, name: str) -> float | None:
    for getter in (param.get_param_float, param.get_param_int):
        try:
            return float(await getter(name))
        except Exception:  # the wrong type for this parameter (ParamError WRONG_TYPE), or no such parameter
            continue
    return None


async def _set_param(param, name: str, value: float, is_int: bool) -> None:
    try:
        if is_int:
            await param.set_param_int(name, int(value))
        else:
            await param.set_param_float(name, float(value))
    except Exception:  # the other type: try it, the check reads the value back either way
        if is_int:
            await param.set_param_float(name, float(value))
        else:
            await param.set_param_int(name, int(value))


async def _geofence(fleet, system, param, report, upload: bool) -> None:
    from mavsdk.asyncio.plugins.geofence import Circle, FenceType, GeofenceAsync, GeofenceData, Point, Polygon

    geofence = GeofenceAsync(system)
    polygon, circles = geofence_points(fleet)
    if upload:
        data = GeofenceData(
            [Polygon([Point(lat, lon) for lat, lon in polygon], FenceType.INCLUSION)],
            [Circle(Point(lat, lon), radius, FenceType.EXCLUSION) for lat, lon, radius in circles],
        )
        await geofence.upload_geofence(data)
    try:
        got = await geofence.download_geofence()
    except Exception as exc:  # a vehicle without the fence protocol
        report.checks.append(Check("geofence", f"download failed ({exc})", "equal to the file's", FAIL))
        return
    why = _fence_difference(got, polygon, circles)
    value = "equal to the file's" if why is None else why
    report.checks.append(
        Check("geofence", value, f"{len(polygon)} vertices, {len(circles)} circles", _verdict(why is None))
    )


def _fence_difference(got, polygon, circles) -> str | None:
    from mavsdk.asyncio.plugins.geofence import FenceType

    inclusions = [p for p in got.polygons if p.fence_type == FenceType.INCLUSION]
    if len(inclusions) != 1 or len(got.polygons) != 1:
        return f"{len(got.polygons)} polygons on the vehicle, the file has 1 inclusion polygon"
    points = [(pt.latitude_deg, pt.longitude_deg) for pt in inclusions[0].points]
    if len(points) != len(polygon) or any(
        abs(a[0] - b[0]) > GEOFENCE_TOL_DEG or abs(a[1] - b[1]) > GEOFENCE_TOL_DEG
        for a, b in zip(points, polygon, strict=True)
    ):
        return "the polygon differs from the file's"
    vehicle_circles = [c for c in got.circles if c.fence_type == FenceType.EXCLUSION]
    if len(vehicle_circles) != len(circles) or len(got.circles) != len(circles):
        return f"{len(got.circles)} circles on the vehicle, the file has {len(circles)}"
    for c, (lat, lon, radius) in zip(vehicle_circles, circles, strict=True):
        if abs(c.point.latitude_deg - lat) > GEOFENCE_TOL_DEG or abs(c.point.longitude_deg - lon) > GEOFENCE_TOL_DEG:
            return "a circle differs from the file's"
        if abs(c.radius - radius) > 1e-3:
            return "a circle's radius differs from the file's"
    return None


def _verdict(ok: bool) -> str:
    return PASS if ok else FAIL


async def preflight(
    fleet: Fleet,
    *,
    set_params: bool = False,
    upload_geofence: bool = False,
    progress: Callable[[str], None] = print,
) -> PreflightReport:
    """Every enabled vehicle checked at once; a line through `progress` as each finishes; who may fly."""
    started = time.monotonic()
    vehicles = fleet.enabled

    async def one(vehicle: FleetVehicle) -> VehicleReport:
        report = await check_vehicle(fleet, vehicle, set_params=set_params, upload_geofence=upload_geofence)
        verdict = "passed" if report.passed else "FAILED: " + "; ".join(report.failures)
        checked = sum(c.verdict != SKIP for c in report.checks)
        progress(f"vehicle {vehicle.id}: {checked} checks in {report.elapsed_s:.1f} s, {verdict}")
        return report

    reports = list(await asyncio.gather(*(one(v) for v in vehicles)))
    return decide(fleet, reports, time.monotonic() - started)


def decide(fleet: Fleet, reports: list[VehicleReport], elapsed_s: float = 0.0) -> PreflightReport:
    """Who flies, from every vehicle's checks and the fleet-wide policy check, as the file says."""
    passed = [r.id for r in reports if r.passed]
    fleet_checks = check_policies(fleet, len(passed))
    excluded = {r.id: "; ".join(r.failures) for r in reports if not r.passed}
    if any(c.verdict == FAIL for c in fleet_checks):
        go, reason = False, "a policy does not fit the swarm that would fly"
    elif excluded and fleet.on_vehicle_failure == "abort_all":
        go, reason = False, f"on_vehicle_failure is abort_all and {len(excluded)} vehicles failed"
    elif len(passed) < fleet.min_vehicles:
        go, reason = False, f"{len(passed)} vehicles passed, min_vehicles is {fleet.min_vehicles}"
    else:
        go, reason = True, f"{len(passed)} of {len(reports)} vehicles fly"
        if excluded:
            reason += f", {len(excluded)} excluded"
    flying = passed if go else []
    return PreflightReport(fleet.sha256, reports, fleet_checks, flying, excluded, go, reason, elapsed_s)


def format_report(report: PreflightReport) -> str:
    """The checks as a table per vehicle, then the decision."""
    lines = []
    for vehicle in report.vehicles:
        lines.append(f"vehicle {vehicle.id} ({vehicle.link}): {'passed' if vehicle.passed else 'FAILED'}")
        for c in vehicle.checks:
            lines.append(f"  {c.verdict:<4}  {c.name:<12} {c.value:<48} {c.threshold}")
    for c in report.fleet_checks:
        lines.append(f"fleet: {c.verdict:<4}  {c.name} {c.value} ({c.threshold})")
    verdict = "GO" if report.go else "NO GO"
    lines.append(f"{verdict}: {report.reason} (preflight {report.elapsed_s:.1f} s)")
    return "\n".join(lines)


__all__ = [
    "Check",
    "PreflightReport",
    "VehicleReport",
    "check_vehicle",
    "format_report",
    "geofence_points",
    "preflight",
]
