"""The swarm learning problem of docs/reward-design.md, batched over every drone of every training area.

`SwarmEnvCore` owns a `SwarmSim` and adds what makes it that problem: each drone's observation
(built by flightstack's observation module from the noisy pose fixes, range rays and a velocity estimate,
never from ground truth), the action mapping (flightstack's one function), the reward table with its zones,
swarm membership and rebound, the scripted leader with its waypoints, the leader failure event and the
decentralised takeover, and episode metrics. The PettingZoo and Stable-Baselines3 interfaces
(`pettingzoo_env.py`, `vec_env.py`) are thin views of it.

Conventions: drone d of area g is flat index g * N + d; grouped arrays are (G, N, ...). A crashed drone is
out of its episode for good (zero observation and zero reward until its area resets). The leader is
scripted: its action is ignored and its reward is zero, so the policy learns only from followers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightstack.action import action_to_velocity
from flightstack.brief import action_spec, observation_spec, zone_radii
from flightstack.guidance import GuidanceConfig, WaypointGuidance, route_progress
from flightstack.leadership import LeaderMonitor, elect_leader
from flightstack.observation import ObservationInputs, build_observations
from flightstack.scenario import Scenario
from flightstack.shield import shield_velocity
from flightstack.swarm import SwarmMembership

from .metrics import EpisodeTracker
from .rewards import REWARD_COMPONENTS, compute_rewards
from .sim import SwarmSim

FOLLOWER, LEADER = 0, 1


@dataclass
class StepInfo:
    """What a step reports besides observations and rewards (flat arrays over drones)."""

    reward_components: dict[str, np.ndarray]  # name -> (D,)
    alive: np.ndarray  # (D,) after the step
    crashed: np.ndarray  # (D,) taken out by this step
    role: np.ndarray  # (D,) FOLLOWER / LEADER
    finished_areas: np.ndarray  # indices of areas whose episode ended at this step
    episode_metrics: dict[int, dict]  # area -> metrics of its finished episode
    terminal_observation: np.ndarray | None  # (D, size) observation before the auto-reset, if any area reset


class SwarmEnvCore:
    render_mode = None  # no interactive rendering: flights are rendered from records (render.py)

    def __init__(
        self,
        scenario: Scenario | str | Path,
        seed: int | None = None,
        auto_reset: bool = True,
        wall_shield: bool = True,
        **overrides,
    ) -> None:
        """wall_shield: the followers' velocities pass the wall shield (`flightstack.shield`), as on the
        vehicle; False only to fly a drone into a wall on purpose (tests, ablations)."""
        self.sim = SwarmSim(scenario, seed=seed, **overrides)
        self.wall_shield = wall_shield
        sc = self.scenario = self.sim.scenario
        self.groups, self.n = self.sim.areas, self.sim.drones_per_area
        self.count = self.sim.count
        self.auto_reset = auto_reset
        self.radii = zone_radii(sc)
        self.obs_spec = observation_spec(sc, self.sim.profile)
        self.action_spec = action_spec(sc)
        self.tick_s = self.sim.tick_s
        self.episode_ticks = round(sc.episode_s / self.tick_s)
        self.geofence = np.array([layout.bounds_m for layout in self.sim.layouts])  # (G, 4)
        alleys = sc.arena.alleys
        exit_x = self.sim.world.origins[:, 0] + max(a.center_m[0] + a.length_m / 2 for a in alleys) if alleys else None
        self.tracker = EpisodeTracker(self.groups, self.n, self.radii, self.tick_s, sc.formation_window_s, exit_x)
        self.membership = SwarmMembership(self.groups, self.n)
        self.monitor = LeaderMonitor(sc.leader.timeout_s)
        self.monitor.observe(np.ones(self.groups, dtype=bool), 0.0)  # sizes it: every leader just heard
        self._initial_seed = sc.seed if seed is None else seed
        self.reset(self._initial_seed)
        self._pristine = True  # the first reset() replays the constructor's episode instead of moving on

    # -- episodes ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """All areas start new episodes; without a seed the random streams continue (see SwarmSim.reset)."""
        if seed is None and getattr(self, "_pristine", False):
            seed = self._initial_seed
        self._pristine = False
        self.sim.reset(seed)
        self.obs_rng = np.random.default_rng(np.random.SeedSequence([*self.sim.episode_seed, 0x5A4D]))
        self.tick = np.zeros(self.groups, dtype=np.int64)
        self.sensed = np.zeros((self.groups, self.n, 3), dtype=np.int64)  # previous, current, largest
        self.leader = np.full(self.groups, -1, dtype=np.int64)
        self.failure_tick = np.full(self.groups, -1, dtype=np.int64)
        self.failed = np.zeros(self.groups, dtype=bool)
        self.guidance: WaypointGuidance | None = None
        self._waypoints = np.zeros((self.groups, 1, 3))
        self._start(np.arange(self.groups), rebuild=False)
        return self.observe()

    def _start(self, areas: np.ndarray, rebuild: bool = True) -> None:
        """New episodes in these areas: layout, spawn, swarm views, leader, waypoints, failure time."""
        if rebuild:
            self.sim.reset_areas(areas)
        sc = self.scenario
        self.membership.reset(areas)
        self.sensed[areas] = 0
        self.tick[areas] = 0
        self.failed[areas] = False
        self.failure_tick[areas] = -1
        if sc.leader.enabled:
            self.leader[areas] = 0
            waypoints = np.stack([np.array(self.sim.briefs[g].waypoints_m) for g in areas.tolist()])
            if self.guidance is None:
                self._waypoints = np.zeros((self.groups, *waypoints.shape[1:]))
            self._waypoints[areas] = waypoints
            self.guidance = self._make_guidance(self._waypoints, self.guidance, areas)
            for g in areas.tolist():
                failure_s = self.sim.briefs[g].leader_failure_s
                if failure_s is not None:
                    self.failure_tick[g] = round(failure_s / self.tick_s)
        self.monitor.reset(np.isin(np.arange(self.groups), areas))
        for g in areas.tolist():
            self.tracker.start(g, waypoints_total=self._waypoints.shape[1] if sc.leader.enabled else 0)

    def _make_guidance(self, waypoints: np.ndarray, old: WaypointGuidance | None, restarted: np.ndarray):
        config = GuidanceConfig(
            speed_m_s=self.scenario.leader.speed_m_s, accept_radius_m=self.scenario.leader.accept_radius_m
        )
        guidance = WaypointGuidance(waypoints, config)
        if old is not None:
            guidance.index[:] = old.index
        guidance.index[restarted] = 0
        return guidance

    # -- stepping ----------------------------------------------------------------------------------
    @property
    def role(self) -> np.ndarray:
        """(G, N) FOLLOWER / LEADER."""
        role = np.zeros((self.groups, self.n), dtype=np.int64)
        rows = np.flatnonzero(self.leader >= 0)
        role[rows, self.leader[rows]] = LEADER
        return role

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        """actions (D, dims) in [-1, 1]. Returns obs (D, size), reward (D,), terminated (D,), truncated (D,), info."""
        sim, sc, G, N = self.sim, self.scenario, self.groups, self.n
        actions = np.asarray(actions, dtype=np.float64).reshape(self.count, self.action_spec.dims)
        frame = sim.sensors_frame
        alive_before = sim.active.copy()
        velocity = action_to_velocity(self.action_spec, np.nan_to_num(actions), frame.pose.yaw_rad)
        if self.wall_shield:  # as the onboard loop does
            velocity = shield_velocity(velocity, frame.rays_m, frame.ray_dirs_world)
        # Planar actions fly at the spawn altitude (altitude hold); 3-D actions command the climb rate.
        hold = sc.swarm.spawn.altitude_m if self.action_spec.dims == 2 else np.nan
        altitude = np.full(self.count, hold)
        role = self.role.reshape(-1)
        if sc.leader.enabled:
            velocity, altitude = self._fly_leaders(frame, velocity, altitude)
        self._fail_leaders()
        result = self.last_result = sim.step(velocity, altitude_sp=altitude)
        self.tick += 1
        alive = sim.active.reshape(G, N)
        pos = sim.state.pos.reshape(G, N, 3)
        distance = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
        # What the drones know: sensing, counts and swarm views come from the estimates.
        estimate = frame.pose.pos_m.reshape(G, N, 3)
        est_distance = np.linalg.norm(estimate[:, :, None, :] - estimate[:, None, :, :], axis=-1)
        both = alive[:, :, None] & alive[:, None, :] & ~np.eye(N, dtype=bool)
        sensed = both & (est_distance <= self.radii.sense_m)
        self.sensed[:, :, 0] = self.sensed[:, :, 1]
        self.sensed[:, :, 1] = sensed.sum(axis=2)
        self.sensed[:, :, 2] = np.maximum(self.sensed[:, :, 2], self.sensed[:, :, 1])
        events = self.membership.update(sensed, est_distance)
        rewards = compute_rewards(
            sc.rewards,
            self.radii,
            distance_m=distance,
            alive=alive_before.reshape(G, N),
            membership=self.membership,
            events=events,
            collision=result.collision.reshape(G, N),
            sensed_prev=self.sensed[:, :, 0],
            sensed_now=self.sensed[:, :, 1],
            sensed_largest=self.sensed[:, :, 2],
            rays_m=frame.rays_m.reshape(G, N, -1),
            ray_range_m=self.obs_spec.ray_range_m,
            leader=self.leader,
        )
        self.membership.remove(result.crashed.reshape(G, N))  # after its last rewards: out of every view
        leader_mask = (role == LEADER).reshape(G, N)
        rewards = {name: np.where(leader_mask, 0.0, value) for name, value in rewards.items()}
        if sc.leader.enabled:
            self._take_over(alive, sensed)
        self.tracker.update(
            pos_m=pos,
            alive=alive,
            distance_m=distance,
            collision=result.collision.reshape(G, N),
            crashed=result.crashed.reshape(G, N),
            excused=~sim.motors_on.reshape(G, N),
            leader=self.leader,
            rewards=rewards,
            time_s=self.tick * self.tick_s,
        )
        terminated = result.crashed.copy()
        truncated = np.zeros(self.count, dtype=bool)
        followers_alive = (alive & ~leader_mask).any(axis=1)
        ended = (self.tick >= self.episode_ticks) | ~followers_alive
        finished = np.flatnonzero(ended)
        metrics = {int(g): self.tracker.finish(g) for g in finished.tolist()}
        if finished.size:
            in_ended = np.repeat(ended, N)
            truncated |= in_ended & alive.reshape(-1) & (self.tick >= self.episode_ticks).repeat(N)
            terminated |= in_ended & alive.reshape(-1) & ~truncated
        obs = self.observe()
        terminal = None
        if finished.size and self.auto_reset:
            terminal = obs.copy()
            self._start(finished)
            obs = self.observe()
        flat_rewards = {name: value.reshape(-1) for name, value in rewards.items()}
        info = StepInfo(
            flat_rewards, sim.active.copy(), result.crashed.copy(), self.role.reshape(-1), finished, metrics, terminal
        )
        return obs, flat_rewards["total"].astype(np.float32), terminated, truncated, info

    def _fly_leaders(self, frame, velocity: np.ndarray, altitude: np.ndarray):
        """The scripted leaders replace their own actions with waypoint guidance (one guidance row per area)."""
        N = self.n
        has = self.leader >= 0
        drones = np.arange(self.groups) * N + np.where(has, self.leader, 0)
        pose = frame.pose.pos_m
        neighbours = self.sim.area_neighbours(pose)[drones]
        command, command_altitude = self.guidance.command(
            pose[drones], neighbours, frame.rays_m[drones], frame.ray_dirs_world[drones]
        )
        velocity, altitude = velocity.copy(), altitude.copy()
        velocity[drones[has]] = command[has]
        altitude[drones[has]] = command_altitude[has]
        reached = np.minimum(self.guidance.index, self._waypoints.shape[1])
        for g in np.flatnonzero(has).tolist():
            area = self.tracker.areas[g]
            area.waypoints_reached = int(reached[g])
            if self.guidance.finished[g] and area.mission_done_s is None:
                area.mission_done_s = float(self.tick[g] * self.tick_s)
        return velocity, altitude

    def _fail_leaders(self) -> None:
        due = (self.failure_tick >= 0) & (self.tick + 1 >= self.failure_tick) & ~self.failed & (self.leader >= 0)
        for g in np.flatnonzero(due).tolist():
            self.sim.motors_on[g * self.n + self.leader[g]] = False
            self.failed[g] = True
            self.tracker.areas[g].leader_failed_s = float(self.tick[g] * self.tick_s)  # motors off from now

    def _take_over(self, alive: np.ndarray, sensed: np.ndarray) -> None:
        """Followers notice a silent leader after the timeout and elect a new one (flightstack's rule)."""
        G, N = self.groups, self.n
        rows = np.arange(G)
        has = self.leader >= 0
        index = np.where(has, self.leader, 0)
        flying = has & alive[rows, index] & self.sim.motors_on.reshape(G, N)[rows, index]
        self.monitor.observe(flying, self.tick_s)
        lost = self.monitor.failed & has
        if not lost.any():
            return
        voters = alive & self.sim.motors_on.reshape(G, N)
        # What the drones know: the route's progress from the estimates, as for the sensing.
        estimate = self.sim.sensors_frame.pose.pos_m.reshape(G, N, 3)
        progress = route_progress(self._waypoints, estimate)
        new = elect_leader(sensed, voters, np.where(lost, -1, self.leader), progress)
        took_over = lost & (new >= 0)
        assert self.guidance is not None  # a leader exists only with the leader enabled
        self.guidance.resume(estimate[rows, np.maximum(new, 0)], took_over & (new != self.leader))
        for g in np.flatnonzero(took_over).tolist():
            self.leader[g] = new[g]
            area = self.tracker.areas[g]
            if area.leader_failed_s is not None and area.takeover_s is None:
                area.takeover_s = float(self.tick[g] * self.tick_s) - area.leader_failed_s
        self.monitor.reset(lost & (new >= 0))
        self.leader[lost & (new < 0)] = -1

    # -- observations ------------------------------------------------------------------------------
    def observe(self) -> np.ndarray:
        G, N = self.groups, self.n
        frame = self.sim.sensors_frame
        noise = self.obs_rng.normal(0.0, 1.0, (self.count, 3)) * self.scenario.observation.velocity_sigma_m_s
        leader_wp = self.guidance.targets() if self.guidance is not None else np.zeros((G, 3))
        inputs = ObservationInputs(
            pos_m=frame.pose.pos_m.reshape(G, N, 3),
            vel_m_s=(self.sim.state.vel + noise).reshape(G, N, 3),
            yaw_rad=frame.pose.yaw_rad.reshape(G, N),
            alive=self.sim.active.reshape(G, N),
            rays_m=frame.rays_m.reshape(G, N, -1),
            geofence_m=self.geofence,
            sensed_counts=self.sensed,
            leader=self.leader.copy(),
            leader_waypoint_m=leader_wp,
            role=self.role,
        )
        return build_observations(self.obs_spec, inputs, self.obs_rng).reshape(self.count, -1)

    def close(self) -> None:
        self.sim.close()


__all__ = ["FOLLOWER", "LEADER", "REWARD_COMPONENTS", "StepInfo", "SwarmEnvCore"]
