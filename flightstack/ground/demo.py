"""`flightstack demo`: the README's main job. The demo scenario's swarm flies its mission on SITL vehicles,
one onboard flightstack process per drone (MAVSDK to its vehicle, Zenoh to its peers), with the shipped
policy; the leader's motors fail on the way and a follower takes over. Writes `runs/demo/report.md`.

This is a ground-station tool. It derives every drone's configuration from the scenario's mission brief
for the seed (`flightstack.brief`, the brief the SITL's simulator flies too), writes one `drone_<i>.json`
per drone (`flightstack.onboard.OnboardConfig`), starts the simulator
backend's SITL (`flightstack.ground.backends`) and the N onboard processes, each in its own process group
(`flightstack.ground.processes`), and talks to them over one Zenoh control session
(`flightstack.ground.station`; the messages and keys are `flightstack.control`):

1. setup: free ports, configs, the SITL, the onboard processes (their output in `drone_<i>.log`);
2. takeoff: every drone connects, arms, takes off and meshes on its own, then announces `ready/<id>`;
3. mission: the go message carries the delay to the common start, which each drone turns into a start on
   its own clock;
   drone 0 cuts its motors at the brief's failure time (drawn from `events.leader_failure_s` by the brief,
   as for every training episode);
4. end: when the acting leader has finished the mission (plus `SETTLE_S`), or at the episode's end, the
   `stop` message lands every drone; then the SITL is interrupted and writes its ground-truth record
   (flight.npz, metrics.json, trajectories.png, flight.gif) under `sitl/`;
5. report: report.md and report.json from the SITL's ground truth and the drones' logs and summaries.

Supervision: the ground station also listens on the vehicles' own ground-station link
(`flightstack.ground.supervisor`); a drone whose onboard process ends during the mission has its vehicle
landed through it at once (report.json `orphans`), instead of hovering armed in PX4's offboard-loss
failsafe. Not with `--secure` yet: that link is signed with the vehicles' keys.

Success (stated in the report too, `flightstack.ground.report`): the mission is flown to its end after the
takeover (the acting leader reached every waypoint, and a follower took over when a leader failure was
scripted), no follower was lost (every drone but the failed leader landed by itself, none crashed), and no
two drones touched.

Exit codes: 0 success, 1 mission failed (or the wall-clock limit hit), 2 setup error (bad option, a process
that would not start, vehicles that never got airborne), 130 interrupted. Everything started is ended on
every path: SIGTERM to the process group first (the SITL and the onboard processes end cleanly on it; not
SIGINT, which a non-interactive shell may have set to be ignored), SIGKILL after a grace period. The SITL
also gets SIGTERM if this process dies without ending it (Linux parent-death signal); an onboard process
lands by itself when its parent is gone.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..control import Progress
from ..loop import realtime_refusal
from ..onboard import DROP_BURST, OnboardConfig
from ..peer import security_line
from ..policy_runtime import SHIPPED_POLICY, load_policy, resolve_policy
from ..ports import free_ports, free_udp_range
from ..usage import UsageMeter
from .backends import Backend, BackendError, load_backend
from .processes import Child
from .report import build_report
from .station import GroundStation
from .supervisor import VehicleSupervisor

DEMO_SCENARIO = "demo"
DEFAULT_OUT = "runs/demo"
# The demo flies the shipped policy by default. It observes 5 neighbour slots, the demo's 6 drones; the
# short form's 3 drones fly the baseline unless told otherwise.
DEMO_POLICY = SHIPPED_POLICY
DEFAULT_LIMIT_S = 170.0
SWARM = "demo"
SETTLE_S = 3.0  # after the mission's end, before the landing
GO_DELAY_S = 1.0  # the start lies this far ahead of the first go, so that every drone hears it in time
READY_TIMEOUT_S = 75.0  # from launch: import, connect, arm, take off, mesh
LAND_GRACE_S = 25.0  # after the stop: landing and the summaries
RECORD_GRACE_S = 60.0  # the SITL writing its record (the GIF takes longest)
PROGRESS_EVERY_S = 2.0
SHORT_OVERRIDES: dict[str, Any] = {
    # Three drones closer to the alley, a shorter route; the leader fails right after the alley. The last
    # waypoint lies well beyond where it falls, so that nobody lands on the wreck at the end.
    "swarm.drones": 3,
    "swarm.spawn.center_m": [-2.6, 0.0],
    "swarm.spawn.size_m": [1.0, 1.4],
    "mission.waypoints_m": [[-1.6, 0.0, 1.0], [1.6, 0.0, 1.0], [3.4, 0.0, 1.0]],
    "events.leader_failure_s": [18.0, 18.5],
    "episode_s": 34.0,
}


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
    """SCHED_FIFO priority of every onboard process's control loop (`OnboardConfig.realtime_priority`); the
    `flightstack demo` command asks for 50 unless told `--normal-priority`."""
    secure: bool = False
    """Swarm credentials generated into the run directory (keys/, `flightstack.ground.keys`): the mesh and the
    control sessions are mutual TLS with access control. False: plain TCP on loopback."""
    spawn_m: tuple[tuple[float, float], ...] | None = None
    """Drone i's vehicle starts at spawn_m[i] (east, north) instead of the brief's spawn point (a rehearsal)."""
    sitl_params: dict[str, float] = field(default_factory=dict)
    """PX4 parameter defaults of every SITL vehicle (a rehearsal: the fleet file's)."""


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
    ground_credentials: str | None = None


def demo_policy(options: DemoOptions) -> str:
    """The policy the demo flies: the one asked for, else DEMO_POLICY (the baseline in the short form)."""
    if options.policy is not None:
        return options.policy
    return "baseline" if options.short else str(DEMO_POLICY)


def make_plan(options: DemoOptions) -> DemoPlan:
    """Resolve the scenario, draw its mission brief for the seed (the one the SITL's simulator draws too),
    choose ports and write scenario.yaml and drone_<i>.json into the run directory."""
    import yaml

    from ..brief import make_brief
    from ..scenario import load_scenario, scenario_to_dict

    overrides = {**(SHORT_OVERRIDES if options.short else {}), **options.overrides}
    scenario = load_scenario(options.scenario, **overrides)
    if not scenario.leader.enabled:
        raise ConfigError(scenario.source, "leader.enabled", "the demo flies a leader's mission")
    policy = resolve_policy(demo_policy(options))  # a file as its absolute path, for every drone's process
    seed = scenario.seed if options.seed is None else options.seed
    brief = make_brief(scenario, seed)
    n = brief.drones
    # The drones share this computer: their ticks are spread evenly over the period (LoopConfig.tick_phase_s),
    # so that each one computes in a slot of its own rather than all of them at the same instant.
    period_s = 1.0 / scenario.physics.policy_rate_hz
    loops = [replace(brief.loop_config(i), tick_phase_s=i * period_s / n) for i in range(n)]
    safety = brief.safety_config()
    zones = brief.zones
    load_policy(policy, loops[0].obs_spec, loops[0].action_spec, zones)  # refused here, not in n processes
    fail_at_s = brief.leader_failure_s
    resolved = scenario_to_dict(scenario) | {"seed": seed}
    out = options.out
    out.mkdir(parents=True, exist_ok=True)
    scenario_path = out / "scenario.yaml"
    scenario_path.write_text(yaml.safe_dump(resolved, sort_keys=False))
    try:
        offboard_base = free_udp_range(n)
    except OSError as exc:
        raise SetupError(str(exc)) from exc
    *mesh_ports, control_port = free_ports(n + 1)
    protocol = "tls" if options.secure else "tcp"
    mesh = [f"{protocol}/127.0.0.1:{port}" for port in mesh_ports]
    control = f"{protocol}/127.0.0.1:{control_port}"
    keys = out / "keys"
    if options.secure:
        import shutil

        from .keys import init_swarm

        shutil.rmtree(keys, ignore_errors=True)  # an earlier run's: every run has credentials of its own
        init_swarm(keys, SWARM, n)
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
            policy=policy,
            zones=zones,
            takeoff_altitude_m=scenario.swarm.spawn.altitude_m,
            duration_s=scenario.episode_s,
            log_path=str(out / f"drone_{i}.jsonl"),
            summary_path=str(out / f"drone_{i}.summary.json"),
            profile=scenario.profile,
            fail_at_s=fail_at_s if i == brief.initial_leader else None,
            header={"scenario": scenario.name, "seed": seed},
            realtime_priority=options.realtime_priority,
            credentials=str(keys / f"drone_{i}") if options.secure else None,
            mavlink_key=str(keys / f"drone_{i}" / "mavlink.key") if options.secure else None,
        )
        path = out / f"drone_{i}.json"
        config.write(path)
        configs.append(config)
        paths.append(path)
    return DemoPlan(
        scenario_name=scenario.name,
        scenario_path=scenario_path,
        seed=seed,
        drones=n,
        episode_s=scenario.episode_s,
        fail_at_s=fail_at_s,
        waypoints_total=len(brief.waypoints_m),
        alley_exit_x_m=brief.alley_exit_x_m,
        offboard_base=offboard_base,
        control_endpoint=control,
        configs=configs,
        config_paths=paths,
        ground_credentials=str(keys / "ground") if options.secure else None,
    )


def status_line(elapsed_s: float, phase: str, progress: dict[int, Progress], drones: int, waypoints: int) -> str:
    """The periodic progress line of a swarm's flight (the demo's, a fleet's): who is airborne, who leads,
    the waypoints, the safety states."""
    airborne = sum(1 for p in progress.values() if p.airborne)
    if phase == "landing":
        phases = Counter(p.phase for p in progress.values())
        text = ", ".join(f"{k} {v}" for k, v in sorted(phases.items()))
        return f"[{elapsed_s:6.1f} s] {phase:<8} airborne {airborne}/{drones}  ({text})"
    flying = [p for p in progress.values() if p.phase == "flying"]
    leaders = Counter(p.leader for p in flying)
    leader = leaders.most_common(1)[0][0] if leaders else "-"
    reporter = next((p for p in flying if p.drone_id == leader), None)
    reached = reporter.waypoints_reached if reporter else max((p.waypoints_reached for p in flying), default=0)
    safety = Counter(p.safety for p in flying)
    safety_text = ", ".join(f"{k} {v}" for k, v in sorted(safety.items())) or "-"
    refused = sum(p.refused for p in progress.values())
    return (
        f"[{elapsed_s:6.1f} s] {phase:<8} airborne {airborne}/{drones}  leader {leader}  "
        f"waypoints {reached}/{waypoints}  safety {safety_text}" + (f"  refused {refused} msgs" if refused else "")
    )


def _refusal_bursts(progress: dict[int, Progress], before: dict[int, int], burst: int) -> list[str]:
    """Drones whose refused-message count grew by `burst` or more since `before` (updated in place)."""
    warnings = []
    for i, p in sorted(progress.items()):
        if p.refused - before.get(i, 0) >= burst:
            warnings.append(f"drone {i} refused {p.refused - before.get(i, 0)} messages (see drone_{i}.log)")
        before[i] = p.refused
    return warnings


def acting_leader_finished(progress: dict[int, Progress]) -> bool:
    """The drone that leads, by its own word, has flown the mission to its end."""
    return any(p.phase == "flying" and p.leader == p.drone_id and p.mission_finished for p in progress.values())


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
        self.backend: Backend | None = None
        self.plan: DemoPlan | None = None
        self.events: dict[str, float] = {}
        self.supervisor: VehicleSupervisor | None = None
        self.orphans: dict[int, dict[str, Any]] = {}  # drone -> its process's end and the landing asked for
        self.timed_out = False
        self.usage: dict[str, dict] = {}
        """CPU share and threads over the mission of the processes this one runs on this computer."""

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
        try:
            self.backend = load_backend()
        except BackendError as exc:
            raise SetupError(str(exc)) from exc
        self._clear(out)
        self.plan = plan = make_plan(self.options)
        self.say(
            f"flightstack demo: {plan.scenario_name}, {plan.drones} drones, policy {demo_policy(self.options)}, "
            f"leader failure at {plan.fail_at_s:.2f} s, episode {plan.episode_s:g} s; run directory {out}"
            if plan.fail_at_s is not None
            else f"flightstack demo: {plan.scenario_name}, {plan.drones} drones, no leader failure; {out}"
        )
        self._start_sitl(plan)  # first: its parent-death signal is set while this process has no threads yet
        self._check_scheduling(plan)
        try:
            self.station = GroundStation(plan.control_endpoint, SWARM, credentials=plan.ground_credentials)
            self.say(f"[{self.elapsed():6.1f} s] setup    {security_line(plan.ground_credentials)}")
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

    def _check_scheduling(self, plan: DemoPlan) -> None:
        """Say up front when the loops cannot have the CPU when they need it: on one computer the drones'
        loops, the SITL and this process take turns on its CPUs, and at normal priority a loop whose
        deadline comes waits behind whatever runs. The report says afterwards whether they held the rate."""
        cpus = os.cpu_count() or 1
        priority = self.options.realtime_priority
        refusal = "asked for" if priority is None else realtime_refusal(priority)
        scheduling = f"SCHED_FIFO {priority}" if refusal is None else f"normal priority ({refusal})"
        self.say(f"[{self.elapsed():6.1f} s] setup    {plan.drones} loops at {plan.configs[0].loop.rate_hz:g} Hz "
                 f"on {cpus} CPUs, loops at {scheduling}")  # fmt: skip
        if refusal is not None and plan.drones + 1 > cpus:
            self.say(
                f"flightstack demo: warning: {plan.drones} control loops and the SITL share {cpus} CPUs at "
                "normal priority: their ticks may run late. A real-time priority needs CAP_SYS_NICE or an "
                "rtprio limit (`ulimit -r`); the report says whether the loops held their rate."
            )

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
        assert self.backend is not None
        signing: dict[str, Any] = {"signing_keys": out / "keys"} if self.options.secure else {}
        if self.options.spawn_m is not None:
            signing["spawn_m"] = self.options.spawn_m
        if self.options.sitl_params:
            signing["params"] = self.options.sitl_params
        gcs_port = None
        if not self.options.secure:  # a signed GCS link would need the vehicles' keys at the ground station too
            try:
                gcs_port = free_udp_range(1)
            except OSError as exc:
                raise SetupError(str(exc)) from exc
            signing["gcs_port"] = gcs_port
        sitl_command = self.backend.sitl_command(
            vehicles=plan.drones,
            scenario_path=plan.scenario_path,
            seed=plan.seed,
            offboard_port=plan.offboard_base,
            out_dir=out / "sitl",
            **signing,
        )
        self.sitl = Child("sitl", sitl_command, out / "sitl.log", parent_death_signal=signal.SIGTERM)
        self.children.append(self.sitl)
        if gcs_port is not None:
            sysids = list(range(1, plan.drones + 1))
            self.supervisor = VehicleSupervisor(f"udpin://127.0.0.1:{gcs_port}", sysids).start()

    def _start_drones(self, plan: DemoPlan) -> None:
        out = self.options.out
        assert self.sitl is not None
        for i, path in enumerate(plan.config_paths):
            child = Child(f"drone {i}", [sys.executable, "-m", "flightstack.onboard", "--config", str(path)],
                          out / f"drone_{i}.log")  # fmt: skip
            self.drones.append(child)
            self.children.append(child)
        self.say(
            f"[{self.elapsed():6.1f} s] setup    sitl pid {self.sitl.pid} (offboard UDP "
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
                phases = {i: progress[i].phase if i in progress else "no word" for i in waiting}
                raise SetupError(f"drones {waiting} not airborne within {READY_TIMEOUT_S:g} s (phases {phases}); "
                                 f"see {self.options.out}/drone_<i>.log")  # fmt: skip
            if time.monotonic() >= next_line:
                seen = Counter(p.phase for p in progress.values())
                text = ", ".join(f"{k} {v}" for k, v in sorted(seen.items())) or "starting"
                self.say(f"[{self.elapsed():6.1f} s] takeoff  ready {len(ready)}/{plan.drones} ({text})")
                next_line += PROGRESS_EVERY_S
            time.sleep(0.05)

    def _fly(self, plan: DemoPlan, start_s: float) -> str:
        """Go, watch, stop: returns why the mission phase ended."""
        assert self.station is not None
        end_s = start_s + plan.episode_s
        finished_at: float | None = None
        assert self.sitl is not None
        meters = {"sitl": UsageMeter(self.sitl.pid).start(), "ground station": UsageMeter().start()}
        next_line = time.monotonic()
        refused: dict[int, int] = {}
        go_sends = 0
        reason = "episode over"
        try:
            while True:
                now = time.monotonic()
                _, progress = self.station.snapshot()
                if go_sends < 5 or any(p.phase == "ready" for p in progress.values()):
                    self.station.go(start_s, plan.episode_s)  # repeated: a late subscriber still hears it
                    go_sends += 1
                if finished_at is None and acting_leader_finished(progress):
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
                self._land_orphans()
                if now >= next_line:
                    self.say(status_line(self.elapsed(), "mission", progress, plan.drones, plan.waypoints_total))
                    for warning in _refusal_bursts(progress, refused, DROP_BURST):
                        self.say(f"[{self.elapsed():6.1f} s] warning  {warning}")
                    next_line += PROGRESS_EVERY_S
                self._check_deadline()
                time.sleep(0.1)
        except TimeoutError as exc:
            reason = str(exc)
        self.usage = {name: meter.result() for name, meter in meters.items()}
        self.events["stop_s"] = time.monotonic()
        self.say(f"[{self.elapsed():6.1f} s] landing  {reason}")
        return reason

    def _land_orphans(self) -> None:
        """A drone whose onboard process ended in the mission: land its vehicle through our own link (PX4
        would otherwise hover it armed in its offboard-loss failsafe)."""
        for i, child in enumerate(self.drones):
            if child.running or i in self.orphans:
                continue
            self.orphans[i] = {"exit_code": child.returncode, "ended_s": time.monotonic()}
            if self.supervisor is None:
                self.say(f"[{self.elapsed():6.1f} s] warning  drone {i}'s onboard process ended ({child.returncode}); "
                         "no ground-station link to land its vehicle")  # fmt: skip
                continue
            self.supervisor.land(i + 1)
            self.say(f"[{self.elapsed():6.1f} s] warning  drone {i}'s onboard process ended ({child.returncode}): "
                     "landing its vehicle through the ground station's link")  # fmt: skip

    def _land(self, plan: DemoPlan) -> None:
        assert self.station is not None
        deadline = min(time.monotonic() + LAND_GRACE_S, self.deadline)
        next_line = time.monotonic()
        while any(child.running for child in self.drones) and time.monotonic() < deadline:
            self.station.stop("mission over")
            if time.monotonic() >= next_line:
                _, progress = self.station.snapshot()
                self.say(status_line(self.elapsed(), "landing", progress, plan.drones, plan.waypoints_total))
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
        if self.supervisor is not None:
            supervisor, self.supervisor = self.supervisor, None
            supervisor.stop()
        for child in self.children:
            child.send_signal(signal.SIGTERM)
        for child in self.children:
            child.end(signal.SIGTERM)
        if self.station is not None:
            station, self.station = self.station, None
            station.close()  # never raises

    def _orphan_report(self) -> dict[str, Any]:
        """Each orphaned drone: its exit code and how long after its process ended its landing was asked for
        and accepted (seconds)."""
        landings = self.supervisor.landings if self.supervisor is not None else {}
        out = {}
        for i, orphan in sorted(self.orphans.items()):
            landing = landings.get(i + 1, {})
            asked, accepted = landing.get("asked_s"), landing.get("accepted_s")
            out[str(i)] = {
                "exit_code": orphan["exit_code"],
                "land_asked_after_s": None if asked is None else round(asked - orphan["ended_s"], 3),
                "land_accepted_after_s": None if accepted is None else round(accepted - orphan["ended_s"], 3),
                "result": landing.get("result", "no ground-station link"),
            }
        return out

    def _report(self, plan: DemoPlan, outcome: str) -> int:
        report = build_report(self.options.out, plan, self.events, outcome, self.timed_out, self.elapsed(), self.usage)
        report["wall_s"] = round(self.elapsed(), 1)
        report["orphans"] = self._orphan_report()
        if self.station is not None:
            report["control_drops"] = self.station.drops.counts()
        (self.options.out / "report.json").write_text(json.dumps(report, indent=2))
        if not report["loops"]["held"]:
            self.say(f"flightstack demo: warning: {report['loops']['verdict']}")
        self.say(
            f"[{self.elapsed():6.1f} s] report   {self.options.out / 'report.md'}: "
            f"{'SUCCESS' if report['success'] else 'FAILED'}"
            + ("" if report["success"] else f" ({'; '.join(report['failures'])})")
        )
        return 0 if report["success"] else 1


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


__all__ = ["DEMO_SCENARIO", "SHORT_OVERRIDES", "Demo", "DemoOptions", "make_plan", "run_demo"]
