"""The swarm simulator: K training areas of N drones, stepped at the policy rate.

`SwarmSim.step` takes one velocity setpoint per drone (what MAVSDK offboard would send), runs the physics
substeps with the low-level controller in the loop, checks collisions in PyBullet, and returns what the
drones sense. Drone d of area k is index k * N + d in every array. An area can be reset on its own; a crash
or a reset in one area never changes another area's trajectories or random numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightstack.brief import MissionBrief, make_brief
from flightstack.profile import VehicleProfile, load_profile
from flightstack.scenario import Scenario, load_scenario, with_overrides

from .dynamics import AeroSwitches, DynamicsModel
from .geometry import AreaLayout, FlightRecord
from .raycast import add_drone_hits, ray_batch
from .sensors import PoseFix, SensorSuite
from .world import DRONE, GROUND, KIND_NAMES, NONE, World

_KIND_OF_NAME = {name: code for code, name in enumerate(KIND_NAMES)}


@dataclass
class SensorFrame:
    gyro_rad_s: np.ndarray  # (D, 3) body
    accel_m_s2: np.ndarray  # (D, 3) body, specific force
    pose: PoseFix
    range_down_m: np.ndarray  # (D,)
    rays_m: np.ndarray  # (D, R) horizontal rays in the body frame, counter-clockwise from forward
    ray_dirs_world: np.ndarray  # (D, R, 3) where those rays point, from the drone's attitude
    ray_hit: np.ndarray  # (D, R) world.NONE / OBSTACLE / BOUNDARY / DRONE
    uwb_m: np.ndarray | None  # (D, N) ranges to the drones of the same area, NaN where none


@dataclass
class StepResult:
    collision: np.ndarray  # (D,) world.NONE / GROUND / OBSTACLE / BOUNDARY / DRONE, this step
    collision_other: np.ndarray  # (D,) other drone index (DRONE) or shape index in the area, else -1
    crashed: np.ndarray  # (D,) bool, drones taken out by this step's collision
    active: np.ndarray  # (D,) bool, after this step
    sensors: SensorFrame


def yaw_of(quat: np.ndarray) -> np.ndarray:
    x, y, z, w = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class SwarmSim:
    def __init__(
        self,
        scenario: Scenario | str | Path,
        profile: VehicleProfile | None = None,
        seed: int | None = None,
        **overrides,
    ) -> None:
        if isinstance(scenario, Scenario):
            self.scenario = with_overrides(scenario, **overrides)
        else:
            self.scenario = load_scenario(scenario, **overrides)
        self.profile = profile or load_profile(self.scenario.profile)
        sc = self.scenario
        self.areas = sc.areas
        self.drones_per_area = sc.swarm.drones
        self.count = self.areas * self.drones_per_area
        self.substeps = sc.physics.substeps
        self.tick_s = 1.0 / sc.physics.policy_rate_hz
        switches = AeroSwitches(sc.physics.ground_effect, sc.physics.drag, sc.physics.downwash)
        self.dynamics = DynamicsModel(self.profile, self.count, self.drones_per_area, sc.physics.rate_hz, switches)
        self.world = World(sc, self.profile)
        self.crash_codes = np.array([_KIND_OF_NAME[k] for k in sc.physics.crash_on], dtype=np.int8)
        self.area_of_drone = np.arange(self.count) // self.drones_per_area
        self.motors_on = np.ones(self.count, dtype=bool)
        self._seed = sc.seed if seed is None else seed
        self._unseeded_resets = 0
        self.reset(self._seed)

    # -- episode control -------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> SensorFrame:
        """Rebuild every area from `seed`. Without a seed, a new episode: the next seed of the stream that the
        last given seed started (as Gymnasium's reset does), never a replay of the previous episode."""
        if seed is None:
            self._unseeded_resets += 1
        else:
            self._seed, self._unseeded_resets = seed, 0
        root = np.random.SeedSequence([self._seed, self._unseeded_resets])
        sensor_seq, pool_seq, *area_seqs = root.spawn(2 + self.areas)
        self.sensor_rng = np.random.default_rng(sensor_seq)
        self.area_rngs = [np.random.default_rng(s) for s in area_seqs]
        self.world.set_obstacle_pools([np.random.default_rng(s) for s in pool_seq.spawn(self.areas)])
        if self._unseeded_resets == 0:  # a seed was given: every area's episodes count from it anew
            self.area_episodes = np.full(self.areas, -1, dtype=np.int64)
        self.briefs: list[MissionBrief] = [None] * self.areas  # type: ignore[list-item]  # set by reset_areas
        self.state, self.control = self.dynamics.hover_state(np.zeros((self.count, 3)))
        self.active = np.ones(self.count, dtype=bool)
        self.area_time_s = np.zeros(self.areas)
        self.step_count = 0
        self.sensors = SensorSuite(self.profile, self.scenario.sensors, self.count, self.tick_s, self.sensor_rng)
        self.reset_areas(np.arange(self.areas))
        self.sensors_frame = self.sense()
        return self.sensors_frame

    @property
    def episode_seed(self) -> tuple[int, int]:
        """(the last seed given, unseeded resets since): what the current random streams derive from."""
        return self._seed, self._unseeded_resets

    def reset_areas(self, areas) -> None:
        """New episodes in these areas only: each area's next mission brief (spawn, route, failure time) and,
        from the area's own random stream, its layout and sensor biases. An area's k-th episode since the last
        given seed flies the brief of (that seed, episode k, the area); unseeded resets count on."""
        areas = np.atleast_1d(np.asarray(areas, dtype=int))
        n = self.drones_per_area
        for area in areas.tolist():
            self.area_episodes[area] += 1
            brief = make_brief(
                self.scenario,
                self._seed,
                episode=int(self.area_episodes[area]),
                area=area,
                origin_m=tuple(self.world.origins[area]),
                profile=self.profile,
            )
            self.briefs[area] = brief
            layout = self.world.build_area(area, brief, self.area_rngs[area])
            drones = np.arange(area * n, (area + 1) * n)
            yaw = self.area_rngs[area].uniform(-np.pi, np.pi, n)
            state, control = self.dynamics.hover_state(layout.spawn_m, yaw, drones)
            for name in ("pos", "vel", "quat", "omega", "rpm"):
                getattr(self.state, name)[drones] = getattr(state, name)
            for name in ("vel_integral", "rate_integral", "prev_vel", "prev_omega", "yaw_setpoint"):
                getattr(self.control, name)[drones] = getattr(control, name)
            self.active[drones] = True
            self.motors_on[drones] = True
            self.area_time_s[area] = 0.0
            self.sensors.reset(drones, self.state.pos, yaw_of(self.state.quat), self.area_rngs[area])

    @property
    def layouts(self) -> list[AreaLayout]:
        return [layout for layout in self.world.layouts if layout is not None]

    # -- stepping --------------------------------------------------------------------------------
    def step(
        self,
        velocity_sp: np.ndarray,
        yaw_rate_sp: np.ndarray | None = None,
        altitude_sp: np.ndarray | None = None,
    ) -> StepResult:
        """One policy tick. velocity_sp (D, 3) m/s world ENU; altitude_sp (D,) m holds altitude (NaN: use vz)."""
        velocity_sp = np.asarray(velocity_sp, dtype=np.float64)
        if velocity_sp.shape != (self.count, 3):
            raise ValueError(f"velocity_sp must have shape ({self.count}, 3), got {velocity_sp.shape}")
        yaw_rate = np.zeros(self.count) if yaw_rate_sp is None else np.asarray(yaw_rate_sp, dtype=np.float64)
        altitude = np.full(self.count, np.nan) if altitude_sp is None else np.asarray(altitude_sp, dtype=np.float64)
        if not (np.all(np.isfinite(velocity_sp)) and np.all(np.isfinite(yaw_rate))):
            raise ValueError("setpoints must be finite")
        self.dynamics.step(
            self.state,
            self.control,
            self.substeps,
            velocity_sp,
            yaw_rate,
            altitude,
            self.motors_on,
            self.active,
        )
        collision, other = self.world.contacts(self.state.pos, self.active)
        ground = self.dynamics.ground_hit & self.active & (collision == NONE)
        collision[ground] = GROUND
        collision[~self.active] = NONE
        crashed = np.isin(collision, self.crash_codes) & self.active
        self.active &= ~crashed
        self.area_time_s += self.tick_s
        self.step_count += 1
        self.sensors_frame = self.sense()
        return StepResult(collision, other, crashed, self.active.copy(), self.sensors_frame)

    def sense(self) -> SensorFrame:
        sw = self.scenario.sensors
        state = self.state
        gyro, accel = self.sensors.imu(state.omega, self.dynamics.specific_force)
        pose = self.sensors.pose(state.pos, yaw_of(state.quat))
        ray_count = self.sensors.ray_count
        rays = np.full((self.count, ray_count), self.sensors.ray_max_range_m)
        ray_hit = np.zeros((self.count, ray_count), dtype=np.int8)
        down_max = self.profile.sensors.range_down.max_range_m
        down = np.full(self.count, down_max)
        live = np.flatnonzero(self.active)
        ray_dirs = np.zeros((self.count, ray_count, 3))
        if live.size and (sw.rays or sw.range_down):
            end, ray_dirs = ray_batch(
                state.pos,
                state.quat,
                live,
                self.sensors.ray_directions_body,
                self.sensors.ray_max_range_m,
                down_max,
                sw.rays,
                sw.range_down,
            )
            rows = state.pos[live].tolist()
            start = ([row for row in rows for _ in range(ray_count)] if sw.rays else []) + (
                rows if sw.range_down else []
            )
            dist, kind = self.world.cast_rays(start, end)
            split = live.size * ray_count if sw.rays else 0
            if sw.rays:
                rays[live] = dist[:split].reshape(live.size, ray_count) * self.sensors.ray_max_range_m
                ray_hit[live] = kind[:split].reshape(live.size, ray_count)
                add_drone_hits(
                    state.pos,
                    self.active,
                    ray_dirs,
                    self.drones_per_area,
                    self.world.radius_m,
                    rays,
                    ray_hit,
                    DRONE,
                )
            if sw.range_down:
                down[live] = dist[split:] * down_max
        noisy_rays = self.sensors.rays(rays)
        noisy_down = self.sensors.range_down(down)
        uwb = self.sensors.uwb(state.pos, self.drones_per_area) if sw.uwb else None
        return SensorFrame(gyro, accel, pose, noisy_down, noisy_rays, ray_dirs, ray_hit, uwb)

    def area_neighbours(self, positions: np.ndarray) -> np.ndarray:
        """(D, N, 3): for each drone, `positions` of the drones of its area; NaN for itself and the crashed."""
        n = self.drones_per_area
        known = np.where(self.active[:, None], positions, np.nan).reshape(-1, n, 3)
        neighbours = np.repeat(known, n, axis=0)
        neighbours[np.arange(self.count), np.arange(self.count) % n] = np.nan
        return neighbours

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> SwarmSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FlightRecorder:
    """Samples a simulator every tick into a FlightRecord for plots, GIFs and metrics."""

    def __init__(self, sim: SwarmSim, leader: np.ndarray | None = None) -> None:
        self.sim = sim
        self.leader = leader
        self._t: list[float] = []
        self._pos: list[np.ndarray] = []
        self._vel: list[np.ndarray] = []
        self._alive: list[np.ndarray] = []
        self.collisions: list[tuple[float, int, str]] = []

    def sample(self, result: StepResult | None = None) -> None:
        t = self.sim.step_count * self.sim.tick_s
        self._t.append(t)
        self._pos.append(self.sim.state.pos.copy())
        self._vel.append(self.sim.state.vel.copy())
        self._alive.append(self.sim.active.copy())
        if result is not None:
            for d in np.flatnonzero(result.collision != NONE).tolist():
                kind = KIND_NAMES[result.collision[d]]
                if kind != "ground" or result.crashed[d]:
                    self.collisions.append((t, d, kind))

    def record(self) -> FlightRecord:
        return FlightRecord(
            t_s=np.array(self._t),
            pos_m=np.array(self._pos),
            vel_m_s=np.array(self._vel),
            alive=np.array(self._alive),
            area_of_drone=self.sim.area_of_drone.copy(),
            areas=self.sim.layouts,
            zones_m=self.sim.scenario.swarm.zones.as_dict(),
            collisions=list(self.collisions),
            leader=self.leader,
            drone_radius_m=self.sim.profile.airframe.collision_radius_m,
        )


__all__ = ["FlightRecorder", "SensorFrame", "StepResult", "SwarmSim", "yaw_of"]
