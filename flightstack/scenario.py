"""Scenario files (docs/architecture.md, Scenario file and mission brief): arena, swarm, sensors, physics
switches, mission, episode.

A scenario is read once into frozen dataclasses; every key is checked and an unknown one is an error, so a
misspelt option fails at load time with the file and dotted key. Positions inside an area are given
relative to the area's centre; the world builder places the K areas side by side.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import ConfigError, Section, apply_overrides, check_vector, load_yaml_mapping
from .reward_table import RewardTable

COLLISION_KINDS = ("ground", "obstacle", "boundary", "drone")
SLOT_POLICIES = ("random-slots", "zero-fill", "nearest-first")  # as flightstack.observation
OBSTACLE_KINDS = ("cylinder", "box")


@dataclass(frozen=True)
class ObstacleGenerator:
    count: int
    kinds: tuple[str, ...]
    size_m: tuple[float, float]  # cylinder radius or box half side, drawn uniformly in this range
    height_m: float
    clearance_m: float  # free distance kept around spawn region and mission waypoints
    min_gap_m: float  # free distance kept between obstacles


@dataclass(frozen=True)
class Alley:
    """Two parallel walls along the x axis with a gap between them; optional walls that close the sides."""

    center_m: tuple[float, float]
    gap_m: float
    length_m: float
    wall_thickness_m: float
    block_sides: bool


@dataclass(frozen=True)
class Arena:
    size_m: tuple[float, float]
    height_m: float
    boundary: bool
    wall_thickness_m: float
    obstacles: ObstacleGenerator | None
    alleys: tuple[Alley, ...]


@dataclass(frozen=True)
class Wall:
    """An upright wall of an arena as its footprint: an axis-aligned rectangle, area-relative."""

    center_m: tuple[float, float]
    half_m: tuple[float, float]
    role: str  # "boundary" or "alley"


def arena_walls(arena: Arena) -> tuple[Wall, ...]:
    """The arena's fixed walls (its boundary, if it has one, and every alley's), relative to the area's centre.
    A wall of an alley with `block_sides` runs across the arena at the alley's entrance, leaving only the
    alley open."""
    sx, sy = arena.size_m
    walls: list[Wall] = []
    if arena.boundary:
        t = arena.wall_thickness_m
        for side in (-1, 1):
            walls.append(Wall((side * (sx + t) / 2, 0.0), (t / 2, sy / 2 + t), "boundary"))
        for side in (-1, 1):
            walls.append(Wall((0.0, side * (sy + t) / 2), (sx / 2, t / 2), "boundary"))
    for alley in arena.alleys:
        cx, cy = alley.center_m
        t = alley.wall_thickness_m
        offset = alley.gap_m / 2 + t / 2
        for side in (-1, 1):
            walls.append(Wall((cx, cy + side * offset), (alley.length_m / 2, t / 2), "alley"))
        if alley.block_sides:
            x = cx - alley.length_m / 2 + t / 2
            inner_top, inner_bottom = cy + alley.gap_m / 2 + t, cy - alley.gap_m / 2 - t
            for lo, hi in ((inner_top, sy / 2), (-sy / 2, inner_bottom)):
                if hi - lo > 1e-6:
                    walls.append(Wall((x, (lo + hi) / 2), (t / 2, (hi - lo) / 2), "alley"))
    return tuple(walls)


@dataclass(frozen=True)
class Spawn:
    center_m: tuple[float, float]
    size_m: tuple[float, float]
    altitude_m: float
    min_separation_m: float


@dataclass(frozen=True)
class Zones:
    """The regions around each drone (docs/reward-design.md, Zones), scaled to Crazyflie size."""

    too_close_m: float
    good_inner_m: float
    good_outer_m: float
    sense_m: float

    def as_dict(self) -> dict[str, float]:
        return {
            "too_close": self.too_close_m,
            "good_inner": self.good_inner_m,
            "good_outer": self.good_outer_m,
            "sense": self.sense_m,
        }


@dataclass(frozen=True)
class Swarm:
    drones: int
    spawn: Spawn
    zones: Zones


@dataclass(frozen=True)
class Physics:
    rate_hz: float
    policy_rate_hz: float
    ground_effect: bool
    drag: bool
    downwash: bool
    crash_on: tuple[str, ...]

    @property
    def substeps(self) -> int:
        return round(self.rate_hz / self.policy_rate_hz)


@dataclass(frozen=True)
class Sensors:
    noise: bool
    imu: bool
    pose: bool
    range_down: bool
    rays: bool
    ray_count: int | None  # None: the profile's count
    ray_max_range_m: float | None  # None: the profile's range
    uwb: bool


@dataclass(frozen=True)
class Mission:
    waypoints_m: tuple[tuple[float, float, float], ...]
    speed_m_s: float


@dataclass(frozen=True)
class ObservationConfig:
    neighbour_slots: int | None  # None: one slot per other drone of the swarm
    slot_policy: str
    dims: int  # 2: planar (altitude held), 3: with altitude
    velocity_sigma_m_s: float  # stand-in for the onboard estimator's velocity error in training


@dataclass(frozen=True)
class ActionConfig:
    max_speed_xy_m_s: float
    max_speed_z_m_s: float


@dataclass(frozen=True)
class LeaderConfig:
    """The scripted leader of phase 2: it flies waypoints, followers keep formation around it."""

    enabled: bool
    speed_m_s: float
    waypoints: str  # "mission": the scenario's mission waypoints; "random": drawn in the arena per episode
    random_count: int
    margin_m: float  # random waypoints keep this far from the arena walls
    accept_radius_m: float
    timeout_s: float  # silence after which followers treat the leader as failed


@dataclass(frozen=True)
class Events:
    leader_failure_s: tuple[float, float] | None  # the leader drops out at a time drawn in this range


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    source: str
    seed: int
    profile: str
    areas: int
    area_gap_m: float
    episode_s: float
    physics: Physics
    sensors: Sensors
    arena: Arena
    swarm: Swarm
    mission: Mission
    observation: ObservationConfig
    action: ActionConfig
    leader: LeaderConfig
    events: Events
    rewards: RewardTable
    formation_window_s: float  # the last part of an episode over which formation success is judged


def scenario_path(name_or_path: str | Path) -> Path:
    """A bare name is one of the shipped scenarios; anything else is a path."""
    text = str(name_or_path)
    if "/" in text or text.endswith((".yaml", ".yml")):
        return Path(text)
    return Path(str(importlib.resources.files("flightstack") / "scenarios" / f"{text}.yaml"))


def shipped_scenarios() -> list[str]:
    folder = importlib.resources.files("flightstack") / "scenarios"
    return sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path, **overrides: Any) -> Scenario:
    """Load and validate a scenario. Overrides use dotted keys: `load_scenario("formation", **{"swarm.drones": 8})`."""
    path = scenario_path(name_or_path)
    data = load_yaml_mapping(path)
    data = apply_overrides(data, overrides, path)
    return parse_scenario(data, path)


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The resolved scenario as YAML-ready data that `parse_scenario` reads back to an equal Scenario."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        return value

    data = plain(dataclasses.asdict(scenario))
    del data["source"]
    return data


def with_overrides(scenario: Scenario, **overrides: Any) -> Scenario:
    """The same scenario with dotted keys replaced, validated again (the source file is kept for errors)."""
    if not overrides:
        return scenario
    return parse_scenario(apply_overrides(scenario_to_dict(scenario), overrides, scenario.source), scenario.source)


def parse_scenario(data: dict[str, Any], source: str | Path) -> Scenario:
    top = Section(data, source)
    scenario = Scenario(
        name=top.string("name"),
        description=top.string("description", ""),
        source=str(source),
        seed=top.number("seed", 0, lo=0, integer=True),
        profile=top.string("profile", "cf21"),
        areas=top.number("areas", 1, lo=1, hi=4096, integer=True),
        area_gap_m=top.number("area_gap_m", 3.0, lo=0.5),
        episode_s=top.number("episode_s", 30.0, lo=0, lo_open=True),
        physics=_physics(top.section("physics", {})),
        sensors=_sensors(top.section("sensors", {})),
        arena=_arena(top.section("arena")),
        swarm=_swarm(top.section("swarm")),
        mission=_mission(top.section("mission", {})),
        observation=_observation(top.section("observation", {})),
        action=_action(top.section("action", {})),
        leader=_leader(top.section("leader", {})),
        events=_events(top.section("events", {})),
        rewards=RewardTable.from_section(top.section("rewards", {})),
        formation_window_s=top.number("formation_window_s", 5.0, lo=0, lo_open=True),
    )
    top.finish()
    _check_fits(scenario, top)
    return scenario


def _physics(s: Section) -> Physics:
    rate = s.number("rate_hz", 240.0, lo=50, hi=2000)
    policy = s.number("policy_rate_hz", 48.0, lo=1, hi=rate)
    ratio = rate / policy
    if abs(ratio - round(ratio)) > 1e-9:
        raise s.error("policy_rate_hz", f"physics rate {rate} Hz must be an integer multiple of it, got {policy}")
    crash_on = s.raw("crash_on", list(COLLISION_KINDS))
    if not isinstance(crash_on, list) or any(k not in COLLISION_KINDS for k in crash_on):
        raise s.error("crash_on", f"must be a list drawn from {list(COLLISION_KINDS)}, got {crash_on!r}")
    physics = Physics(
        rate_hz=rate,
        policy_rate_hz=policy,
        ground_effect=s.boolean("ground_effect", True),
        drag=s.boolean("drag", True),
        downwash=s.boolean("downwash", True),
        crash_on=tuple(crash_on),
    )
    s.finish()
    return physics


def _sensors(s: Section) -> Sensors:
    ray_count = s.raw("ray_count", None)
    if ray_count is not None:
        ray_count = s.number("ray_count", lo=1, hi=360, integer=True)
    ray_range = s.raw("ray_max_range_m", None)
    if ray_range is not None:
        ray_range = s.number("ray_max_range_m", lo=0.1)
    sensors = Sensors(
        noise=s.boolean("noise", True),
        imu=s.boolean("imu", True),
        pose=s.boolean("pose", True),
        range_down=s.boolean("range_down", True),
        rays=s.boolean("rays", True),
        ray_count=ray_count,
        ray_max_range_m=ray_range,
        uwb=s.boolean("uwb", False),
    )
    s.finish()
    return sensors


def _arena(s: Section) -> Arena:
    obstacles = None
    if s.has("obstacles") and s.data["obstacles"] is not None:
        obstacles = _obstacles(s.section("obstacles"))
    else:
        s.raw("obstacles", None)
    arena = Arena(
        size_m=s.vector("size_m", 2, lo=0.5, lo_open=False),
        height_m=s.number("height_m", 2.5, lo=0.3),
        boundary=s.boolean("boundary", True),
        wall_thickness_m=s.number("wall_thickness_m", 0.05, lo=0.005),
        obstacles=obstacles,
        alleys=tuple(_alley(a) for a in s.sections("alleys", [])),
    )
    s.finish()
    return arena


def _obstacles(s: Section) -> ObstacleGenerator:
    kinds = s.raw("kinds", list(OBSTACLE_KINDS))
    if not isinstance(kinds, list) or not kinds or any(k not in OBSTACLE_KINDS for k in kinds):
        raise s.error("kinds", f"must be a non-empty list drawn from {list(OBSTACLE_KINDS)}, got {kinds!r}")
    size = s.vector("size_m", 2, (0.1, 0.3), lo=0.01)
    if size[0] > size[1]:
        raise s.error("size_m", f"must be [min, max] with min <= max, got {list(size)}")
    generator = ObstacleGenerator(
        count=s.number("count", lo=0, hi=500, integer=True),
        kinds=tuple(kinds),
        size_m=size,
        height_m=s.number("height_m", 2.5, lo=0.05),
        clearance_m=s.number("clearance_m", 0.5, lo=0),
        min_gap_m=s.number("min_gap_m", 0.4, lo=0),
    )
    s.finish()
    return generator


def _alley(s: Section) -> Alley:
    alley = Alley(
        center_m=s.vector("center_m", 2, (0.0, 0.0)),
        gap_m=s.number("gap_m", lo=0.05),
        length_m=s.number("length_m", lo=0.05),
        wall_thickness_m=s.number("wall_thickness_m", 0.05, lo=0.005),
        block_sides=s.boolean("block_sides", True),
    )
    s.finish()
    return alley


def _swarm(s: Section) -> Swarm:
    spawn_s = s.section("spawn")
    spawn = Spawn(
        center_m=spawn_s.vector("center_m", 2, (0.0, 0.0)),
        size_m=spawn_s.vector("size_m", 2, lo=0.0),
        altitude_m=spawn_s.number("altitude_m", 1.0, lo=0.05),
        min_separation_m=spawn_s.number("min_separation_m", 0.3, lo=0.0),
    )
    spawn_s.finish()
    zones_s = s.section("zones", {})
    zones = Zones(
        too_close_m=zones_s.number("too_close_m", 0.15, lo=0, lo_open=True),
        good_inner_m=zones_s.number("good_inner_m", 0.3, lo=0, lo_open=True),
        good_outer_m=zones_s.number("good_outer_m", 0.6, lo=0, lo_open=True),
        sense_m=zones_s.number("sense_m", 2.0, lo=0, lo_open=True),
    )
    names = ["too_close_m", "good_inner_m", "good_outer_m", "sense_m"]
    radii = [getattr(zones, name) for name in names]
    for inner, outer, name in zip(radii, radii[1:], names[1:], strict=False):
        if outer <= inner:
            raise zones_s.error(
                name,
                f"zone radii must grow strictly: too_close < good_inner < good_outer < sense, "
                f"got {dict(zip(names, radii, strict=True))}",
            )
    zones_s.finish()
    swarm = Swarm(drones=s.number("drones", lo=1, hi=256, integer=True), spawn=spawn, zones=zones)
    s.finish()
    return swarm


def _mission(s: Section) -> Mission:
    raw = s.raw("waypoints_m", [])
    if not isinstance(raw, list):
        raise s.error("waypoints_m", f"must be a list of [x, y, z], got {raw!r}")
    waypoints = tuple(check_vector(w, 3, s.source, f"{s.key('waypoints_m')}[{i}]") for i, w in enumerate(raw))
    mission = Mission(waypoints_m=waypoints, speed_m_s=s.number("speed_m_s", 0.5, lo=0, lo_open=True))
    s.finish()
    return mission


def _observation(s: Section) -> ObservationConfig:
    slots = s.raw("neighbour_slots", None)
    if slots is not None:
        slots = s.number("neighbour_slots", lo=1, hi=255, integer=True)
    config = ObservationConfig(
        neighbour_slots=slots,
        slot_policy=s.string("slot_policy", "random-slots", choices=SLOT_POLICIES),
        dims=s.number("dims", 2, lo=2, hi=3, integer=True),
        velocity_sigma_m_s=s.number("velocity_sigma_m_s", 0.05, lo=0),
    )
    s.finish()
    return config


def _action(s: Section) -> ActionConfig:
    config = ActionConfig(
        max_speed_xy_m_s=s.number("max_speed_xy_m_s", 1.0, lo=0, lo_open=True),
        max_speed_z_m_s=s.number("max_speed_z_m_s", 0.5, lo=0, lo_open=True),
    )
    s.finish()
    return config


def _leader(s: Section) -> LeaderConfig:
    config = LeaderConfig(
        enabled=s.boolean("enabled", False),
        speed_m_s=s.number("speed_m_s", 0.3, lo=0, lo_open=True),
        waypoints=s.string("waypoints", "random", choices=("random", "mission")),
        random_count=s.number("random_count", 4, lo=1, hi=100, integer=True),
        margin_m=s.number("margin_m", 1.0, lo=0),
        accept_radius_m=s.number("accept_radius_m", 0.3, lo=0, lo_open=True),
        timeout_s=s.number("timeout_s", 0.5, lo=0, lo_open=True),
    )
    s.finish()
    return config


def _events(s: Section) -> Events:
    failure = s.raw("leader_failure_s", None)
    if failure is not None:
        failure = s.vector("leader_failure_s", 2, lo=0)
        if failure[0] > failure[1]:
            raise s.error("leader_failure_s", f"must be [earliest, latest], got {list(failure)}")
    events = Events(leader_failure_s=failure)
    s.finish()
    return events


def _check_fits(scenario: Scenario, top: Section) -> None:
    """Cross-field checks: everything placed inside the arena."""
    half_x, half_y = scenario.arena.size_m[0] / 2, scenario.arena.size_m[1] / 2
    spawn = scenario.swarm.spawn
    if abs(spawn.center_m[0]) + spawn.size_m[0] / 2 > half_x or abs(spawn.center_m[1]) + spawn.size_m[1] / 2 > half_y:
        raise ConfigError(top.source, "swarm.spawn", "spawn region reaches outside the arena")
    if spawn.altitude_m >= scenario.arena.height_m:
        raise ConfigError(top.source, "swarm.spawn.altitude_m", "must be below arena.height_m")
    if scenario.events.leader_failure_s is not None and not scenario.leader.enabled:
        raise ConfigError(top.source, "events.leader_failure_s", "a leader failure needs leader.enabled: true")
    if scenario.events.leader_failure_s is not None and scenario.events.leader_failure_s[1] >= scenario.episode_s:
        raise ConfigError(top.source, "events.leader_failure_s", "must fall inside the episode (episode_s)")
    if scenario.leader.enabled and scenario.leader.waypoints == "mission" and not scenario.mission.waypoints_m:
        raise ConfigError(top.source, "leader.waypoints", "'mission' needs mission.waypoints_m")
    for i, (x, y, z) in enumerate(scenario.mission.waypoints_m):
        if abs(x) > half_x or abs(y) > half_y or not 0 < z < scenario.arena.height_m:
            raise ConfigError(top.source, f"mission.waypoints_m[{i}]", f"waypoint {[x, y, z]} is outside the arena")
    for i, alley in enumerate(scenario.arena.alleys):
        if abs(alley.center_m[0]) + alley.length_m / 2 > half_x:
            raise ConfigError(top.source, f"arena.alleys[{i}].length_m", "alley reaches outside the arena")
        if alley.gap_m / 2 + alley.wall_thickness_m > half_y - abs(alley.center_m[1]):
            raise ConfigError(top.source, f"arena.alleys[{i}].gap_m", "alley is wider than the arena")
