"""The in-process simulator vehicle backend: one simulated world, N `VehicleLink`s, N onboard loops.

`SimWorld` owns one area of a scenario (a `SwarmEnvCore` sets it up, so that spawn, waypoints, the leader
failure time and the episode metrics are exactly the environment's for the same seed) and steps it with the
setpoints its `SimVehicleLink`s were sent. Two ways to run it:

- lockstep (`LockstepClock`): simulated time. The world steps one tick when every connected vehicle's loop
  is waiting on the clock, so N loops and the world advance together, as fast as the CPU allows, and the
  outcome does not depend on how long any tick took;
- real time (`run_realtime`, with the wall clock): a task steps the world every tick on absolute deadlines
  and the loops run on their own deadlines, offset within the tick.

What a vehicle reports (`SimVehicleLink.telemetry`) comes from the simulator's sensor frame: the late,
noisy pose fix with its stamp, the range rays, the downward range and the accelerometer. The accelerometer
is rotated to world with the simulated attitude, standing in for the vehicle's own attitude estimate (the
flight controller's, which MAVLink telemetry reports too). Ground truth is used for the metrics only.

Scripted events: at the scenario's leader failure time the world cuts the motors of the swarm's leader;
its vehicle then reports itself disarmed and its loop stops (and with it its peer messages). A drone that
crashes is reported the same way. `fly_swarm` runs a whole mission: world, peer links (one Zenoh session
per drone on loopback), loops, logs and metrics.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import json
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from flightstack.brief import MissionBrief
from flightstack.config import ConfigError
from flightstack.estimation import NeighbourConfig, NeighbourTracks, OwnStateConfig, OwnStateEstimator
from flightstack.flightlog import FlightLog
from flightstack.loop import DroneLoop, LoopConfig, LoopStats, settle_heap
from flightstack.peer import PeerLink, zenoh_config
from flightstack.policy_runtime import load_policy, resolve_policy
from flightstack.ports import free_ports
from flightstack.safety import SafetyMonitor
from flightstack.scenario import Scenario, load_scenario, scenario_to_dict
from flightstack.vehicle import Clock, Setpoint, SetpointKind, Telemetry, VehicleError, VehicleTimeout, WallClock

from .env import SwarmEnvCore

LOCKSTEP, REALTIME = "lockstep", "realtime"
POSITION_GAIN_PER_S = 1.0  # the backend's position hold: m/s of velocity per metre of error
POSITION_SPEED_LIMIT_M_S = 0.5
LAND_SPEED_M_S = 0.3
TOUCHDOWN_M = 0.08  # motors stop when the pose fix is this low while landing (before the frame touches down)
TAKEOFF_TOLERANCE_M = 0.1
LOCKSTEP_PEER_SYNC_S = 0.2  # wall time a lockstep tick waits for its peers' states of the previous tick
_EPS_S = 1e-9


class LockstepClock:
    """Simulated time for lockstep: `sleep_until` returns once the world has stepped to that time, and the
    world steps only when every participant (a connected vehicle's loop) is asleep on this clock."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._waiters: list[tuple[float, int, asyncio.Future]] = []
        self._order = itertools.count()

    def now(self) -> float:
        return self._world.time_s

    async def sleep_until(self, t_s: float, precise: bool = False) -> None:
        if t_s <= self.now() + _EPS_S:
            await asyncio.sleep(0)
            return
        future = asyncio.get_running_loop().create_future()
        entry = (t_s, next(self._order), future)
        heapq.heappush(self._waiters, entry)
        self.advance()
        try:
            await future
        except asyncio.CancelledError:
            if entry in self._waiters:
                self._waiters.remove(entry)
                heapq.heapify(self._waiters)
            raise

    def advance(self) -> None:
        """Step the world while every participant waits, waking each waiter whose time has come."""
        while self._waiters and len(self._waiters) >= self._world.participants:
            self._world.step()
            while self._waiters and self._waiters[0][0] <= self.now() + _EPS_S:
                _, _, future = heapq.heappop(self._waiters)
                if not future.done():
                    future.set_result(None)


class SimWorld:
    """One area of a scenario flown by N simulated vehicles (drone i of the swarm is `vehicle(i)`)."""

    def __init__(self, scenario: Scenario | str | Path, seed: int | None = None, mode: str = LOCKSTEP, **overrides):
        if mode not in (LOCKSTEP, REALTIME):
            raise ValueError(f"mode must be {LOCKSTEP!r} or {REALTIME!r}, got {mode!r}")
        self.core = SwarmEnvCore(scenario, seed=seed, auto_reset=False, **{**overrides, "areas": 1})
        self.sim = self.core.sim
        self.scenario = self.core.scenario
        self.mode = mode
        self.n = self.core.n
        self.tick_s = self.core.tick_s
        self.episode_ticks = self.core.episode_ticks
        self.ticks = 0
        self.clock: Clock = LockstepClock(self) if mode == LOCKSTEP else WallClock()
        self._t0_s = 0.0 if mode == LOCKSTEP else time.monotonic()
        self.time_s = self._t0_s
        self.participants = 0
        self.finished = asyncio.Event()
        self.metrics: dict | None = None
        # What the swarm's software says of its mission (leader id, waypoints reached, mission finished):
        # the metrics need it and only the loops know it. `fly_swarm` sets it.
        self.mission_probe: Callable[[], tuple[int, int, bool]] | None = None
        self.leader = 0 if self.scenario.leader.enabled else -1
        self._failed_leader: int | None = None
        self._spawn_altitude_m = self.scenario.swarm.spawn.altitude_m
        self._setpoints: list[Setpoint | None] = [None] * self.n
        self._frame_time_s = self.time_s
        self._refresh_telemetry()
        self.vehicles = [SimVehicleLink(self, i) for i in range(self.n)]

    # -- what the drones are told ----------------------------------------------------------------
    @property
    def brief(self) -> MissionBrief:
        """What every drone of this world is told (the same brief a ground station draws for this seed)."""
        return self.sim.briefs[0]

    def vehicle(self, drone_id: int) -> SimVehicleLink:
        return self.vehicles[drone_id]

    # -- stepping --------------------------------------------------------------------------------
    def step(self) -> None:
        """One tick: the vehicles' setpoints through the physics, then the metrics. After the episode the
        clock still advances (so nothing waiting on it hangs) but nothing moves."""
        self.ticks += 1
        self.time_s = self._t0_s + self.ticks * self.tick_s
        if self.finished.is_set():
            return
        core, sim, n = self.core, self.sim, self.n
        leader, reached, mission_done = self.mission_probe() if self.mission_probe else (self.leader, 0, False)
        self.leader = leader
        area = core.tracker.areas[0]
        tick = self.ticks - 1
        # The probe reads the loops' decisions of tick `tick`: a takeover dates from then.
        if self._failed_leader is not None and leader not in (-1, self._failed_leader) and area.takeover_s is None:
            area.takeover_s = tick * self.tick_s - area.leader_failed_s
        if leader >= 0:
            area.waypoints_reached = reached
            if mission_done and area.mission_done_s is None:
                area.mission_done_s = tick * self.tick_s
        due = core.failure_tick[0]
        if due >= 0 and tick + 1 >= due and self._failed_leader is None and leader >= 0:
            sim.motors_on[leader] = False
            self._failed_leader = leader
            area.leader_failed_s = tick * self.tick_s
        velocity, yaw_rate, altitude = self._commands()
        result = sim.step(velocity, yaw_rate, altitude)
        self._refresh_telemetry()
        alive = sim.active.reshape(1, n)
        pos = sim.state.pos.reshape(1, n, 3)
        distance = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
        core.tracker.update(
            pos_m=pos,
            alive=alive,
            distance_m=distance,
            collision=result.collision.reshape(1, n),
            crashed=result.crashed.reshape(1, n),
            excused=~sim.motors_on.reshape(1, n),
            leader=np.array([leader]),
            rewards={},
            time_s=np.array([self.ticks * self.tick_s]),
        )
        followers = alive[0].copy()
        if leader >= 0:
            followers[leader] = False
        if self.ticks >= self.episode_ticks or not followers.any():
            self.metrics = core.tracker.finish(0)
            self.finished.set()

    async def run_realtime(self) -> None:
        """Step the world on the wall clock at the tick rate until the episode ends (cancel to stop early)."""
        if self.mode != REALTIME:
            raise RuntimeError("run_realtime needs a world made with mode='realtime'")
        clock = self.clock
        while not self.finished.is_set():
            await clock.sleep_until(self._t0_s + (self.ticks + 1) * self.tick_s)
            self.step()

    def restart_clock(self) -> None:
        """Real time: let the episode's time zero be now (call just before the loops and `run_realtime`)."""
        if self.mode == REALTIME and self.ticks == 0:
            self._t0_s = time.monotonic()
            self.time_s = self._frame_time_s = self._t0_s
            self._refresh_telemetry()

    @property
    def start_s(self) -> float:
        """Clock time of tick 0."""
        return self._t0_s

    def _commands(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) velocity, (N,) yaw rate and (N,) altitude setpoints for the simulator from the vehicles'."""
        n = self.n
        velocity = np.zeros((n, 3))
        yaw_rate = np.zeros(n)
        altitude = np.full(n, np.nan)
        fix = self.sim.sensors_frame.pose.pos_m
        for i, setpoint in enumerate(self._setpoints):
            if setpoint is None:  # armed, no offboard setpoint yet: hold the takeoff altitude
                altitude[i] = self._spawn_altitude_m
            elif setpoint.kind is SetpointKind.VELOCITY:
                velocity[i] = setpoint.velocity_m_s
                yaw_rate[i] = setpoint.yaw_rate_rad_s
                if setpoint.altitude_m is not None:
                    altitude[i] = setpoint.altitude_m
            elif setpoint.kind is SetpointKind.POSITION:
                error = np.asarray(setpoint.position_m) - fix[i]
                pull = POSITION_GAIN_PER_S * error[:2]
                speed = np.linalg.norm(pull)
                velocity[i, :2] = pull * min(1.0, POSITION_SPEED_LIMIT_M_S / max(speed, 1e-12))
                altitude[i] = setpoint.position_m[2]
            elif setpoint.kind is SetpointKind.LAND:
                velocity[i, 2] = -LAND_SPEED_M_S
                if fix[i, 2] < TOUCHDOWN_M:
                    self.sim.motors_on[i] = False
            # HOVER: zero velocity, altitude NaN (the climb rate is held at zero)
        return velocity, yaw_rate, altitude

    def _refresh_telemetry(self) -> None:
        """Per-tick arrays every vehicle's telemetry is cut from (batched over the drones)."""
        frame = self.sim.sensors_frame
        q = self.sim.state.quat
        x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        rotation = np.stack(
            [
                np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
                np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
                np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
            ],
            axis=1,
        )
        accel = np.einsum("dij,dj->di", rotation, frame.accel_m_s2)
        accel[:, 2] -= self.sim.profile.gravity_m_s2
        self._accel_world = accel
        self._tilt_cos = rotation[:, 2, 2].copy()
        self._fix_pos = frame.pose.pos_m.copy()
        self._fix_stamp = self.time_s - frame.pose.age_s
        self._yaw = frame.pose.yaw_rad.copy()
        self._range_down = frame.range_down_m.copy()
        self._rays = frame.rays_m.copy()
        self._up = self.sim.active & self.sim.motors_on
        self._frame_time_s = self.time_s

    def command(self, drone_id: int, setpoint: Setpoint) -> None:
        """What drone `drone_id` flies from the next step on (its vehicle link's `send`)."""
        self._setpoints[drone_id] = setpoint

    def is_up(self, drone_id: int) -> bool:
        """The drone flies: not crashed, motors on (its vehicle reports itself armed)."""
        return bool(self._up[drone_id])

    def telemetry(self, drone_id: int) -> Telemetry:
        """What drone `drone_id`'s vehicle reports after the last step."""
        i = drone_id
        return Telemetry(
            stamp_s=self._frame_time_s,
            position_m=self._fix_pos[i].copy(),
            position_stamp_s=float(self._fix_stamp[i]),
            yaw_rad=float(self._yaw[i]),
            accel_world_m_s2=self._accel_world[i].copy(),
            range_down_m=float(self._range_down[i]),
            tilt_cos=float(self._tilt_cos[i]),
            rays_m=self._rays[i].copy(),
            armed=bool(self._up[i]),
            in_air=bool(self._up[i]),
        )

    def close(self) -> None:
        self.core.close()


class SimVehicleLink:
    """`flightstack.vehicle.VehicleLink` for drone `drone_id` of a `SimWorld`. Simulated drones start in
    hover at the spawn altitude, armed, so `connect`, `arm` and `takeoff` return at once there."""

    def __init__(self, world: SimWorld, drone_id: int) -> None:
        self.world = world
        self.drone_id = drone_id
        self._connected = False
        self._closed = False

    async def connect(self, timeout_s: float = 10.0) -> None:
        if self._closed:
            raise VehicleError(f"sim vehicle {self.drone_id}: link closed")
        if not self._connected:
            self._connected = True
            self.world.participants += 1

    async def arm(self) -> None:
        self._require_up("arm")

    async def takeoff(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        self._require_up("takeoff")
        world = self.world
        deadline = world.clock.now() + timeout_s
        while abs(self.telemetry().position_m[2] - altitude_m) > TAKEOFF_TOLERANCE_M:
            if world.clock.now() > deadline:
                raise VehicleTimeout(f"sim vehicle {self.drone_id}: not at {altitude_m} m within {timeout_s} s")
            await world.clock.sleep_until(world.clock.now() + world.tick_s)

    async def send(self, setpoint: Setpoint) -> None:
        self._require_up(f"send {setpoint.kind.value}")
        self.world.command(self.drone_id, setpoint)

    def telemetry(self) -> Telemetry:
        return self.world.telemetry(self.drone_id)

    async def land(self, timeout_s: float = 30.0) -> None:
        world = self.world
        deadline = world.clock.now() + timeout_s
        if self.telemetry().armed:
            world.command(self.drone_id, Setpoint(SetpointKind.LAND))
        while self.telemetry().armed:
            if world.clock.now() > deadline:
                raise VehicleTimeout(f"sim vehicle {self.drone_id}: not landed within {timeout_s} s")
            await world.clock.sleep_until(world.clock.now() + world.tick_s)

    async def close(self) -> None:
        if self._connected and not self._closed:
            self.world.participants -= 1
            if isinstance(self.world.clock, LockstepClock):
                self.world.clock.advance()
        self._closed = True

    def _require_up(self, what: str) -> None:
        if not self._connected or self._closed:
            raise VehicleError(f"sim vehicle {self.drone_id}: {what} on a link that is not connected")
        if not self.world.is_up(self.drone_id):
            raise VehicleError(f"sim vehicle {self.drone_id}: {what} refused, the vehicle is down (disarmed)")


# ---------------------------------------------------------------------------------------------- a mission


def loop_config(world: SimWorld, drone_id: int) -> LoopConfig:
    """Drone `drone_id`'s config from the world's brief; in lockstep each tick waits for its peers' states."""
    sync_s = LOCKSTEP_PEER_SYNC_S if world.mode == LOCKSTEP else 0.0
    return world.brief.loop_config(drone_id, peer_sync_timeout_s=sync_s)


def consensus(loops: list[DroneLoop]) -> tuple[int, int, bool]:
    """(leader, waypoints reached, mission finished) as most running loops see it (the world's metrics)."""
    running = [loop for loop in loops if loop.running]
    if not running:
        return -1, 0, False
    leader = Counter(loop.leader_id for loop in running).most_common(1)[0][0]
    reporter = next((loop for loop in running if loop.drone_id == leader), running[0])
    return leader, reporter.waypoints_reached, reporter.mission_finished


async def fly_swarm(
    scenario: Scenario | str | Path,
    *,
    seed: int | None = None,
    mode: str = LOCKSTEP,
    policy: str = "baseline",
    out_dir: Path | None = None,
    overrides: dict | None = None,
    swarm: str = "sim",
    lease_ms: int = 500,
    connect_timeout_s: float = 10.0,
) -> dict:
    """Fly one episode: a SimWorld, one DroneLoop per drone each with its own Zenoh session (peers on loopback
    free ports, a full mesh). In out_dir (a new run directory): the resolved scenario (scenario.yaml), the
    flight logs (drone_<i>.jsonl) and the report (metrics.json). Returns the report: the episode metrics
    and every loop's timing statistics."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    policy_source = resolve_policy(policy)
    if out_dir is not None:
        out_dir = Path(out_dir)
        if any(out_dir.glob("drone_*.jsonl")):
            raise ConfigError("--out", str(out_dir), "already holds flight logs: choose a new run directory")
        out_dir.mkdir(parents=True, exist_ok=True)
    world = SimWorld(scenario, seed=seed, mode=mode, **(overrides or {}))
    if out_dir is not None:
        resolved = scenario_to_dict(world.scenario) | {"seed": world.sim.episode_seed[0]}
        (out_dir / "scenario.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))
    n = world.n
    core = world.core
    try:  # before any peer link starts, so that a refused policy file costs nothing
        policies = [load_policy(policy_source, core.obs_spec, core.action_spec, core.radii) for _ in range(n)]
    except ConfigError:
        world.close()
        raise
    ports = free_ports(n)
    endpoints = [f"tcp/127.0.0.1:{port}" for port in ports]
    links: list[PeerLink] = []
    logs: list[FlightLog] = []
    loops: list[DroneLoop] = []
    tasks: list[asyncio.Task] = []
    started = time.perf_counter()
    try:
        for i in range(n):
            config = zenoh_config([endpoints[i]], endpoints[:i], lease_ms=lease_ms)
            link = PeerLink(swarm, i, config, clock=world.clock.now)
            link.start()
            links.append(link)
        await _wait_for_mesh(links, connect_timeout_s)
        profile = world.sim.profile
        for i in range(n):
            config = loop_config(world, i)
            log = None
            if out_dir is not None:
                header = {
                    "drone_id": i,
                    "scenario": world.scenario.name,
                    "seed": seed,
                    "mode": mode,
                    "policy": policy,
                    "obs_spec": config.obs_spec.spec_id,
                    "action_spec": config.action_spec.spec_id,
                    "rate_hz": config.rate_hz,
                    "swarm_size": n,
                }
                log = FlightLog(out_dir / f"drone_{i}.jsonl", header)
                logs.append(log)
            loops.append(
                DroneLoop(
                    config,
                    vehicle=world.vehicle(i),
                    peers=links[i],
                    policy=policies[i],
                    safety=SafetyMonitor(world.brief.safety_config()),
                    clock=world.clock,
                    estimator=OwnStateEstimator(OwnStateConfig.from_profile(profile)),
                    tracks=NeighbourTracks(NeighbourConfig.from_profile(profile)),
                    log=log,
                )
            )
        world.mission_probe = lambda: consensus(loops)
        for vehicle in world.vehicles:  # all participants of lockstep before the first loop waits
            await vehicle.connect()
        settle_heap()
        world.restart_clock()
        duration_s = world.episode_ticks * world.tick_s
        for i, loop in enumerate(loops):
            # Real time: the loops' ticks are spread over the tick after the world's step, so that they
            # do not queue behind each other on the one event loop.
            offset = world.tick_s * (i + 1) / (n + 1) if mode == REALTIME else 0.0
            tasks.append(asyncio.create_task(loop.run(start_s=world.start_s + offset, duration_s=duration_s)))
        helpers = [asyncio.create_task(_stop_at_episode_end(world, loops))]
        if mode == REALTIME:
            helpers.append(asyncio.create_task(world.run_realtime()))
        try:
            stats = await asyncio.gather(*tasks)
        finally:
            for helper in helpers:
                helper.cancel()
            await asyncio.gather(*helpers, return_exceptions=True)
        if world.metrics is None:  # every loop stopped before the episode's end
            world.metrics = world.core.tracker.finish(0)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for log in logs:
            log.close()
        for link in links:
            link.close()
        world.close()
    report = {
        "scenario": world.scenario.name,
        "seed": seed,
        "mode": mode,
        "policy": policy,
        "drones": n,
        "wall_s": round(time.perf_counter() - started, 2),
        "metrics": world.metrics,
        "loops": [s.summary() for s in stats],
        "timing": LoopStats.merged(stats).summary(),
    }
    if out_dir is not None:
        (out_dir / "metrics.json").write_text(json.dumps(report, indent=2))
    return report


async def _stop_at_episode_end(world: SimWorld, loops: list[DroneLoop]) -> None:
    await world.finished.wait()
    for loop in loops:
        loop.stop("episode over")


async def _wait_for_mesh(links: list[PeerLink], timeout_s: float) -> None:
    """Until every link sees every other one alive (liveliness), polling; TimeoutError after timeout_s."""
    ids = {link.drone_id for link in links}
    deadline = time.monotonic() + timeout_s
    while not all(link.alive_peers() >= ids - {link.drone_id} for link in links):
        if time.monotonic() > deadline:
            missing = {link.drone_id: sorted(ids - {link.drone_id} - link.alive_peers()) for link in links}
            raise TimeoutError(f"peer mesh incomplete after {timeout_s} s, missing {missing}")
        await asyncio.sleep(0.005)


__all__ = [
    "LOCKSTEP",
    "REALTIME",
    "LockstepClock",
    "SimVehicleLink",
    "SimWorld",
    "consensus",
    "fly_swarm",
    "loop_config",
]
