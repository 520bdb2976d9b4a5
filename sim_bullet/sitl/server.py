"""N SITL vehicles in one simulated world, served on one thread.

`SitlServer` owns a `SwarmSim` (one area, N drones resting on the floor at the scenario's spawn points,
ground contact never a crash) and N `SitlVehicle`s. One loop does everything, so nothing is shared between
threads: it reads every waiting datagram, steps the world, and sends the telemetry that is due. Nothing one
vehicle does can stop that loop: an exception in a vehicle's datagrams, streams or commander is caught and
counted there (`SitlServer.vehicle_errors`), and a commander that fails or answers a velocity that is not
finite holds its vehicle still for that tick.

Clocks. Telemetry streams and heartbeats always run on the wall clock (MAVSDK drops a vehicle after 3 s of
silence). The vehicles' own timers (offboard loss, land detection, auto-disarm, battery, time_boot_ms) run
on the simulated clock, as PX4's do in lockstep.
- realtime: the world steps one policy tick whenever a tick of wall time has passed;
- lockstep: the world steps only when told: `step_world(ticks)` from any thread (an external driver, e.g. a
  fleet runner with a simulated clock), or, from the CLI, a driver that advances it at `speed` times the
  wall clock. While the world waits, the vehicles keep talking, and no simulated time passes, so no
  offboard-loss failsafe fires while a paused driver thinks.

Ground truth as it flies: with `SitlConfig.journal` every tick appends one line to a JSON Lines file (a
header line, then the simulated time, each drone's position, velocity and alive flag, and the tick's
collisions), written through to the operating system at once. A SITL killed with SIGKILL leaves a record
up to its last tick; `read_journal` reads it, skipping a last line cut off mid-write.

Frames: the local NED frame of every vehicle is the shared world frame (the arena's, as with motion capture
or Lighthouse), not a per-vehicle EKF origin; GLOBAL_POSITION_INT places that frame at `GeoOrigin`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from flightstack.scenario import Scenario, load_scenario, with_overrides

from ..sim import FlightRecorder, SwarmSim, yaw_of
from ..world import KIND_NAMES, NONE
from .battery import BatteryModel
from .frames import GeoOrigin
from .params import ParamStore, default_params
from .px4_modes import Commander, Guidance, VehicleState
from .vehicle import Link, SitlVehicle

JOURNAL_SCHEMA = "sitl.flight.v1"


@dataclass
class SitlConfig:
    """Everything `sim-bullet sitl` takes; the defaults are PX4 SITL's ports."""

    vehicles: int = 1
    scenario: str | Path | Scenario = "formation"
    lockstep: bool = False
    speed: float = 1.0  # lockstep driver of run_sitl: simulated seconds per wall second
    host: str = "127.0.0.1"  # where the vehicles send to
    offboard_port_base: int = 14540  # vehicle i sends its offboard/API link to base + i ...
    offboard_ports: tuple[int, ...] | None = None  # ... or to these ports, one per vehicle
    gcs_port: int | None = 14550  # every vehicle's GCS link; None: no GCS link
    gcs_ports: tuple[int, ...] | None = None  # ... or one port per vehicle (a telemetry radio each) instead
    bind_host: str = "127.0.0.1"  # the vehicles' own sockets (ephemeral ports)
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameter overrides for every vehicle
    seed: int | None = None
    scenario_overrides: dict = field(default_factory=dict)
    record: bool = False  # keep the ground-truth flight for `write_record` (plots, GIF, metrics)
    journal: str | Path | None = None  # append the ground truth to this JSON Lines file every tick
    signing_keys: dict[int, bytes] | None = None  # vehicle index -> its MAVLink 2 signing key: signing on
    spawn_m: tuple[tuple[float, float], ...] | None = None  # each vehicle's start (east, north); None: the scenario's
    battery_soc: tuple[float, ...] | None = None  # each vehicle's starting state of charge; None: full


class SitlServer:
    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        if config.vehicles < 1:
            raise ValueError(f"need at least one vehicle, got {config.vehicles}")
        if config.offboard_ports is not None and len(config.offboard_ports) != config.vehicles:
            raise ValueError(f"offboard_ports names {len(config.offboard_ports)} ports for {config.vehicles} vehicles")
        ports = config.offboard_ports or range(config.offboard_port_base, config.offboard_port_base + config.vehicles)
        if config.gcs_ports is not None and len(config.gcs_ports) != config.vehicles:
            raise ValueError(f"gcs_ports names {len(config.gcs_ports)} ports for {config.vehicles} vehicles")
        gcs = list(config.gcs_ports or ()) + ([] if config.gcs_port is None else [config.gcs_port])
        for port in [*ports, *gcs]:
            if not 1 <= port <= 65535:
                raise ValueError(f"UDP port {port} is outside [1, 65535]")
        for what, values in (("spawn_m", config.spawn_m), ("battery_soc", config.battery_soc)):
            if values is not None and len(values) != config.vehicles:
                raise ValueError(f"{what} has {len(values)} entries for {config.vehicles} vehicles")
        if config.battery_soc is not None and not all(0.0 <= soc <= 1.0 for soc in config.battery_soc):
            raise ValueError(f"battery_soc must lie in [0, 1], got {config.battery_soc}")
        if not (math.isfinite(config.speed) and config.speed > 0):
            raise ValueError(f"speed must be a positive number (simulated s per wall s), got {config.speed}")
        overrides = {**config.scenario_overrides, "swarm.drones": config.vehicles, "areas": 1}
        if isinstance(config.scenario, Scenario):
            scenario = with_overrides(config.scenario, **overrides)
        else:
            scenario = load_scenario(config.scenario, **overrides)
        crash_on = [kind for kind in scenario.physics.crash_on if kind != "ground"]
        self.scenario = scenario = with_overrides(scenario, **{"physics.crash_on": crash_on})
        self.sim = SwarmSim(scenario, seed=config.seed)
        self.tick_s = self.sim.tick_s
        self.rest_z = self.sim.profile.airframe.rest_height_m
        self._place_on_ground()
        self.battery = BatteryModel(self.sim.profile, self.sim.count)
        if config.battery_soc is not None:
            self.battery.soc[:] = config.battery_soc
        self.sim_time_s = 0.0
        self.ticks = 0
        self._lock = threading.Lock()
        self._pending_ticks = 0
        self._ticks_done = threading.Condition(self._lock)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.vehicles: list[SitlVehicle] = []
        self._journal: TextIO | None = None
        self.vehicle_errors = [0] * config.vehicles  # exceptions caught in each vehicle's part of the loop
        try:
            for i in range(config.vehicles):
                self.vehicles.append(self._make_vehicle(i))
        except (OSError, ValueError):  # a socket that cannot be opened, a parameter default refused
            self.close()
            raise
        self._refresh_views()
        self.recorder = FlightRecorder(self.sim) if config.record else None
        if self.recorder is not None:
            self.recorder.sample()
        if config.journal is not None:
            try:
                self._journal = open(config.journal, "w", buffering=1, encoding="utf-8")
            except OSError:
                self.close()
                raise
            header = {"schema": JOURNAL_SCHEMA, "drones": self.sim.count, "tick_s": self.tick_s}
            self._journal.write(json.dumps(header) + "\n")
            self._write_journal(None)

    # -- construction ------------------------------------------------------------------------------
    def _place_on_ground(self) -> None:
        """Spawn points of the scenario (or `SitlConfig.spawn_m`), resting on the floor with the motors stopped."""
        s = self.sim.state
        if self.config.spawn_m is not None:
            s.pos[:, :2] = np.array(self.config.spawn_m, dtype=float)
        s.pos[:, 2] = self.rest_z
        s.vel[:] = 0.0
        s.omega[:] = 0.0
        s.rpm[:] = 0.0
        self.sim.motors_on[:] = False
        self.sim.sensors_frame = self.sim.sense()

    def _make_vehicle(self, i: int) -> SitlVehicle:
        c = self.config
        sysid = i + 1
        params = ParamStore(default_params(self.sim.profile, sysid), c.params)
        yaw = float(yaw_of(self.sim.state.quat[i : i + 1])[0])
        commander = Commander(params, self.sim.state.pos[i].copy(), yaw, self.sim.profile.controller.max_rate_yaw_rad_s)
        offboard_port = c.offboard_ports[i] if c.offboard_ports is not None else c.offboard_port_base + i
        links = [Link("offboard", sysid, (c.bind_host, 0), (c.host, offboard_port))]
        gcs_port = c.gcs_ports[i] if c.gcs_ports is not None else c.gcs_port
        if gcs_port is not None:
            links.append(Link("gcs", sysid, (c.bind_host, 0), (c.host, gcs_port)))
        key = (c.signing_keys or {}).get(i)
        if c.signing_keys is not None and key is None:
            raise ValueError(f"signing is on but vehicle {i} has no key (keys for {sorted(c.signing_keys)})")
        if key is not None:
            for link_id, link in enumerate(links):  # each link a signing channel of its own
                link.sign_with(key, link_id)
        return SitlVehicle(
            i,
            commander,
            params,
            c.origin,
            links,
            self.sim.sensors.ray_max_range_m,
            self.sim.profile.sensors.range_down.max_range_m,
        )

    # -- the loop ----------------------------------------------------------------------------------
    def tick(self) -> None:
        """Advance the world by one policy tick with every vehicle's commander in the loop."""
        sim = self.sim
        count = sim.count
        velocity = np.zeros((count, 3))
        yaw_rate = np.zeros(count)
        now = self.sim_time_s
        for i, vehicle in enumerate(self.vehicles):
            commander = vehicle.commander
            before = (commander.mode, commander.armed)
            try:
                guidance = commander.update(now, self._vehicle_state(i))
                if not (np.isfinite(guidance.velocity_m_s).all() and math.isfinite(guidance.yaw_rate_rad_s)):
                    raise ValueError(f"commander answered {guidance}")
            except Exception:  # one vehicle's fault never stops the world: it holds still this tick
                self.vehicle_errors[i] += 1
                guidance = Guidance(np.zeros(3), 0.0, bool(sim.motors_on[i]))
            if (commander.mode, commander.armed) != before:  # failsafe, takeoff done, auto-disarm
                vehicle.announce_state()
            velocity[i] = guidance.velocity_m_s
            yaw_rate[i] = guidance.yaw_rate_rad_s
            sim.motors_on[i] = guidance.motors_on
            if commander.reset_controller:
                commander.reset_controller = False
                for name in ("vel_integral", "rate_integral"):
                    getattr(sim.control, name)[i] = 0.0
                sim.control.prev_vel[i] = sim.state.vel[i]
                sim.control.prev_omega[i] = sim.state.omega[i]
                sim.control.yaw_setpoint[i] = yaw_of(sim.state.quat[i : i + 1])[0]
        result = sim.step(velocity, yaw_rate)
        if self.recorder is not None:
            self.recorder.sample(result)
        if self._journal is not None:
            self._write_journal(result)
        self.battery.step(self.tick_s, sim.dynamics.thrust_n, sim.motors_on & sim.active)
        self.sim_time_s += self.tick_s
        self.ticks += 1
        self._refresh_views()

    def _write_journal(self, result) -> None:
        """One line of ground truth (to 0.1 mm), as the tick that made it ends."""
        assert self._journal is not None
        s = self.sim.state
        line = {
            "t_s": round(self.sim.step_count * self.tick_s, 6),
            "pos_m": np.round(s.pos, 4).tolist(),
            "vel_m_s": np.round(s.vel, 4).tolist(),
            "alive": self.sim.active.tolist(),
        }
        hits = [] if result is None else np.flatnonzero(result.collision != NONE).tolist()
        if hits:
            line["collisions"] = [[d, KIND_NAMES[result.collision[d]]] for d in hits]
        self._journal.write(json.dumps(line) + "\n")

    def _vehicle_state(self, i: int) -> VehicleState:
        s = self.sim.state
        q = s.quat[i]
        tilt_cos = 1 - 2 * (q[0] * q[0] + q[1] * q[1])
        return VehicleState(
            position_m=s.pos[i].copy(),
            velocity_m_s=s.vel[i].copy(),
            yaw_rad=float(yaw_of(s.quat[i : i + 1])[0]),
            tilt_rad=math.acos(max(-1.0, min(1.0, tilt_cos))),
            height_m=float(s.pos[i, 2] - self.rest_z),
            alive=bool(self.sim.active[i]),
            battery_critical=bool(self.battery.critical[i]),
        )

    def _refresh_views(self) -> None:
        s = self.sim.state
        frame = self.sim.sensors_frame
        b = self.battery
        voltage, cell, low, critical = b.voltage_v, b.cell_voltage_v, b.low, b.critical
        remaining_s, consumed_mah, consumed_j = b.time_remaining_s(), b.consumed_mah, b.consumed_energy_j
        for i, vehicle in enumerate(self.vehicles):
            v = vehicle.view
            v.position_m = s.pos[i].copy()
            v.velocity_m_s = s.vel[i].copy()
            v.quat_xyzw = s.quat[i].copy()
            v.omega_flu = s.omega[i].copy()
            v.accel_flu = frame.accel_m_s2[i].copy()
            v.gyro_flu = frame.gyro_rad_s[i].copy()
            v.range_down_m = float(frame.range_down_m[i])
            v.rays_m = frame.rays_m[i].copy()
            v.alive = bool(self.sim.active[i])
            v.battery_voltage_v = float(voltage[i])
            v.battery_cell_v = float(cell[i])
            v.battery_current_a = float(b.current_a[i])
            v.battery_consumed_mah = float(consumed_mah[i])
            v.battery_consumed_j = float(consumed_j[i])
            v.battery_remaining = float(b.soc[i])
            v.battery_low = bool(low[i])
            v.battery_critical = bool(critical[i])
            v.battery_time_s = float(remaining_s[i])
            v.sim_time_s = self.sim_time_s
            vehicle.commander.now_s = self.sim_time_s

    def serve(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Run the loop on this thread until `stop` is set or `duration_s` of wall time has passed."""
        stop = stop or self._stop
        start = time.monotonic()
        next_tick = start
        sockets = [link.sock for v in self.vehicles for link in v.links] + [self._wake_r]
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                break
            for i, vehicle in enumerate(self.vehicles):
                self._guarded(i, vehicle.poll)
            if self.config.lockstep:
                self._run_pending_ticks()
            else:
                if now - next_tick > 0.5:  # fell far behind (a debugger, a stalled machine): do not race
                    next_tick = now
                while next_tick <= now:
                    self.tick()
                    next_tick += self.tick_s
            now = time.monotonic()
            for i, vehicle in enumerate(self.vehicles):
                self._guarded(i, lambda v=vehicle, t=now: v.send_due(t))
            wait = 0.01 if self.config.lockstep else max(0.0, min(0.01, next_tick - time.monotonic()))
            readable, _, _ = select.select(sockets, [], [], wait)
            if self._wake_r in readable:
                try:
                    while self._wake_r.recv(4096):
                        pass
                except BlockingIOError:
                    pass

    def _guarded(self, i: int, step) -> None:
        """One vehicle's part of the loop; an exception there is counted, never raised into the loop."""
        try:
            step()
        except Exception:
            self.vehicle_errors[i] += 1

    def _run_pending_ticks(self) -> None:
        with self._lock:
            pending, self._pending_ticks = self._pending_ticks, 0
        for _ in range(pending):
            self.tick()
        if pending:
            with self._lock:
                self._ticks_done.notify_all()

    def step_world(self, ticks: int = 1, wait: bool = True, timeout_s: float = 10.0) -> None:
        """Lockstep: ask the serving thread to advance the world by `ticks` policy ticks."""
        if not self.config.lockstep:
            raise RuntimeError("step_world is for lockstep servers; a realtime server steps itself")
        with self._lock:
            target = self.ticks + self._pending_ticks + ticks
            self._pending_ticks += ticks
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if wait:
            deadline = time.monotonic() + timeout_s
            with self._lock:
                while self.ticks < target:
                    left = deadline - time.monotonic()
                    if left <= 0 or not self._ticks_done.wait(left):
                        raise TimeoutError(f"world did not advance {ticks} ticks within {timeout_s} s")

    # -- background thread -------------------------------------------------------------------------
    def start(self) -> SitlServer:
        """Serve on a background thread (tests, in-process use)."""
        if self._thread is not None:
            raise RuntimeError("already started")
        self._stop.clear()

        def run() -> None:
            try:
                self.serve(self._stop)
            except BaseException as exc:  # surfaced by stop()
                self._error = exc

        self._thread = threading.Thread(target=run, name="sitl-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError("SITL server loop failed") from error

    def close(self) -> None:
        try:
            self.stop()
        finally:
            for vehicle in self.vehicles:
                vehicle.close()
            self._wake_r.close()
            self._wake_w.close()
            self.sim.close()
            if self._journal is not None:
                self._journal.close()

    def __enter__(self) -> SitlServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reporting ---------------------------------------------------------------------------------
    def write_record(self, out_dir: str | Path, gif: bool = True) -> dict:
        """The recorded ground truth as flight.npz, metrics.json, a trajectory PNG and a GIF; returns the
        metrics (collisions by kind, alley passage, spacing; the vehicles' final modes)."""
        from ..fly import flight_metrics
        from ..render import render_gif, render_trajectories_png

        if self.recorder is None:
            raise RuntimeError("this server records nothing: SitlConfig(record=True)")
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        record = self.recorder.record()
        record.save_npz(out / "flight.npz")
        metrics = flight_metrics(record, self.scenario, np.zeros(1))
        metrics.pop("waypoints_finished_fraction")  # the onboard loops fly the mission, not the simulator
        metrics["vehicles"] = self.summary()["vehicles"]
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        render_trajectories_png(record, out / "trajectories.png")
        if gif:
            render_gif(record, out / "flight.gif")
        return metrics

    def summary(self) -> dict:
        return {
            "vehicles": [
                {
                    "sysid": v.sysid,
                    "mode": v.commander.mode.name,
                    "armed": v.commander.armed,
                    "landed": v.commander.landed,
                    "position_m": [round(float(x), 3) for x in v.view.position_m],
                    "battery_remaining": round(v.view.battery_remaining, 4),
                    "failsafe": v.commander.failsafe,
                    "setpoints_received": v.setpoints_received,
                    "commands": {str(k): n for k, n in sorted(v.commands_seen.items())},
                    "errors": self.vehicle_errors[v.index],
                    "mission": {
                        "items": len(v.commander.mission.items),
                        "current": v.commander.mission.current,
                        "reached": v.commander.mission.reached,
                        "finished": v.commander.mission.finished,
                        **v.mission_protocol.stats,
                    },
                    "geofence": {"on": v.commander.geofence_on, "breaches": v.commander.fence_breaches},
                    "links": {
                        link.name: {"port": link.port, "remote": list(link.remote), **vars(link.stats)}
                        for link in v.links
                    },
                }
                for v in self.vehicles
            ],
            "sim_time_s": round(self.sim_time_s, 3),
            "ticks": self.ticks,
        }


def run_sitl(config: SitlConfig, duration_s: float | None = None, out_dir: str | Path | None = None) -> dict:
    """Serve until interrupted (SIGINT or SIGTERM) or for `duration_s` wall seconds (the headless short form);
    return a summary, and with `out_dir` write the recorded flight there (`SitlServer.write_record`).

    In lockstep, a driver thread advances the world at `config.speed` simulated seconds per wall second."""
    import signal

    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        config = dataclasses.replace(config, record=True, journal=config.journal or Path(out_dir) / "flight.jsonl")
    if threading.current_thread() is threading.main_thread():
        # A launcher's terminate() and Ctrl-C end it cleanly; SIGINT explicitly, since a background job inherits
        # it ignored.
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, signal.default_int_handler)
    with SitlServer(config) as server:
        stop = threading.Event()
        driver = None
        if config.lockstep:

            def drive() -> None:
                period = server.tick_s / max(config.speed, 1e-6)
                next_time = time.monotonic()
                while not stop.is_set():
                    try:
                        server.step_world(1, wait=True, timeout_s=1.0)
                    except TimeoutError:  # the serving loop has ended
                        return
                    next_time += period
                    stop.wait(max(0.0, next_time - time.monotonic()))

            driver = threading.Thread(target=drive, name="sitl-lockstep-driver", daemon=True)
            driver.start()
        try:
            server.serve(stop, duration_s)
        except KeyboardInterrupt:
            pass
        finally:
            stop.set()
            if driver is not None:
                driver.join(timeout=5.0)
        summary = server.summary()
        if out_dir is not None:
            summary["flight"] = server.write_record(out_dir)
        return summary


def read_journal(path: str | Path) -> dict:
    """A ground-truth journal (`SitlConfig.journal`) as arrays: t_s (T,), pos_m and vel_m_s (T, N, 3), alive
    (T, N), collisions [(t_s, drone, kind)], and `complete` False when its last line was cut off (a SITL
    killed mid-write). ValueError names a file that is not a journal."""
    lines = Path(path).read_text(encoding="utf-8").split("\n")
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a SITL journal (its first line is not JSON: {exc})") from None
    if not isinstance(header, dict) or header.get("schema") != JOURNAL_SCHEMA:
        schema = header.get("schema") if isinstance(header, dict) else None
        raise ValueError(f"{path}: not a SITL journal (schema {schema!r}, expected {JOURNAL_SCHEMA!r})")
    rows, complete = [], True
    body = lines[1:]
    for k, text in enumerate(body):
        if not text:
            continue
        try:
            rows.append(json.loads(text))
        except json.JSONDecodeError:
            if any(body[k + 1 :]):
                raise ValueError(f"{path}: line {k + 2} is not JSON") from None
            complete = False  # the last line, cut off by a kill
    collisions = [(row["t_s"], d, kind) for row in rows for d, kind in row.get("collisions", [])]
    return {
        "drones": header["drones"],
        "tick_s": header["tick_s"],
        "t_s": np.array([row["t_s"] for row in rows]),
        "pos_m": np.array([row["pos_m"] for row in rows]).reshape(len(rows), header["drones"], 3),
        "vel_m_s": np.array([row["vel_m_s"] for row in rows]).reshape(len(rows), header["drones"], 3),
        "alive": np.array([row["alive"] for row in rows], dtype=bool).reshape(len(rows), header["drones"]),
        "collisions": collisions,
        "complete": complete,
    }


__all__ = ["JOURNAL_SCHEMA", "SitlConfig", "SitlServer", "read_journal", "run_sitl"]
