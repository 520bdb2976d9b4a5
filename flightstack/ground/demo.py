"""`flightstack demo`: the README's main job. The demo scenario's swarm flies its mission on SITL vehicles,
one onboard flightstack process per drone (MAVSDK to its vehicle, Zenoh to its peers), with the shipped
policy; the leader's motors fail on the way and a follower takes over. Writes `runs/demo/report.md`.

This is a ground-station tool. It derives every drone's configuration from the scenario exactly as the
simulator's own backend does (`sim_bullet.sim_vehicles.loop_config` / `safety_config`, imported here
only), writes one `drone_<i>.json` per drone (`flightstack.onboard.OnboardConfig`), starts `sim-bullet sitl`
and the N onboard processes, each in its own process group, and talks to them over one Zenoh control
session (keys in `flightstack.peer`, beside the state keys):

1. setup: free ports, configs, the SITL, the onboard processes (their output in `drone_<i>.log`);
2. takeoff: every drone connects, arms, takes off and meshes on its own, then announces `ready/<id>`;
3. mission: the go message carries the common start time (CLOCK_MONOTONIC, shared by every process here);
   drone 0 cuts its motors at the scenario's failure time (drawn from `events.leader_failure_s` with the
   scenario seed, exactly as the training environment draws it);
4. end: when the acting leader has finished the mission (plus `SETTLE_S`), or at the episode's end, the
   `stop` message lands every drone; then the SITL is interrupted and writes its ground-truth record
   (flight.npz, metrics.json, trajectories.png, flight.gif) under `sitl/`;
5. report: report.md and report.json from the SITL's ground truth and the drones' logs and summaries.

Success (stated in the report too): the mission is flown to its end after the takeover (the acting leader
reached every waypoint, and a follower took over when a leader failure was scripted), no follower was lost
(every drone but the failed leader landed by itself, none crashed), and no two drones touched.

Exit codes: 0 success, 1 mission failed (or the wall-clock limit hit), 2 setup error (bad option, a process
that would not start, vehicles that never got airborne), 130 interrupted. Everything started is ended on
every path: SIGTERM to the process group first (the SITL and the onboard processes end cleanly on it; not
SIGINT, which a non-interactive shell may have set to be ignored), SIGKILL after a grace period. The SITL
also gets SIGTERM if this process dies without ending it (Linux parent-death signal); an onboard process
lands by itself when its parent is gone.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..baseline import FLOCKING_VARIANTS
from ..config import ConfigError
from ..onboard import OnboardConfig
from ..peer import go_key, progress_selector, ready_selector, stop_key
from ..policy_runtime import SHIPPED_POLICY
from ..ports import free_ports, free_udp_range

DEMO_SCENARIO = "demo"
DEFAULT_OUT = "runs/demo"
# The demo flies the shipped policy by default. It observes 5 neighbour slots, the demo's 6 drones; the
# short form's 3 drones fly the baseline unless told otherwise.
DEMO_POLICY = SHIPPED_POLICY
DEFAULT_LIMIT_S = 170.0
SWARM = "demo"
SETTLE_S = 3.0  # after the mission's end, before the landing
GO_DELAY_S = 1.0  # the go's start time lies this far ahead, so that every drone hears it in time
READY_TIMEOUT_S = 75.0  # from launch: import, connect, arm, take off, mesh
LAND_GRACE_S = 25.0  # after the stop: landing and the summaries
RECORD_GRACE_S = 60.0  # the SITL writing its record (the GIF takes longest)
PROGRESS_EVERY_S = 2.0
KILL_GRACE_S = 5.0
SHORT_OVERRIDES: dict[str, Any] = {
    # Three drones closer to the alley, a shorter route; the leader fails right after the alley.
    "swarm.drones": 3,
    "swarm.spawn.center_m": [-2.6, 0.0],
    "swarm.spawn.size_m": [1.0, 1.4],
    "mission.waypoints_m": [[-1.6, 0.0, 1.0], [1.6, 0.0, 1.0], [2.6, 0.0, 1.0]],
    "events.leader_failure_s": [18.0, 18.5],
    "episode_s": 34.0,
}
SUCCESS_RULE = (
    "the acting leader reached every waypoint of the mission after the takeover (and a follower did take over "
    "when a leader failure was scripted); no follower was lost (every drone but the failed leader landed by "
    "itself and none crashed); no intra-swarm collision"
)


class SetupError(RuntimeError):
    """The demo could not be set up (exit code 2); the message says what and where to look."""


@dataclass
class DemoOptions:
    """What `flightstack demo` takes."""

    out: Path = Path(DEFAULT_OUT)
    """Run directory; its earlier contents are replaced."""
    short: bool = False
    """CI form: 3 drones, a shorter route (SHORT_OVERRIDES)."""
    scenario: str = DEMO_SCENARIO
    policy: str | None = None
    """'baseline' (or another of FLOCKING_VARIANTS) or an exported .onnx policy; None: DEMO_POLICY, or the
    baseline for the short form."""
    seed: int | None = None
    """Scenario seed (default: the scenario's); it draws the failure time."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Scenario keys (dotted) on top of the short form's."""
    limit_s: float = DEFAULT_LIMIT_S
    """Wall-clock limit of the whole run."""
    realtime_priority: int | None = None
    """SCHED_FIFO priority of every onboard process's control loop (`OnboardConfig.realtime_priority`)."""


# -- the plan: every drone's config, from the scenario -------------------------------------------------------
@dataclass
class DemoPlan:
    scenario_name: str
    scenario_path: Path
    seed: int
    drones: int
    episode_s: float
    fail_at_s: float | None
    waypoints_total: int
    alley_exit_x_m: float | None
    offboard_base: int
    control_endpoint: str
    configs: list[OnboardConfig]
    config_paths: list[Path]


def demo_policy(options: DemoOptions) -> str:
    """The policy the demo flies: the one asked for, else DEMO_POLICY (the baseline in the short form)."""
    if options.policy is not None:
        return options.policy
    return "baseline" if options.short else str(DEMO_POLICY)


def make_plan(options: DemoOptions) -> DemoPlan:
    """Resolve the scenario, derive each drone's loop and safety config as the simulator backend does, choose
    ports and write scenario.yaml and drone_<i>.json into the run directory."""
    import yaml

    from flightstack.scenario import load_scenario, scenario_to_dict
    from sim_bullet.sim_vehicles import REALTIME, SimWorld, loop_config, safety_config

    overrides = {**(SHORT_OVERRIDES if options.short else {}), **options.overrides}
    scenario = load_scenario(options.scenario, **overrides)
    if not scenario.leader.enabled:
        raise ConfigError(scenario.source, "leader.enabled", "the demo flies a leader's mission")
    policy = demo_policy(options)
    if policy not in FLOCKING_VARIANTS and not Path(policy).is_file():
        raise ConfigError(
            "--policy",
            policy,
            f"no such file (expected one of {sorted(FLOCKING_VARIANTS)} or an exported .onnx)",
        )
    seed = scenario.seed if options.seed is None else options.seed
    world = SimWorld(scenario, seed=seed, mode=REALTIME)
    try:
        n = world.n
        loops = [loop_config(world, i, seed=seed) for i in range(n)]
        safety = safety_config(world)
        zones = world.core.radii
        tick = int(world.core.failure_tick[0])
        fail_at_s = tick * world.tick_s if tick >= 0 else None
        resolved = scenario_to_dict(world.scenario) | {"seed": seed}
    finally:
        world.close()
    out = options.out
    out.mkdir(parents=True, exist_ok=True)
    scenario_path = out / "scenario.yaml"
    scenario_path.write_text(yaml.safe_dump(resolved, sort_keys=False))
    try:
        offboard_base = free_udp_range(n)
    except OSError as exc:
        raise SetupError(str(exc)) from exc
    *mesh_ports, control_port = free_ports(n + 1)
    mesh = [f"tcp/127.0.0.1:{port}" for port in mesh_ports]
    control = f"tcp/127.0.0.1:{control_port}"
    configs, paths = [], []
    for i in range(n):
        config = OnboardConfig(
            loop=loops[i],
            safety=safety,
            address=f"udpin://0.0.0.0:{offboard_base + i}",
            swarm=SWARM,
            listen=(mesh[i],),
            connect=tuple(mesh[:i]),
            control=control,
            policy=policy if policy in FLOCKING_VARIANTS else str(Path(policy).resolve()),
            zones=zones,
            takeoff_altitude_m=scenario.swarm.spawn.altitude_m,
            duration_s=scenario.episode_s,
            log_path=str(out / f"drone_{i}.jsonl"),
            summary_path=str(out / f"drone_{i}.summary.json"),
            profile=scenario.profile,
            fail_at_s=fail_at_s if i == loops[i].mission.initial_leader else None,
            header={"scenario": scenario.name, "seed": seed},
            realtime_priority=options.realtime_priority,
        )
        path = out / f"drone_{i}.json"
        config.write(path)
        configs.append(config)
        paths.append(path)
    alleys = scenario.arena.alleys
    return DemoPlan(
        scenario_name=scenario.name,
        scenario_path=scenario_path,
        seed=seed,
        drones=n,
        episode_s=scenario.episode_s,
        fail_at_s=fail_at_s,
        waypoints_total=len(loops[0].mission.waypoints_m),
        alley_exit_x_m=max(a.center_m[0] + a.length_m / 2 for a in alleys) if alleys else None,
        offboard_base=offboard_base,
        control_endpoint=control,
        configs=configs,
        config_paths=paths,
    )


# -- processes ---------------------------------------------------------------------------------------------
def _child_env() -> dict[str, str]:
    # Seven Python processes share the cores: one math thread each, unbuffered output for the logs.
    threads = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    return {**os.environ, **threads, "PYTHONUNBUFFERED": "1"}


def _set_parent_death_signal(sig: int) -> None:
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(sig), 0, 0, 0)


class Child:
    """One started process in its own process group, its output in a log file."""

    def __init__(self, name: str, command: list[str], log_path: Path, parent_death_signal: int | None = None) -> None:
        """parent_death_signal (Linux): what the child gets if this process dies without ending it (even by
        SIGKILL). Set with prctl in the forked child, which is safe only while this process has no threads."""
        self.name = name
        self.log_path = log_path
        self._log = log_path.open("w")
        preexec = None
        if parent_death_signal is not None and sys.platform == "linux":
            preexec = functools.partial(_set_parent_death_signal, parent_death_signal)
        self.process = subprocess.Popen(
            command,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=_child_env(),
            preexec_fn=preexec,
        )

    @property
    def running(self) -> bool:
        return self.process.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.process.poll()

    def send_signal(self, sig: int) -> None:
        if self.running:
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout_s: float) -> bool:
        try:
            self.process.wait(timeout=max(timeout_s, 0.0))
            return True
        except subprocess.TimeoutExpired:
            return False

    def end(self, sig: int = signal.SIGTERM, grace_s: float = KILL_GRACE_S) -> None:
        """`sig` to the group, SIGKILL after grace_s; also reaps whatever the group left behind."""
        self.send_signal(sig)
        if not self.wait(grace_s):
            self.send_signal(signal.SIGKILL)
            self.wait(grace_s)
        try:  # the group may outlive its leader (helper processes): kill what is left
            os.killpg(self.process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self._log.close()

    def tail(self, lines: int = 8) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


# -- the ground station ------------------------------------------------------------------------------------
class GroundStation:
    """The orchestrator's Zenoh session: readiness and progress in, go and stop out."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        from ..peer import zenoh_config

        self._lock = threading.Lock()
        self.ready: set[int] = set()
        self.progress: dict[int, dict] = {}
        self._session = zenoh.open(zenoh_config((endpoint,), (), lease_ms=500))
        self._declared = [
            self._session.declare_subscriber(ready_selector(SWARM), self._on_ready),
            self._session.declare_subscriber(progress_selector(SWARM), self._on_progress),
        ]

    def _on_ready(self, sample) -> None:
        try:
            drone_id = int(json.loads(sample.payload.to_bytes())["drone_id"])
        except (ValueError, KeyError, TypeError):
            return
        with self._lock:
            self.ready.add(drone_id)

    def _on_progress(self, sample) -> None:
        try:
            data = json.loads(sample.payload.to_bytes())
            drone_id = int(data["drone_id"])
        except (ValueError, KeyError, TypeError):
            return
        with self._lock:
            self.progress[drone_id] = data

    def snapshot(self) -> tuple[set[int], dict[int, dict]]:
        with self._lock:
            return set(self.ready), {i: dict(p) for i, p in self.progress.items()}

    def go(self, start_s: float, duration_s: float) -> None:
        self._session.put(go_key(SWARM), json.dumps({"start_s": start_s, "duration_s": duration_s}))

    def stop(self, reason: str) -> None:
        self._session.put(stop_key(SWARM), json.dumps({"reason": reason}))

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # shutting down: the session close below ends it anyway
                pass
        self._session.close()


def _status_line(elapsed_s: float, phase: str, progress: dict[int, dict], drones: int, waypoints: int) -> str:
    airborne = sum(1 for p in progress.values() if p.get("airborne"))
    if phase == "landing":
        phases = Counter(p.get("phase", "?") for p in progress.values())
        text = ", ".join(f"{k} {v}" for k, v in sorted(phases.items()))
        return f"[{elapsed_s:6.1f} s] {phase:<8} airborne {airborne}/{drones}  ({text})"
    flying = [p for p in progress.values() if p.get("phase") == "flying"]
    leaders = Counter(p["leader"] for p in flying)
    leader = leaders.most_common(1)[0][0] if leaders else "-"
    reporter = next((p for p in flying if p["drone_id"] == leader), None)
    reached = reporter["waypoints_reached"] if reporter else max((p["waypoints_reached"] for p in flying), default=0)
    safety = Counter(p.get("safety", "?") for p in flying)
    safety_text = ", ".join(f"{k} {v}" for k, v in sorted(safety.items())) or "-"
    return (
        f"[{elapsed_s:6.1f} s] {phase:<8} airborne {airborne}/{drones}  leader {leader}  "
        f"waypoints {reached}/{waypoints}  safety {safety_text}"
    )


def _acting_leader_finished(progress: dict[int, dict]) -> bool:
    return any(
        p.get("phase") == "flying" and p.get("leader") == p.get("drone_id") and p.get("mission_finished")
        for p in progress.values()
    )


class Demo:
    """One run of the demo (module docstring)."""

    def __init__(self, options: DemoOptions, say=print) -> None:
        self.options = options
        self.say = say
        self.started = time.monotonic()
        self.deadline = self.started + options.limit_s
        self.children: list[Child] = []
        self.sitl: Child | None = None
        self.drones: list[Child] = []
        self.station: GroundStation | None = None
        self.plan: DemoPlan | None = None
        self.events: dict[str, float] = {}
        self.timed_out = False

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def run(self) -> int:
        try:
            return self._run()
        except SetupError as exc:
            self.say(f"flightstack demo: setup error: {exc}")
            self._end_all()
            return 2
        except TimeoutError as exc:
            self.say(f"flightstack demo: {exc}; stopping every process")
            self._end_all()
            return 1
        except KeyboardInterrupt:
            self.say("flightstack demo: interrupted, stopping every process")
            self._end_all()
            return 130
        finally:
            self._end_all()

    def _run(self) -> int:
        out = self.options.out
        self._clear(out)
        self.plan = plan = make_plan(self.options)
        self.say(
            f"flightstack demo: {plan.scenario_name}, {plan.drones} drones, policy {demo_policy(self.options)}, "
            f"leader failure at {plan.fail_at_s:.2f} s, episode {plan.episode_s:g} s; run directory {out}"
            if plan.fail_at_s is not None
            else f"flightstack demo: {plan.scenario_name}, {plan.drones} drones, no leader failure; {out}"
        )
        self._start_sitl(plan)  # first: its parent-death signal is set while this process has no threads yet
        try:
            self.station = GroundStation(plan.control_endpoint)
        except Exception as exc:
            raise SetupError(
                f"cannot open the ground station's Zenoh session on {plan.control_endpoint}: {exc}"
            ) from exc
        self._start_drones(plan)
        self._wait_ready(plan)
        start_s = time.monotonic() + GO_DELAY_S
        self.events["go_s"] = start_s
        outcome = self._fly(plan, start_s)
        self._land(plan)
        self._stop_sitl()
        return self._report(plan, outcome)

    @staticmethod
    def _clear(out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        patterns = ("drone_*", "report.*", "scenario.yaml", "timeline.png", "sitl.log")
        for pattern in patterns:
            for path in out.glob(pattern):
                path.unlink()
        sitl = out / "sitl"
        if sitl.is_dir():
            for path in sitl.iterdir():
                path.unlink()

    def _start_sitl(self, plan: DemoPlan) -> None:
        out = self.options.out
        sitl_command = [
            sys.executable, "-m", "sim_bullet.cli", "sitl",
            "--vehicles", str(plan.drones),
            "--scenario", str(plan.scenario_path),
            "--seed", str(plan.seed),
            "--offboard-port", str(plan.offboard_base),
            "--gcs-port", "0",
            "--out", str(out / "sitl"),
        ]  # fmt: skip
        self.sitl = Child("sitl", sitl_command, out / "sitl.log", parent_death_signal=signal.SIGTERM)
        self.children.append(self.sitl)

    def _start_drones(self, plan: DemoPlan) -> None:
        out = self.options.out
        assert self.sitl is not None
        for i, path in enumerate(plan.config_paths):
            child = Child(f"drone {i}", [sys.executable, "-m", "flightstack.onboard", "--config", str(path)],
                          out / f"drone_{i}.log")  # fmt: skip
            self.drones.append(child)
            self.children.append(child)
        self.say(
            f"[{self.elapsed():6.1f} s] setup    sitl pid {self.sitl.process.pid} (offboard UDP "
            f"{plan.offboard_base}..{plan.offboard_base + plan.drones - 1}), {plan.drones} onboard processes"
        )

    def _check_deadline(self) -> None:
        if time.monotonic() > self.deadline:
            self.timed_out = True
            raise TimeoutError(f"wall-clock limit of {self.options.limit_s:g} s reached")

    def _wait_ready(self, plan: DemoPlan) -> None:
        assert self.station is not None and self.sitl is not None
        deadline = time.monotonic() + READY_TIMEOUT_S
        next_line = time.monotonic()
        while True:
            ready, progress = self.station.snapshot()
            if len(ready) == plan.drones:
                self.say(f"[{self.elapsed():6.1f} s] takeoff  every drone airborne and meshed")
                return
            if not self.sitl.running:
                raise SetupError(f"the SITL exited ({self.sitl.returncode}); see {self.sitl.log_path}:\n"
                                 f"{self.sitl.tail()}")  # fmt: skip
            for child in self.drones:
                if not child.running:
                    raise SetupError(f"{child.name} exited ({child.returncode}) before takeoff; see "
                                     f"{child.log_path}:\n{child.tail()}")  # fmt: skip
            self._check_deadline()
            if time.monotonic() > deadline:
                waiting = sorted(set(range(plan.drones)) - ready)
                phases = {i: progress.get(i, {}).get("phase", "no word") for i in waiting}
                raise SetupError(f"drones {waiting} not airborne within {READY_TIMEOUT_S:g} s (phases {phases}); "
                                 f"see {self.options.out}/drone_<i>.log")  # fmt: skip
            if time.monotonic() >= next_line:
                phases = Counter(p.get("phase", "?") for p in progress.values())
                text = ", ".join(f"{k} {v}" for k, v in sorted(phases.items())) or "starting"
                self.say(f"[{self.elapsed():6.1f} s] takeoff  ready {len(ready)}/{plan.drones} ({text})")
                next_line += PROGRESS_EVERY_S
            time.sleep(0.05)

    def _fly(self, plan: DemoPlan, start_s: float) -> str:
        """Go, watch, stop: returns why the mission phase ended."""
        assert self.station is not None
        end_s = start_s + plan.episode_s
        finished_at: float | None = None
        next_line = time.monotonic()
        go_sends = 0
        reason = "episode over"
        try:
            while True:
                now = time.monotonic()
                _, progress = self.station.snapshot()
                if go_sends < 5 or any(p.get("phase") == "ready" for p in progress.values()):
                    self.station.go(start_s, plan.episode_s)  # repeated: a late subscriber still hears it
                    go_sends += 1
                if finished_at is None and _acting_leader_finished(progress):
                    finished_at = now
                    self.events["mission_finished_s"] = now
                    self.say(f"[{self.elapsed():6.1f} s] mission  finished by the acting leader; settling")
                if finished_at is not None and now >= finished_at + SETTLE_S:
                    reason = "mission finished"
                    break
                if now >= end_s:
                    break
                if not any(child.running for child in self.drones):
                    reason = "every onboard process ended"
                    break
                if now >= next_line:
                    self.say(_status_line(self.elapsed(), "mission", progress, plan.drones, plan.waypoints_total))
                    next_line += PROGRESS_EVERY_S
                self._check_deadline()
                time.sleep(0.1)
        except TimeoutError as exc:
            reason = str(exc)
        self.events["stop_s"] = time.monotonic()
        self.say(f"[{self.elapsed():6.1f} s] landing  {reason}")
        return reason

    def _land(self, plan: DemoPlan) -> None:
        assert self.station is not None
        deadline = min(time.monotonic() + LAND_GRACE_S, self.deadline)
        next_line = time.monotonic()
        while any(child.running for child in self.drones) and time.monotonic() < deadline:
            self.station.stop("mission over")
            if time.monotonic() >= next_line:
                _, progress = self.station.snapshot()
                self.say(_status_line(self.elapsed(), "landing", progress, plan.drones, plan.waypoints_total))
                next_line += PROGRESS_EVERY_S
            time.sleep(0.2)
        for child in self.drones:
            if child.running:
                self.say(f"flightstack demo: {child.name} still running after the landing grace, ending it")
                child.end(signal.SIGTERM)

    def _stop_sitl(self) -> None:
        sitl = self.sitl
        if sitl is None or not sitl.running:
            return
        self.say(f"[{self.elapsed():6.1f} s] record   the SITL writes the ground truth, GIF and plots")
        sitl.send_signal(signal.SIGTERM)  # not SIGINT: a shell may have started us with SIGINT ignored
        left = max(min(RECORD_GRACE_S, self.deadline - time.monotonic()), 1.0)
        if not sitl.wait(left):
            self.timed_out = self.timed_out or time.monotonic() >= self.deadline
            self.say("flightstack demo: the SITL did not finish its record in time, ending it")
        sitl.end(signal.SIGTERM)

    def _end_all(self) -> None:
        for child in self.children:
            child.send_signal(signal.SIGTERM)
        for child in self.children:
            child.end(signal.SIGTERM)
        if self.station is not None:
            station, self.station = self.station, None
            try:
                station.close()
            except Exception:  # the run is over: a Zenoh shutdown error changes nothing
                pass

    def _report(self, plan: DemoPlan, outcome: str) -> int:
        report = build_report(self.options.out, plan, self.events, outcome, self.timed_out, self.elapsed())
        report["wall_s"] = round(self.elapsed(), 1)
        (self.options.out / "report.json").write_text(json.dumps(report, indent=2))
        self.say(
            f"[{self.elapsed():6.1f} s] report   {self.options.out / 'report.md'}: "
            f"{'SUCCESS' if report['success'] else 'FAILED'}"
            + ("" if report["success"] else f" ({'; '.join(report['failures'])})")
        )
        return 0 if report["success"] else 1


# -- the report --------------------------------------------------------------------------------------------
def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _drone_log(path: Path) -> dict[str, Any]:
    """Ticks (t, x, y, role, leader, safety state) and events of one drone's flight log; empty if unreadable."""
    from ..flightlog import FlightLogError, read_log

    try:
        contents = read_log(path)
    except (OSError, FlightLogError):
        return {"ticks": [], "events": []}
    ticks = [
        (r["t_s"], r["position_m"][0], r["position_m"][1], r["role"], r["leader"], r["safety"]["state"])
        for r in contents.ticks()
    ]
    return {"ticks": ticks, "events": [r for r in contents.records if "event" in r]}


def _ground_truth(out: Path, drones: int, exit_x_m: float | None) -> dict[str, Any] | None:
    """Per drone from the SITL's flight.npz: alive at the end, through the alley, collisions by kind."""
    import numpy as np

    try:
        data = np.load(out / "sitl" / "flight.npz")
    except (OSError, ValueError):
        return None
    with data:
        pos, alive = data["pos_m"], data["alive"]
        kinds, who = data["collision_kind"].tolist(), data["collision_drone"].tolist()
    per_drone = []
    for i in range(drones):
        through = None if exit_x_m is None else bool(np.any((pos[:, i, 0] > exit_x_m) & alive[:, i]))
        collisions = Counter(kind for kind, d in zip(kinds, who, strict=True) if d == i)
        per_drone.append({"alive": bool(alive[-1, i]), "through_alley": through, "collisions": dict(collisions)})
    return {"drones": per_drone}


def _percentile_text(block: dict | None) -> str:
    if not block or block.get("p50_ms") is None:
        return "-"
    return f"{block['p50_ms']:.2f} / {block['p99_ms']:.2f}"


def _timeline_png(out: Path, logs: dict[int, dict], events: dict[str, float], kill_s: float | None) -> bool:
    """x over mission time for every drone (thick while it leads), the kill and the takeover marked."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    go = events.get("go_s", 0.0)
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=100)
    for i, log in sorted(logs.items()):
        ticks = log["ticks"]
        if not ticks:
            continue
        t = [r[0] - go for r in ticks]
        x = [r[1] for r in ticks]
        (line,) = ax.plot(t, x, lw=1.0, label=f"drone {i}")
        lead_t = [ti if r[3] == "leader" else math.nan for ti, r in zip(t, ticks, strict=True)]
        ax.plot(lead_t, x, lw=3.0, color=line.get_color(), alpha=0.6)
    if kill_s is not None:
        ax.axvline(kill_s - go, color="red", ls="--", lw=1, label="leader motors cut")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("x east (m), estimate")
    ax.set_title("the swarm along the mission (thick: leading)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "timeline.png")
    plt.close(fig)
    return True


def build_report(
    out: Path, plan: DemoPlan, events: dict[str, float], outcome: str, timed_out: bool, wall_s: float
) -> dict[str, Any]:
    """report.md and the report's data (returned; the caller writes report.json)."""
    n = plan.drones
    summaries = {i: _read_json(out / f"drone_{i}.summary.json") for i in range(n)}
    logs = {i: _drone_log(out / f"drone_{i}.jsonl") for i in range(n)}
    sitl = _read_json(out / "sitl" / "metrics.json")
    truth = _ground_truth(out, n, plan.alley_exit_x_m)
    failed = [i for i, s in summaries.items() if s and s.get("killed_at_s") is not None]
    kill_s = summaries[failed[0]]["killed_at_s"] if failed else None
    flown = [i for i in range(n) if i not in failed]
    leaders = Counter(summaries[i]["leader"] for i in flown if summaries[i])
    acting = leaders.most_common(1)[0][0] if leaders else None
    acting_summary = summaries.get(acting) if acting is not None else None
    takeover_s = takeover_by = agreed_s = None
    if kill_s is not None:
        # The first surviving drone to tick as leader after the kill took over; the swarm agreed once every
        # drone still flying at the end follows the acting leader.
        firsts = {i: next((r[0] for r in logs[i]["ticks"] if r[3] == "leader" and r[0] >= kill_s), None) for i in flown}
        firsts = {i: t for i, t in firsts.items() if t is not None}
        if firsts:
            takeover_by = min(firsts, key=firsts.get)
            takeover_s = firsts[takeover_by] - kill_s
        adopted = [
            next((r[0] for r in logs[i]["ticks"] if r[0] >= kill_s and r[4] == acting), None)
            for i in flown
            if summaries[i] and summaries[i].get("landed")
        ]
        if adopted and all(t is not None for t in adopted):
            agreed_s = max(adopted) - kill_s
    reached = acting_summary["waypoints_reached"] if acting_summary else 0
    finished = bool(acting_summary and acting_summary.get("mission_finished"))
    rows, lost = [], []
    for i in range(n):
        s = summaries[i] or {}
        gt = truth["drones"][i] if truth else {}
        role = "failed leader" if i in failed else "acting leader" if i == acting else "follower"
        states = Counter(r[5] for r in logs[i]["ticks"])
        ok = s.get("landed") and s.get("exit_code") == 0 and gt.get("alive", True)
        if i not in failed and not ok:
            lost.append(i)
        stats = s.get("stats", {})
        rows.append(
            {
                "drone": i,
                "role": role,
                "through_alley": gt.get("through_alley"),
                "alive": gt.get("alive"),
                "collisions": gt.get("collisions", {}),
                "landed": s.get("landed"),
                "exit_code": s.get("exit_code"),
                "stop_reason": stats.get("stop_reason", s.get("error", "no summary")),
                "ticks": stats.get("ticks"),
                "missed_ticks": stats.get("missed_ticks"),
                "lateness_ms": stats.get("lateness"),
                "compute_ms": stats.get("compute"),
                "safety_states": dict(states),
                "error": s.get("error", "no summary written"),
            }
        )
    followers = [r for r in rows if r["role"] != "failed leader"]
    through = sum(1 for r in followers if r["through_alley"])
    collisions = (sitl or {}).get("collisions", {})
    intra = int(collisions.get("drone", 0))
    failures = []
    if timed_out:
        failures.append("wall-clock limit reached")
    if plan.fail_at_s is not None and not failed:
        failures.append("the scripted leader failure did not happen")
    if plan.fail_at_s is not None and failed and takeover_s is None:
        failures.append("no follower took over")
    if not finished:
        failures.append(f"the acting leader reached {reached}/{plan.waypoints_total} waypoints")
    if lost:
        failures.append(f"followers lost: {lost}")
    if intra:
        failures.append(f"{intra} intra-swarm collision(s)")
    if sitl is None:
        failures.append("no ground-truth record from the SITL")
    success = not failures
    timeline = _timeline_png(out, logs, events, kill_s)
    report = {
        "scenario": plan.scenario_name,
        "seed": plan.seed,
        "drones": n,
        "policy": plan.configs[0].policy if plan.configs else None,
        "success": success,
        "failures": failures,
        "success_rule": SUCCESS_RULE,
        "outcome": outcome,
        "wall_s": round(wall_s, 1),
        "leader_failure_s": plan.fail_at_s,
        "failed_leader": failed[0] if failed else None,
        "acting_leader": acting,
        "takeover_s": takeover_s,
        "takeover_by": takeover_by,
        "swarm_agreed_s": agreed_s,
        "waypoints_reached": reached,
        "waypoints_total": plan.waypoints_total,
        "followers_through_alley": through,
        "followers": len(followers),
        "drones_lost": len(lost),
        "collisions": collisions,
        "min_inter_drone_m": (sitl or {}).get("min_inter_drone_m"),
        "per_drone": rows,
    }
    (out / "report.md").write_text(_markdown(report, plan, timeline))
    return report


def _markdown(report: dict[str, Any], plan: DemoPlan, timeline: bool) -> str:
    def number(value: float | None, unit: str = "", digits: int = 2) -> str:
        return "-" if value is None else f"{value:.{digits}f}{unit}"

    collisions = report["collisions"]
    lines = [
        f"# flightstack demo: {report['scenario']} ({report['drones']} drones, seed {report['seed']}, "
        f"policy {report['policy']})",
        "",
        f"**{'SUCCESS' if report['success'] else 'FAILED'}**"
        + ("" if report["success"] else ": " + "; ".join(report["failures"])),
        "",
        f"Success means: {report['success_rule']}.",
        "",
        f"The mission phase ended because: {report['outcome']}. Wall time {report['wall_s']} s.",
        "",
        "![the flight (SITL ground truth)](sitl/flight.gif)",
        "",
        "| metric | value |",
        "|---|---|",
        f"| followers through the alley | {report['followers_through_alley']} / {report['followers']} |",
        f"| intra-swarm collisions | {collisions.get('drone', '-')} |",
        f"| obstacle collisions | {collisions.get('obstacle', '-')} (boundary {collisions.get('boundary', '-')}) |",
        f"| drones lost (the failed leader not counted) | {report['drones_lost']} |",
        f"| leader failure (mission time) | {number(report['leader_failure_s'], ' s')} (drone "
        f"{report['failed_leader']}) |",
        f"| takeover time (motors cut to the new leader's first tick as leader) | "
        f"{number(report['takeover_s'], ' s', 3)} (drone {report['takeover_by']}) |",
        f"| every landed drone follows the acting leader (drone {report['acting_leader']}) after | "
        f"{number(report['swarm_agreed_s'], ' s', 3)} |",
        f"| waypoints reached / total | {report['waypoints_reached']} / {report['waypoints_total']} |",
        f"| closest approach of two drones | {number(report['min_inter_drone_m'], ' m')} |",
        "",
        "## Per drone",
        "",
        "| drone | role | through alley | collisions | landed | loop lateness p50 / p99 (ms) | "
        "compute p50 / p99 (ms) | ticks (missed) | safety states seen | loop ended |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["per_drone"]:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(r["collisions"].items())) or "none"
        states = ", ".join(f"{k} {v}" for k, v in sorted(r["safety_states"].items())) or "-"
        lines.append(
            f"| {r['drone']} | {r['role']} | {r['through_alley']} | {kinds} | {r['landed']} | "
            f"{_percentile_text(r['lateness_ms'])} | {_percentile_text(r['compute_ms'])} | "
            f"{r['ticks']} ({r['missed_ticks']}) | {states} | {r['stop_reason']} |"
        )
    lines += ["", "![trajectories (SITL ground truth)](sitl/trajectories.png)", ""]
    if timeline:
        lines += ["![x along the mission, from the drones' own estimates](timeline.png)", ""]
    lines += [
        "## Files",
        "",
        "- `drone_<i>.json`: each drone's full onboard config; `drone_<i>.log`: its process output;",
        "  `drone_<i>.jsonl`: its flight log (every tick); `drone_<i>.summary.json`: its summary",
        "- `sitl/`: the SITL's ground truth (flight.npz, metrics.json, trajectories.png, flight.gif); `sitl.log`",
        "- `scenario.yaml`: the resolved scenario; `report.json`: this report's data",
        "",
    ]
    return "\n".join(lines)


def run_demo(options: DemoOptions, say=print) -> int:
    """Run the demo; returns the exit code (module docstring)."""
    if not (math.isfinite(options.limit_s) and options.limit_s > 0):
        raise ConfigError("--limit-s", str(options.limit_s), "must be a positive number of seconds")
    # The children live in their own sessions, so a closed terminal or a `kill` reaches only this process:
    # treat them like Ctrl-C, which ends every child. (The onboard processes also land by themselves when
    # this process is gone without a word.) SIGINT too, explicitly: started from a background job
    # (`nohup ... &`, some CI runners) a process inherits SIGINT ignored and Python leaves it so.
    previous = {}
    if threading.current_thread() is threading.main_thread():
        signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {sig: signal.signal(sig, signal.default_int_handler) for sig in signals}
    try:
        return Demo(options, say).run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


__all__ = ["DEMO_SCENARIO", "SHORT_OVERRIDES", "SUCCESS_RULE", "Demo", "DemoOptions", "make_plan", "run_demo"]
