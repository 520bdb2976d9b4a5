"""A scenario and a seed become each drone's mission brief: everything a drone is told before it flies.

The brief is the one place where a scenario's random choices for an episode are drawn: the spawn points,
the leader's route (the mission's waypoints, or random ones in the arena), and the time of the scripted
leader failure. It draws them from its own random stream, seeded by (seed, episode, area), so that the
ground station planning a flight of real or SITL vehicles and the simulator's training areas arrive at the
same brief for the same seed without either knowing the other exists. The simulator consumes a brief (its
world builder places the drones at the brief's spawn points and keeps random obstacles clear of them);
what is random only inside the simulator (obstacles, initial headings, sensor noise) stays in its own
streams.

From a brief come each drone's `LoopConfig` and the swarm's `SafetyConfig`, with the observation and action
specs derived from the scenario and the vehicle profile, so that what a policy was trained to see and what
a drone builds on board cannot drift apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .action import ActionSpec
from .guidance import GuidanceConfig
from .loop import LoopConfig, MissionConfig
from .observation import ObservationSpec
from .profile import VehicleProfile, load_profile
from .safety import Geofence, SafetyConfig
from .scenario import Scenario, Wall, arena_walls
from .zones import ZoneRadii

BRIEF_STREAM = 0xB21EF
"""Mixed into the brief's seed: its stream differs from every other stream drawn from the same seed."""
SPAWN_TRIES_PER_DRONE = 2000
INITIAL_LEADER = 0
Point3 = tuple[float, float, float]


class BriefError(RuntimeError):
    """A scenario whose brief cannot be drawn (the spawn region cannot hold the swarm); names the key."""


@dataclass(frozen=True)
class MissionBrief:
    """One episode of a scenario in one area, as every drone of its swarm is told it. World ENU metres."""

    scenario: Scenario
    seed: int
    origin_m: tuple[float, float]
    """Centre of the area: the scenario's area-relative positions are offset by it."""
    spawn_m: tuple[Point3, ...]
    """Drone i starts hovering at spawn_m[i]."""
    waypoints_m: tuple[Point3, ...]
    """The leader's route; empty without a leader."""
    leader_failure_s: float | None
    """Mission time at which the initial leader's motors are cut, on the policy tick grid; None: no failure."""
    obs_spec: ObservationSpec
    action_spec: ActionSpec
    zones: ZoneRadii

    @property
    def drones(self) -> int:
        return len(self.spawn_m)

    @property
    def tick_s(self) -> float:
        return 1.0 / self.scenario.physics.policy_rate_hz

    @property
    def initial_leader(self) -> int | None:
        return INITIAL_LEADER if self.scenario.leader.enabled else None

    @property
    def geofence_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the arena's floor."""
        (ox, oy), (sx, sy) = self.origin_m, self.scenario.arena.size_m
        return ox - sx / 2, ox + sx / 2, oy - sy / 2, oy + sy / 2

    @property
    def alley_exit_x_m(self) -> float | None:
        """World x beyond which a drone has flown through every alley; None without alleys."""
        alleys = self.scenario.arena.alleys
        return self.origin_m[0] + max(a.center_m[0] + a.length_m / 2 for a in alleys) if alleys else None

    def mission(self) -> MissionConfig | None:
        sc = self.scenario
        if not sc.leader.enabled:
            return None
        return MissionConfig(
            waypoints_m=self.waypoints_m,
            guidance=GuidanceConfig(speed_m_s=sc.leader.speed_m_s, accept_radius_m=sc.leader.accept_radius_m),
            leader_timeout_s=sc.leader.timeout_s,
            initial_leader=INITIAL_LEADER,
        )

    def loop_config(self, drone_id: int, *, peer_sync_timeout_s: float = 0.0) -> LoopConfig:
        """What drone `drone_id` is told: specs, rate, geofence, altitude and the mission. The brief's seed
        also seeds the drone's random neighbour-slot arrangement."""
        if not 0 <= drone_id < self.drones:
            raise ValueError(f"drone_id must be in [0, {self.drones - 1}], got {drone_id}")
        sc = self.scenario
        return LoopConfig(
            drone_id=drone_id,
            swarm_size=self.drones,
            rate_hz=sc.physics.policy_rate_hz,
            obs_spec=self.obs_spec,
            action_spec=self.action_spec,
            geofence_m=self.geofence_m,
            altitude_hold_m=sc.swarm.spawn.altitude_m if self.action_spec.dims == 2 else None,
            mission=self.mission(),
            peer_sync_timeout_s=peer_sync_timeout_s,
            seed=self.seed,
        )

    def safety_config(self) -> SafetyConfig:
        x_min, x_max, y_min, y_max = self.geofence_m
        return SafetyConfig(geofence=Geofence(x_min, x_max, y_min, y_max, self.scenario.arena.height_m))


def observation_spec(scenario: Scenario, profile: VehicleProfile | None = None) -> ObservationSpec:
    """The observation a policy flying this scenario sees; the ray count and range are the scenario's where it
    sets them, else the vehicle profile's (a range never beyond the sensor's)."""
    profile = profile or load_profile(scenario.profile)
    rays = profile.sensors.rays
    sensors, z = scenario.sensors, scenario.swarm.zones
    return ObservationSpec(
        neighbour_slots=scenario.observation.neighbour_slots or max(scenario.swarm.drones - 1, 1),
        rays=sensors.ray_count or rays.count,
        dims=scenario.observation.dims,
        slot_policy=scenario.observation.slot_policy,
        sense_m=z.sense_m,
        max_speed_m_s=scenario.action.max_speed_xy_m_s,
        ray_range_m=min(sensors.ray_max_range_m or rays.max_range_m, rays.max_range_m),
    )


def action_spec(scenario: Scenario) -> ActionSpec:
    return ActionSpec(scenario.observation.dims, scenario.action.max_speed_xy_m_s, scenario.action.max_speed_z_m_s)


def zone_radii(scenario: Scenario) -> ZoneRadii:
    z = scenario.swarm.zones
    return ZoneRadii(z.too_close_m, z.good_inner_m, z.good_outer_m, z.sense_m)


def make_brief(
    scenario: Scenario,
    seed: int | None = None,
    *,
    episode: int = 0,
    area: int = 0,
    origin_m: tuple[float, float] = (0.0, 0.0),
    profile: VehicleProfile | None = None,
) -> MissionBrief:
    """The brief of `scenario` for `seed` (default: the scenario's). `episode` and `area` select one of the
    simulator's training episodes and areas (a flight of real or SITL vehicles is episode 0 of area 0 at the
    origin), each with a stream of its own."""
    seed = scenario.seed if seed is None else seed
    streams = np.random.SeedSequence([seed, episode, area, BRIEF_STREAM]).spawn(3)
    spawn_rng, route_rng, event_rng = (np.random.default_rng(s) for s in streams)
    ox, oy = float(origin_m[0]), float(origin_m[1])
    tick_s = 1.0 / scenario.physics.policy_rate_hz
    failure = None
    if scenario.leader.enabled and scenario.events.leader_failure_s is not None:
        lo, hi = scenario.events.leader_failure_s
        failure = round(event_rng.uniform(lo, hi) / tick_s) * tick_s
    return MissionBrief(
        scenario=scenario,
        seed=seed,
        origin_m=(ox, oy),
        spawn_m=_spawn_points(scenario, ox, oy, spawn_rng),
        waypoints_m=_route(scenario, ox, oy, route_rng),
        leader_failure_s=failure,
        obs_spec=observation_spec(scenario, profile),
        action_spec=action_spec(scenario),
        zones=zone_radii(scenario),
    )


def _route(scenario: Scenario, ox: float, oy: float, rng: np.random.Generator) -> tuple[Point3, ...]:
    leader = scenario.leader
    if not leader.enabled:
        return ()
    if leader.waypoints == "mission":
        return tuple((ox + x, oy + y, z) for x, y, z in scenario.mission.waypoints_m)
    half = np.array(scenario.arena.size_m) / 2 - leader.margin_m
    xy = rng.uniform(-half, half, (leader.random_count, 2))
    altitude = scenario.swarm.spawn.altitude_m
    return tuple((ox + float(x), oy + float(y), altitude) for x, y in xy)


def _spawn_points(scenario: Scenario, ox: float, oy: float, rng: np.random.Generator) -> tuple[Point3, ...]:
    """Uniform in the spawn region, every pair min_separation_m apart and half that from every wall."""
    spawn = scenario.swarm.spawn
    count = scenario.swarm.drones
    walls = arena_walls(scenario.arena)
    clearance = spawn.min_separation_m / 2
    cx, cy = spawn.center_m
    points: list[tuple[float, float]] = []
    for _ in range(SPAWN_TRIES_PER_DRONE * count):
        x = cx + rng.uniform(-0.5, 0.5) * spawn.size_m[0]
        y = cy + rng.uniform(-0.5, 0.5) * spawn.size_m[1]
        if any(math.hypot(x - px, y - py) < spawn.min_separation_m for px, py in points):
            continue
        if any(_distance_to_wall(x, y, wall) < clearance for wall in walls):
            continue
        points.append((x, y))
        if len(points) == count:
            return tuple((ox + px, oy + py, spawn.altitude_m) for px, py in points)
    raise BriefError(
        f"{scenario.source}: swarm.spawn: cannot place {count} drones {spawn.min_separation_m} m apart "
        f"in a {spawn.size_m[0]} x {spawn.size_m[1]} m region"
    )


def _distance_to_wall(x: float, y: float, wall: Wall) -> float:
    qx = max(abs(x - wall.center_m[0]) - wall.half_m[0], 0.0)
    qy = max(abs(y - wall.center_m[1]) - wall.half_m[1], 0.0)
    return math.hypot(qx, qy)


__all__ = ["BriefError", "MissionBrief", "action_spec", "make_brief", "observation_spec", "zone_radii"]
