"""The fleet file: one YAML file that says which real vehicles fly, how each is reached, where it starts, what
it flies and what preflight must find, for `flightstack fleet ...` (docs/fleet.md, with a commented example).

A fleet differs from the demo's SITL swarm in every way the demo takes for granted: its vehicles are reached
on links the file names (UDP, TCP or a serial radio), start where the file declares, run their onboard
process on the ground station (`local`) or on their own companion computer (`remote`), and may fail to
answer at all. So the file also says what to do then (`on_vehicle_failure`, `min_vehicles`) and when the
ground station is gone (`ground_station_lost`).

Vehicle types carry what vehicles share (profile, policy, PX4 parameters, battery thresholds); the `all:`
type is every type's default, and a vehicle without a type is of type `all`. Positions are world ENU
metres, the frame of the scenario's arena; `origin` places that frame on Earth for the geofence and the
mission PX4 is given. Every error names the file and the dotted key, and what was allowed
(`flightstack.config.ConfigError`).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..baseline import FLOCKING_VARIANTS
from ..config import ConfigError, Section, check_vector, load_yaml_mapping
from ..frames import GeoOrigin, inside_polygon
from ..profile import load_profile
from ..scenario import Scenario, load_scenario

FLEET_VERSION = 1
LINK_SCHEMES = ("udpin", "udpout", "udp", "tcpin", "tcp", "serial")
GF_ACTIONS = ("none", "warning", "hold", "return", "terminate", "land")  # PX4's GF_ACTION values, in order
FAILURE_POLICIES = ("exclude", "abort_all")
GROUND_LOST_ACTIONS = ("finish", "hold", "land")
SWARM_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")  # a Zenoh key part and a certificate name
PX4_PARAM = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")  # PX4 parameter ids: up to 16 characters
_SERIAL = re.compile(r"^serial://(/[^:]+):(\d+)$")
_HOST_PORT = re.compile(r"^(udpin|udpout|udp|tcpin|tcp)://([^:/\s]*):(\d+)$")


@dataclass(frozen=True)
class Link:
    """How the ground station (or the onboard process) reaches a vehicle over MAVLink."""

    url: str
    scheme: str
    host: str  # serial: the device path
    port: int  # serial: the baud rate

    @property
    def mavsdk_url(self) -> str:
        """The URL in MAVSDK 4's form: `udp://` is the older spelling of `udpin://` (listen for the vehicle)."""
        if self.scheme == "serial":
            return self.url
        scheme = "udpin" if self.scheme == "udp" else self.scheme
        return f"{scheme}://{self.host}:{self.port}"


def parse_link(value: Any, source: str, key: str) -> Link:
    if not isinstance(value, str):
        raise ConfigError(source, key, f"must be a link URL string, got {value!r}")
    serial = _SERIAL.match(value)
    if serial:
        baud = int(serial.group(2))
        if baud not in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 3000000):
            raise ConfigError(source, key, f"baud rate {baud} is not a standard rate of a telemetry radio or USB link")
        return Link(value, "serial", serial.group(1), baud)
    found = _HOST_PORT.match(value)
    if not found:
        raise ConfigError(
            source,
            key,
            f"must be udpin://HOST:PORT, udpout://HOST:PORT, udp://, tcpin://, tcp://HOST:PORT or "
            f"serial:///dev/DEVICE:BAUD, got {value!r}",
        )
    scheme, host, port = found.group(1), found.group(2), int(found.group(3))
    if not 1 <= port <= 65535:
        raise ConfigError(source, key, f"port {port} is not in 1..65535")
    if scheme in ("udpout", "tcp") and host in ("", "0.0.0.0"):
        raise ConfigError(source, key, f"{scheme}:// needs the vehicle's address, got {host!r}")
    return Link(value, scheme, host or "0.0.0.0", port)


@dataclass(frozen=True)
class BatteryThresholds:
    min_cell_v: float  # preflight: every cell at least this, resting
    min_remaining: float  # preflight: at least this fraction of the capacity


@dataclass(frozen=True)
class VehicleType:
    name: str
    profile: str
    policy: str  # a flocking variant ("baseline", "chain") or an exported .onnx policy (relative to the file)
    px4_params: dict[str, float]  # PX4 parameters every vehicle of this type must have (checked, or set)
    battery: BatteryThresholds


@dataclass(frozen=True)
class ZenohEndpoints:
    listen: tuple[str, ...]
    connect: tuple[str, ...]


@dataclass(frozen=True)
class FleetVehicle:
    id: int
    type: VehicleType
    enabled: bool
    link: Link  # the ground station's own link to the flight controller (preflight, status, land, e-stop)
    sysid: int
    start_m: tuple[float, float, float]  # declared start position, world ENU
    onboard: str  # "local": the launcher starts its onboard process; "remote": it runs on the drone
    zenoh: ZenohEndpoints
    onboard_link: Link | None = None  # the onboard process's link to the flight controller (its MAVSDK)


@dataclass(frozen=True)
class GroundStationEndpoints:
    """Where the ground station's control session listens, and how the drones reach it; both empty: on
    loopback, at a port chosen when the fleet flies (every onboard process then runs on this computer).
    router: the session is a Zenoh router and every drone joins it as a client, for its mesh too (a fleet
    beyond a peer mesh: one link per drone instead of one per pair; the ground station is then the mesh)."""

    listen: tuple[str, ...]
    address: str | None
    router: bool = False


@dataclass(frozen=True)
class Takeoff:
    """The staged take-off: `stage_size` vehicles at a time, `stage_interval_s` apart, in the file's order."""

    stage_size: int
    stage_interval_s: float


@dataclass(frozen=True)
class Geofence:
    """The fleet's geofence, in world ENU: an inclusion polygon, exclusion circles and a ceiling. Uploaded to
    every vehicle as PX4's own fence before take-off, with `action` as GF_ACTION."""

    polygon_m: tuple[tuple[float, float], ...]
    exclusion_circles_m: tuple[tuple[float, float, float], ...]  # (east, north, radius)
    max_altitude_m: float | None
    action: str

    @property
    def gf_action(self) -> int:
        return GF_ACTIONS.index(self.action)


@dataclass(frozen=True)
class Preflight:
    heartbeat_min_hz: float
    start_tolerance_m: float
    position_variance_max_m2: float
    clock_offset_max_ms: float
    timeout_s: float


@dataclass(frozen=True)
class GroundStationLost:
    action: str  # what each drone does when the ground station is gone: finish, hold or land
    timeout_s: float  # after this long without hearing it


@dataclass(frozen=True)
class Fleet:
    source: str
    sha256: str  # of the file's bytes: a rehearsal is recorded against it
    swarm: str
    credentials: str | None  # a folder made by `flightstack keys init`; None: plain links
    origin: GeoOrigin
    scenario: Scenario
    waypoints_m: tuple[tuple[float, float, float], ...]
    geofence: Geofence
    types: dict[str, VehicleType]
    vehicles: tuple[FleetVehicle, ...]
    preflight: Preflight
    on_vehicle_failure: str
    min_vehicles: int
    ground_station_lost: GroundStationLost
    notes: dict[str, Any] = field(default_factory=dict)
    ground_station: GroundStationEndpoints = GroundStationEndpoints((), None)
    takeoff: Takeoff = Takeoff(2, 2.0)

    @property
    def enabled(self) -> tuple[FleetVehicle, ...]:
        return tuple(v for v in self.vehicles if v.enabled)


def load_fleet(path: str | Path) -> Fleet:
    """Read and validate a fleet file; relative paths in it (credentials, policies, a scenario file) are taken
    from the file's folder."""
    path = Path(path)
    data = load_yaml_mapping(path)
    return parse_fleet(data, path, hashlib.sha256(path.read_bytes()).hexdigest())


def parse_fleet(data: dict[str, Any], source: str | Path, sha256: str = "") -> Fleet:
    source = str(source)
    folder = Path(source).parent
    top = Section(data, source)
    version = top.number("fleet", lo=1, integer=True)
    if version != FLEET_VERSION:
        raise top.error("fleet", f"this launcher reads fleet files of version {FLEET_VERSION}, got {version}")
    swarm = top.string("swarm")
    if not SWARM_NAME.match(swarm):
        raise top.error("swarm", f"must be 1-32 of a-z, 0-9, '_' and '-' (a Zenoh key part), got {swarm!r}")
    credentials = top.raw("credentials", None)
    if credentials is not None:
        if not isinstance(credentials, str):
            raise top.error("credentials", f"must be a folder path, got {credentials!r}")
        credentials = _relative(folder, credentials)
        if not (Path(credentials) / "ground").is_dir():
            raise top.error("credentials", f"{credentials} has no ground/ folder: make it with `flightstack keys init`")
    origin = _origin(top.section("origin"))
    mission = top.section("mission")
    scenario_name = mission.string("scenario")
    scenario_ref = (
        scenario_name
        if "/" not in scenario_name and not scenario_name.endswith((".yaml", ".yml"))
        else (_relative(folder, scenario_name))
    )
    try:
        scenario = load_scenario(scenario_ref)
    except ConfigError as exc:
        raise mission.error("scenario", f"does not load: {exc}") from exc
    waypoints = mission.raw("waypoints_m", None)
    if waypoints is None:
        waypoints_m = scenario.mission.waypoints_m
    else:
        if not isinstance(waypoints, list) or not waypoints:
            raise mission.error("waypoints_m", f"must be a non-empty list of [east, north, up], got {waypoints!r}")
        waypoints_m = tuple(_point(mission, f"waypoints_m[{i}]", w) for i, w in enumerate(waypoints))
    geofence = _geofence(mission.section("geofence", {}), scenario)
    mission.finish()
    types = _types(top.section("types"), folder)
    vehicles = tuple(_vehicle(s, types) for s in top.sections("vehicles"))
    preflight = _preflight(top.section("preflight", {}))
    on_failure = top.string("on_vehicle_failure", "exclude", choices=FAILURE_POLICIES)
    min_vehicles = top.number("min_vehicles", 1, lo=1, integer=True)
    lost = top.section("ground_station_lost", {})
    ground_lost = GroundStationLost(
        lost.string("action", "land", choices=GROUND_LOST_ACTIONS), lost.number("timeout_s", 5.0, lo=0.5, hi=600)
    )
    lost.finish()
    station = top.section("ground_station", {})
    ground_station = GroundStationEndpoints(
        _endpoints(station, "listen"), station.raw("address", None), station.boolean("router", False)
    )
    if ground_station.address is not None:
        _endpoint(station, "address", ground_station.address)
    if bool(ground_station.listen) != (ground_station.address is not None):
        raise station.error(
            "address" if ground_station.listen else "listen", "give both listen and address, or neither"
        )
    station.finish()
    staging = top.section("takeoff", {})
    takeoff = Takeoff(
        staging.number("stage_size", 2, lo=1, hi=64, integer=True),
        staging.number("stage_interval_s", 2.0, lo=0, hi=30),
    )
    staging.finish()
    notes = top.raw("notes", {})
    if not isinstance(notes, dict):
        raise top.error("notes", f"must be a mapping (free text for people), got {type(notes).__name__}")
    top.finish()
    fleet = Fleet(
        source, sha256, swarm, credentials, origin, scenario, waypoints_m, geofence, types, vehicles, preflight,
        on_failure, min_vehicles, ground_lost, notes, ground_station, takeoff,
    )  # fmt: skip
    _check_fleet(fleet, top)
    return fleet


def fleet_summary(fleet: Fleet) -> dict[str, Any]:
    """The resolved fleet as JSON-ready data (`flightstack fleet validate --json`)."""
    return {
        "source": fleet.source,
        "sha256": fleet.sha256,
        "swarm": fleet.swarm,
        "credentials": fleet.credentials,
        "scenario": fleet.scenario.name,
        "waypoints_m": [list(w) for w in fleet.waypoints_m],
        "geofence": {
            "polygon_m": [list(v) for v in fleet.geofence.polygon_m],
            "exclusion_circles_m": [list(c) for c in fleet.geofence.exclusion_circles_m],
            "max_altitude_m": fleet.geofence.max_altitude_m,
            "action": fleet.geofence.action,
        },
        "vehicles": [
            {
                "id": v.id,
                "type": v.type.name,
                "enabled": v.enabled,
                "link": v.link.mavsdk_url,
                "sysid": v.sysid,
                "start_m": list(v.start_m),
                "onboard": v.onboard,
                "onboard_link": None if v.onboard_link is None else v.onboard_link.mavsdk_url,
                "profile": v.type.profile,
                "policy": v.type.policy,
            }
            for v in fleet.vehicles
        ],
        "on_vehicle_failure": fleet.on_vehicle_failure,
        "min_vehicles": fleet.min_vehicles,
        "ground_station_lost": {
            "action": fleet.ground_station_lost.action,
            "timeout_s": fleet.ground_station_lost.timeout_s,
        },
        "ground_station": {
            "listen": list(fleet.ground_station.listen),
            "address": fleet.ground_station.address,
            "router": fleet.ground_station.router,
        },
        "takeoff": {"stage_size": fleet.takeoff.stage_size, "stage_interval_s": fleet.takeoff.stage_interval_s},
    }


def _relative(folder: Path, value: str) -> str:
    path = Path(value).expanduser()
    return str(path if path.is_absolute() else folder / path)


def _point(s: Section, key: str, value: Any) -> tuple[float, float, float]:
    return check_vector(value, 3, s.source, s.key(key))


def _origin(s: Section) -> GeoOrigin:
    origin = GeoOrigin(
        s.number("latitude_deg", lo=-90, hi=90),
        s.number("longitude_deg", lo=-180, hi=180),
        s.number("altitude_m", lo=-500, hi=9000),
    )
    s.finish()
    return origin


def _geofence(s: Section, scenario: Scenario) -> Geofence:
    """The file's fence, or by default the arena's footprint less a margin, with the arena's height."""
    margin = s.number("arena_margin_m", 0.1, lo=0)
    sx, sy = scenario.arena.size_m
    hx, hy = sx / 2 - margin, sy / 2 - margin
    if hx <= 0 or hy <= 0:
        raise s.error("arena_margin_m", f"leaves no room in the {sx:g} x {sy:g} m arena")
    default = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
    polygon = s.raw("polygon_m", default)
    if not isinstance(polygon, list) or len(polygon) < 3:
        raise s.error("polygon_m", f"must be a list of at least 3 [east, north] vertices, got {polygon!r}")
    vertices = tuple(check_vector(v, 2, s.source, s.key(f"polygon_m[{i}]")) for i, v in enumerate(polygon))
    circles = s.raw("exclusion_circles_m", [])
    if not isinstance(circles, list):
        raise s.error("exclusion_circles_m", f"must be a list of [east, north, radius], got {circles!r}")
    exclusions = tuple(check_vector(c, 3, s.source, s.key(f"exclusion_circles_m[{i}]")) for i, c in enumerate(circles))
    for i, (_, _, radius) in enumerate(exclusions):
        if radius <= 0:
            raise s.error(f"exclusion_circles_m[{i}]", f"radius must be > 0, got {radius!r}")
    ceiling = s.raw("max_altitude_m", scenario.arena.height_m)
    if ceiling is not None:
        ceiling = s.number("max_altitude_m", scenario.arena.height_m, lo=0, lo_open=True)
    fence = Geofence(vertices, exclusions, ceiling, s.string("action", "land", choices=GF_ACTIONS))
    s.finish()
    return fence


def _types(s: Section, folder: Path) -> dict[str, VehicleType]:
    if "all" not in s.data:
        raise s.error("all", "required: the defaults of every vehicle type")
    base = s.section("all")
    types = {"all": _type("all", base, None, folder)}
    for name in s.data:
        if name != "all":
            if not re.match(r"^[A-Za-z0-9_-]{1,32}$", str(name)):
                raise s.error(str(name), "a type name is 1-32 of letters, digits, '_' and '-'")
            types[name] = _type(name, s.section(name), types["all"], folder)
    s.finish()
    return types


def _type(name: str, s: Section, base: VehicleType | None, folder: Path) -> VehicleType:
    profile = s.string("profile", base.profile if base else "cf21")
    if s.has("profile") and ("/" in profile or profile.endswith(".yaml")):
        profile = _relative(folder, profile)  # a profile file; a bare name is a shipped profile
    try:
        load_profile(profile)
    except ConfigError as exc:
        raise s.error("profile", f"does not load: {exc}") from exc
    inherited = base is not None and not s.has("policy")
    policy = s.string("policy", base.policy if base else "baseline")
    if policy not in FLOCKING_VARIANTS and not inherited:
        policy = _relative(folder, policy)
        if not Path(policy).is_file():
            raise s.error(
                "policy", f"{policy} is not a file (an exported .onnx policy, or {sorted(FLOCKING_VARIANTS)})"
            )
    params = dict(base.px4_params) if base else {}
    raw = s.section("px4_params", {})
    for key in raw.data:
        if not PX4_PARAM.match(str(key)):
            raise raw.error(str(key), "a PX4 parameter name is up to 16 of A-Z, 0-9 and '_', starting with a letter")
        params[key] = raw.number(key)
    raw.finish()
    battery = s.section("battery", {})
    thresholds = BatteryThresholds(
        battery.number("min_cell_v", base.battery.min_cell_v if base else 3.8, lo=2.5, hi=4.5),
        battery.number("min_remaining", base.battery.min_remaining if base else 0.5, lo=0, hi=1),
    )
    battery.finish()
    s.finish()
    return VehicleType(name, profile, policy, params, thresholds)


def _vehicle(s: Section, types: dict[str, VehicleType]) -> FleetVehicle:
    type_name = s.string("type", "all")
    if type_name not in types:
        raise s.error("type", f"unknown vehicle type {type_name!r}; the file defines {sorted(types)}")
    zenoh = s.section("zenoh", {})
    endpoints = ZenohEndpoints(_endpoints(zenoh, "listen"), _endpoints(zenoh, "connect"))
    zenoh.finish()
    vehicle = FleetVehicle(
        id=s.number("id", lo=0, hi=65535, integer=True),
        type=types[type_name],
        enabled=s.boolean("enabled", True),
        link=parse_link(s.raw("link"), s.source, s.key("link")),
        sysid=s.number("sysid", lo=1, hi=250, integer=True),
        start_m=s.vector("start_m", 3),
        onboard=s.string("onboard", "local", choices=("local", "remote")),
        zenoh=endpoints,
        onboard_link=None
        if not s.has("onboard_link")
        else parse_link(s.raw("onboard_link"), s.source, s.key("onboard_link")),
    )
    s.finish()
    return vehicle


def _endpoints(s: Section, name: str) -> tuple[str, ...]:
    value = s.raw(name, [])
    if not isinstance(value, list) or any(not isinstance(e, str) for e in value):
        raise s.error(name, f"must be a list of Zenoh endpoints such as tcp/10.0.0.2:7447, got {value!r}")
    for i, endpoint in enumerate(value):
        _endpoint(s, f"{name}[{i}]", endpoint)
    return tuple(value)


def _endpoint(s: Section, key: str, endpoint: Any) -> None:
    if not isinstance(endpoint, str) or not re.match(r"^(tcp|udp|tls|quic)/[^\s/]+:\d+$", endpoint):
        raise s.error(key, f"not a Zenoh endpoint (tcp/HOST:PORT, tls/HOST:PORT, ...): {endpoint!r}")


def _preflight(s: Section) -> Preflight:
    preflight = Preflight(
        heartbeat_min_hz=s.number("heartbeat_min_hz", 0.8, lo=0, lo_open=True),
        start_tolerance_m=s.number("start_tolerance_m", 0.3, lo=0, lo_open=True),
        position_variance_max_m2=s.number("position_variance_max_m2", 0.01, lo=0, lo_open=True),
        clock_offset_max_ms=s.number("clock_offset_max_ms", 20.0, lo=0, lo_open=True),
        timeout_s=s.number("timeout_s", 5.0, lo=1, hi=300),
    )
    s.finish()
    return preflight


def _check_fleet(fleet: Fleet, top: Section) -> None:
    """What no single key shows: unique ids, system ids and links; starts apart and inside the fence; enough
    vehicles enabled for `min_vehicles`."""
    seen: dict[str, dict[Any, int]] = {"id": {}, "sysid": {}, "link": {}}
    for k, v in enumerate(fleet.vehicles):
        for what, value in (("id", v.id), ("sysid", v.sysid), ("link", v.link.mavsdk_url)):
            if value in seen[what]:
                raise top.error(f"vehicles[{k}].{what}", f"{value!r} is also vehicles[{seen[what][value]}]'s")
            seen[what][value] = k
    enabled = fleet.enabled
    remote = [k for k, v in enumerate(fleet.vehicles) if v.enabled and v.onboard == "remote"]
    if remote and fleet.ground_station.address is None:
        raise top.error(
            "ground_station", f"vehicles[{remote[0]}] runs its onboard process remotely: give the ground station's "
            "listen endpoints and the address the drones reach it at"
        )  # fmt: skip
    if fleet.ground_station.router and fleet.ground_station_lost.action == "finish":
        raise top.error("ground_station_lost.action", "with ground_station.router, losing the ground station loses "
                        "the mesh: `finish` would fly every drone the route alone; land or hold")  # fmt: skip
    for k, v in enumerate(fleet.vehicles):
        if fleet.ground_station.router and (v.zenoh.listen or v.zenoh.connect):
            raise top.error(f"vehicles[{k}].zenoh", "with ground_station.router the mesh goes through the router: "
                            "leave the vehicles' endpoints out")  # fmt: skip
        if v.enabled and remote and not fleet.ground_station.router and not (v.zenoh.listen or v.zenoh.connect):
            raise top.error(
                f"vehicles[{k}].zenoh", "with remote onboard processes every vehicle names its mesh endpoints"
            )
        if v.onboard_link is not None and v.onboard_link.mavsdk_url == v.link.mavsdk_url:
            raise top.error(f"vehicles[{k}].onboard_link", "must differ from link: a link has one MAVSDK instance")
    if len(enabled) < fleet.min_vehicles:
        raise top.error("min_vehicles", f"{fleet.min_vehicles} needed but only {len(enabled)} vehicles are enabled")
    spacing = fleet.scenario.swarm.spawn.min_separation_m
    for a_index, a in enumerate(enabled):
        if not inside_polygon(a.start_m[:2], fleet.geofence.polygon_m):
            raise top.error(f"vehicles[{fleet.vehicles.index(a)}].start_m", f"{a.start_m} is outside the geofence")
        for b in enabled[a_index + 1 :]:
            if math.dist(a.start_m[:2], b.start_m[:2]) < spacing:
                raise top.error(
                    f"vehicles[{fleet.vehicles.index(b)}].start_m",
                    f"{b.start_m} is within the scenario's {spacing:g} m spawn separation of vehicle {a.id}'s start",
                )
    for i, w in enumerate(fleet.waypoints_m):
        if not inside_polygon(w[:2], fleet.geofence.polygon_m):
            raise top.error(f"mission.waypoints_m[{i}]", f"{w} is outside the geofence")
        if fleet.geofence.max_altitude_m is not None and w[2] > fleet.geofence.max_altitude_m:
            raise top.error(
                f"mission.waypoints_m[{i}]", f"{w} is above the geofence's {fleet.geofence.max_altitude_m} m"
            )


__all__ = [
    "FLEET_VERSION",
    "GF_ACTIONS",
    "Fleet",
    "FleetVehicle",
    "Geofence",
    "Link",
    "VehicleType",
    "fleet_summary",
    "load_fleet",
    "parse_fleet",
    "parse_link",
]
