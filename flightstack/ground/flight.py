"""`flightstack fleet fly`: a fleet file's mission flown on its vehicles (docs/fleet.md).

In order:
1. preflight (`flightstack.ground.preflight`) with the file's geofence uploaded to every vehicle as PX4's own
   safety layer; the vehicles that fail are excluded, or nobody flies, as the file says;
2. the onboard processes: those of `local` vehicles are started here, one per vehicle, each with its own
   MAVSDK link to its vehicle (`onboard_link`); those of `remote` vehicles already run on their companion
   computers (`flightstack fleet configs` wrote their configs). Every one connects to its vehicle, measures
   its clock against this ground station (the swarm's timebase) and waits in `standby`;
3. the launch (`flightstack.control.Launch`): the drones that fly, the first leader among them and the
   staged take-off (`takeoff.stage_size` vehicles at a time, `takeoff.stage_interval_s` apart, in the file's
   order), all on the timebase. A drone left out stands down without arming;
4. the mission, as the demo flies it: every drone ready, the go, the acting leader's last waypoint, the stop;
5. the report (`fleet_report.json` and `.md` in the run directory): who flew, who was excluded and why, each
   drone's outcome, the vehicles the ground station had to land itself.

Supervision: the ground station holds its own MAVLink link to every flying vehicle (the file's `link`,
`flightstack.ground.supervisor`). A drone whose onboard process dies (a local process's exit, or a remote
one's progress silent for `REMOTE_SILENT_S`) is landed through it at once. A vehicle that cannot take part
before the launch is excluded like a preflight failure; after the launch every drone's mesh counts on every
member, so a member lost during take-off ends the flight (every drone lands).

Drone k of the flight is the k-th enabled vehicle of the file, as in its rehearsal, so the two fly the same
swarm; the report maps drones to vehicle ids. Exit codes: 0 the mission was flown and every drone landed by
itself, 1 nobody took off (preflight, the rehearsal) or the flight failed, 2 setup error, 130 interrupted.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..brief import make_brief, observation_spec
from ..config import ConfigError
from ..control import Launch, Progress
from ..onboard import OnboardConfig
from ..peer import security_line
from ..policy_runtime import resolve_policy
from ..ports import free_ports
from ..profile import load_profile
from ..scenario import load_scenario
from .demo import GO_DELAY_S, LAND_GRACE_S, PROGRESS_EVERY_S, SETTLE_S, acting_leader_finished, status_line
from .fleet import Fleet, FleetVehicle
from .preflight import PreflightReport, format_report, preflight
from .processes import Child
from .report import read_json
from .station import GroundStation
from .supervisor import VehicleSupervisor

STANDBY_TIMEOUT_S = 60.0  # from the start of the onboard processes: import, connect, clock
LAUNCH_DELAY_S = 1.0  # the first take-off lies this far after the launch is first sent
READY_MARGIN_S = 40.0  # after the last stage's take-off: climb, mesh
STAND_DOWN_S = 6.0
REMOTE_SILENT_S = 2.0  # a remote drone's progress (2 Hz) silent this long: its onboard process is lost
STANDBY_WAIT_S = 3600.0  # how long an onboard process in standby waits for a launch (a companion booted early)
ENDED = ("landed", "failed", "error", "stood_down")


class FlightAborted(RuntimeError):
    """The fleet does not fly (or stops): the message says why; exit code 1."""


@dataclass
class FlyOptions:
    out: Path = Path("runs/fleet")
    set_params: bool = False
    limit_s: float = 600.0
    realtime_priority: int | None = None


def fleet_scenario(fleet: Fleet):
    """The scenario the fleet flies: the file's, with its enabled vehicles, its waypoints, no scripted failure."""
    overrides: dict[str, Any] = {
        "swarm.drones": len(fleet.enabled),
        "mission.waypoints_m": [list(w) for w in fleet.waypoints_m],
        "events.leader_failure_s": None,
    }
    return load_scenario(fleet.scenario.source, **overrides)


def require_onboard_links(fleet: Fleet) -> None:
    for k, vehicle in enumerate(fleet.vehicles):
        if vehicle.enabled and vehicle.onboard_link is None:
            raise ConfigError(fleet.source, f"vehicles[{k}].onboard_link",
                              "required to fly: the onboard process's own link to the vehicle")  # fmt: skip


def mesh_endpoints(fleet: Fleet) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """Every enabled vehicle's mesh (listen, connect): the file's endpoints, or for a vehicle that names none
    a loopback port chosen now, connecting to the loopback ports chosen before it (all on this computer).
    With a router, every drone connects to the ground station's address alone (`control` is that address)."""
    vehicles = fleet.enabled
    if fleet.ground_station.router:
        return [((), ()) for _ in vehicles]  # onboard_configs connects every drone to the router
    spare = iter(free_ports(sum(1 for v in vehicles if not (v.zenoh.listen or v.zenoh.connect)) or 1))
    protocol = "tls" if fleet.credentials else "tcp"
    chosen: list[str] = []
    out = []
    for vehicle in vehicles:
        if vehicle.zenoh.listen or vehicle.zenoh.connect:
            out.append((vehicle.zenoh.listen, vehicle.zenoh.connect))
            continue
        endpoint = f"{protocol}/127.0.0.1:{next(spare)}"
        out.append(((endpoint,), tuple(chosen)))
        chosen.append(endpoint)
    return out


def onboard_configs(
    fleet: Fleet,
    *,
    control: str,
    mesh: list[tuple[tuple[str, ...], tuple[str, ...]]],
    log_dir: Path,
    realtime_priority: int | None = None,
) -> list[OnboardConfig]:
    """Every enabled vehicle's onboard config (drone k: the k-th enabled vehicle), as `fleet fly` starts its
    local processes with and `fleet configs` writes them for the companion computers."""
    require_onboard_links(fleet)
    scenario = fleet_scenario(fleet)
    brief = make_brief(scenario, scenario.seed)
    n = brief.drones
    period_s = 1.0 / scenario.physics.policy_rate_hz
    configs = []
    for k, vehicle in enumerate(fleet.enabled):
        assert vehicle.onboard_link is not None  # required above
        profile = load_profile(vehicle.type.profile)
        loop = replace(
            brief.loop_config(k), tick_phase_s=k * period_s / n, obs_spec=observation_spec(scenario, profile)
        )
        listen, connect = ((), (control,)) if fleet.ground_station.router else mesh[k]
        credentials = None if fleet.credentials is None else str(Path(fleet.credentials) / f"drone_{k}")
        configs.append(
            OnboardConfig(
                loop=loop,
                safety=brief.safety_config(),
                address=vehicle.onboard_link.mavsdk_url,
                swarm=fleet.swarm,
                listen=listen,
                connect=connect,
                control=control,
                policy=resolve_policy(vehicle.type.policy, argument=f"types.{vehicle.type.name}.policy"),
                zones=brief.zones,
                takeoff_altitude_m=scenario.swarm.spawn.altitude_m,
                duration_s=scenario.episode_s,
                log_path=str(log_dir / f"drone_{k}.jsonl"),
                summary_path=str(log_dir / f"drone_{k}.summary.json"),
                profile=vehicle.type.profile,
                header={"fleet": fleet.source, "fleet_sha256": fleet.sha256, "vehicle_id": vehicle.id},
                realtime_priority=realtime_priority,
                credentials=credentials,
                await_launch=True,
                launch_timeout_s=STANDBY_WAIT_S,
                ground_lost_action=fleet.ground_station_lost.action,
                ground_lost_timeout_s=fleet.ground_station_lost.timeout_s,
                zenoh_mode="client" if fleet.ground_station.router else "peer",
            )
        )
    return configs


def control_endpoints(fleet: Fleet) -> tuple[str, str]:
    """(where the ground station listens, where the drones reach it): the file's, else a loopback port."""
    if fleet.ground_station.address is not None:
        return fleet.ground_station.listen[0], fleet.ground_station.address
    endpoint = f"{'tls' if fleet.credentials else 'tcp'}/127.0.0.1:{free_ports(1)[0]}"
    return endpoint, endpoint


@dataclass
class Member:
    """One drone of the flight: its vehicle, and its onboard process when this ground station started it."""

    drone: int
    vehicle: FleetVehicle
    child: Child | None = None
    lost: str = ""  # why its onboard process counts as gone ("": it is not)
    landing: dict[str, Any] = field(default_factory=dict)


class FleetFlight:
    """One `fleet fly` (module docstring)."""

    def __init__(self, fleet: Fleet, options: FlyOptions, say=print) -> None:
        self.fleet, self.options, self.say = fleet, options, say
        self.started = time.monotonic()
        self.deadline = self.started + options.limit_s
        self.station: GroundStation | None = None
        self.children: list[Child] = []
        self.members: dict[int, Member] = {}
        self.excluded: dict[int, str] = {}  # vehicle id -> why
        self.supervisors: dict[int, VehicleSupervisor] = {}  # drone -> its vehicle's ground link
        self.preflight: PreflightReport | None = None
        self.events: dict[str, float] = {}  # launch_s, go_s, mission_finished_s, ended_s: on the station's clock
        self.launched = False
        self.outcome = ""
        self.standby: dict[str, Any] = {}  # each member's clock bound and mesh view when it was launched
        self.landings: dict[int, dict[str, Any]] = {}  # drone -> the landing its ground link was asked for

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def line(self, phase: str, text: str) -> None:
        self.say(f"[{self.elapsed():6.1f} s] {phase:<8} {text}")

    def run(self) -> int:
        try:
            return self._run()
        except FlightAborted as exc:
            self.outcome = str(exc)
            self.say(f"flightstack fleet fly: {exc}")
            self._end_all()
            self._report(success=False)
            return 1
        except KeyboardInterrupt:
            self.outcome = "interrupted"
            self.say("flightstack fleet fly: interrupted: every vehicle lands")
            self._end_all()
            self._report(success=False)
            return 130
        finally:
            self._end_all()

    # -- the phases --------------------------------------------------------------------------------------
    def _run(self) -> int:
        fleet, out = self.fleet, self.options.out
        require_onboard_links(fleet)
        out.mkdir(parents=True, exist_ok=True)
        for old in [*out.glob("drone_*"), *out.glob("fleet_report.*"), out / "preflight.json", out / "standby.json"]:
            old.unlink(missing_ok=True)
        enabled = fleet.enabled
        self.say(f"flightstack fleet fly: {fleet.swarm} ({fleet.source}, sha256 {fleet.sha256[:16]}), "
                 f"{len(enabled)} vehicles enabled; run directory {out}")  # fmt: skip
        self.preflight = report = asyncio.run(
            preflight(
                fleet,
                set_params=self.options.set_params,
                upload_geofence=True,
                progress=lambda text: self.line("check", text),
            )
        )
        (out / "preflight.json").write_text(json.dumps(report.to_dict(), indent=2))
        self.say(format_report(report))
        self.excluded = {int(k): v for k, v in report.excluded.items()}
        listen, address = control_endpoints(fleet)
        configs = onboard_configs(
            fleet, control=address, mesh=mesh_endpoints(fleet), log_dir=out,
            realtime_priority=self.options.realtime_priority,
        )  # fmt: skip
        try:
            self.station = GroundStation(
                listen, fleet.swarm, credentials=self._ground_credentials(), router=fleet.ground_station.router
            )
        except Exception as exc:
            raise FlightAborted(f"cannot open the ground station's Zenoh session on {listen}: {exc}") from exc
        self.line("setup", f"control on {listen}; {security_line(self._ground_credentials())}")
        if not report.go:
            self._stand_down(f"preflight: {report.reason}")
            raise FlightAborted(f"nobody takes off: {report.reason}")
        for k, vehicle in enumerate(enabled):
            if vehicle.id in report.flying:
                self.members[k] = Member(k, vehicle)
        self._start_onboard(configs)
        self._wait_standby()
        self._launch()
        self._wait_ready()
        self._fly()
        self._land()
        success = self._report(success=None)
        return 0 if success else 1

    def _ground_credentials(self) -> str | None:
        return None if self.fleet.credentials is None else str(Path(self.fleet.credentials) / "ground")

    def _start_onboard(self, configs: list[OnboardConfig]) -> None:
        out = self.options.out
        for k, member in self.members.items():
            path = out / f"drone_{k}.json"
            configs[k].write(path)
            if member.vehicle.onboard == "local":
                command = [sys.executable, "-m", "flightstack.onboard", "--config", str(path)]
                member.child = Child(f"drone {k}", command, out / f"drone_{k}.log")
                self.children.append(member.child)
            supervisor = VehicleSupervisor(member.vehicle.link.mavsdk_url, [member.vehicle.sysid]).start()
            self.supervisors[k] = supervisor
        local = sum(1 for m in self.members.values() if m.child is not None)
        self.line("setup", f"{local} onboard processes started here, {len(self.members) - local} remote; "
                           f"drones {self._names(self.members)}")  # fmt: skip

    def _names(self, drones) -> str:
        return ", ".join(f"{k} (vehicle {self.members[k].vehicle.id})" for k in sorted(drones))

    def _phases(self) -> dict[int, Progress]:
        assert self.station is not None
        return self.station.snapshot()[1]

    def _phase_counts(self) -> str:
        progress = self._phases()
        phases = Counter(progress[k].phase if k in progress else "no word" for k in self.members)
        return ", ".join(f"{phase} {n}" for phase, n in sorted(phases.items()))

    def _check_processes(self) -> list[Member]:
        """Members whose onboard process is gone before its flight ended: a local one exited, a remote one,
        heard before, fell silent. (One that said it landed, failed or stood down has ended, not died.)"""
        assert self.station is not None
        lost = []
        progress = self._phases()
        for member in self.members.values():
            last = progress.get(member.drone)
            if member.lost or (last is not None and last.phase in ENDED):
                continue
            silent_s = self.station.silent_s(member.drone)
            gone_s = self.station.gone_s(member.drone)
            if member.child is not None and not member.child.running:
                member.lost = f"its onboard process exited ({member.child.returncode})"
            elif member.child is None and gone_s is not None:
                member.lost = (
                    f"its remote onboard process is gone (its control session, {self.station.now() - gone_s:.2f} s ago)"
                )
            elif member.child is None and REMOTE_SILENT_S < silent_s < math.inf:
                member.lost = f"its remote onboard process is silent for {silent_s:.1f} s"
            if member.lost:
                lost.append(member)
        return lost

    def _check_deadline(self) -> None:
        if time.monotonic() > self.deadline:
            raise FlightAborted(f"wall-clock limit of {self.options.limit_s:g} s reached")

    def _standby_checks(self, progress: dict[int, Progress]) -> dict[int, str]:
        """What keeps each member from the launch ("" when nothing does): standby itself, its clock against
        the ground station within `preflight.clock_offset_max_ms`, and the mesh (it sees every other member)."""
        limit_ms = self.fleet.preflight.clock_offset_max_ms
        out = {}
        for k in self.members:
            p = progress.get(k)
            if p is None or p.phase != "standby":
                out[k] = f"not in standby ({p.phase if p else 'no word'})"
            elif not 0.0 <= p.clock_bound_ms <= limit_ms:
                out[k] = f"clock offset known within {p.clock_bound_ms:.2f} ms (needs <= {limit_ms:g} ms)"
            elif missing := sorted(set(self.members) - {k} - set(p.peers)):
                out[k] = f"does not hear drones {missing} on the mesh"
            else:
                out[k] = ""
        return out

    def _mesh_culprits(self, progress: dict[int, Progress]) -> dict[int, str]:
        """Who to exclude for an incomplete mesh: the member the fewest others hear, until every remaining
        member hears every other (a drone nobody hears is the fault, not everyone who misses it)."""
        members = set(self.members)
        out: dict[int, str] = {}
        while len(members) > 1:
            heard_by = {k: sum(1 for j in members - {k} if j in progress and k in progress[j].peers) for k in members}
            if all(n == len(members) - 1 for n in heard_by.values()):
                break
            worst = min(sorted(members), key=lambda k: heard_by[k])
            out[worst] = f"heard by {heard_by[worst]} of the {len(members) - 1} other drones on the mesh"
            members.discard(worst)
        return out

    def _wait_standby(self) -> None:
        """Every member in standby with its clock and mesh checked, or excluded (or all aborted) by the file's
        failure policy; the checks go to standby.json."""
        deadline = time.monotonic() + STANDBY_TIMEOUT_S
        next_line = time.monotonic()
        while True:
            progress = self._phases()
            checks = self._standby_checks(progress)
            waiting = [k for k, why in checks.items() if why]
            failed = {m.drone: m.lost for m in self._check_processes()}
            for k in waiting:
                if k in progress and progress[k].phase in ENDED:
                    failed.setdefault(k, f"its onboard process ended in {progress[k].phase}")
            if time.monotonic() > deadline and not failed:
                failed = {k: why for k, why in checks.items() if why and "mesh" not in why}
                failed = failed or self._mesh_culprits(progress)
                failed = {k: f"{why}, {STANDBY_TIMEOUT_S:g} s after the start" for k, why in failed.items()}
            if failed:
                self._exclude_before_launch(failed)
                continue
            if not waiting:
                self._record_standby(progress)
                return
            if time.monotonic() >= next_line:
                self.line("standby", f"{len(self.members) - len(waiting)}/{len(self.members)} ({self._phase_counts()})")
                next_line += PROGRESS_EVERY_S
            self._check_deadline()
            time.sleep(0.05)

    def _record_standby(self, progress: dict[int, Progress]) -> None:
        limit_ms = self.fleet.preflight.clock_offset_max_ms
        rows = {
            str(k): {"vehicle_id": self.members[k].vehicle.id, "clock_bound_ms": round(progress[k].clock_bound_ms, 3),
                     "clock_limit_ms": limit_ms, "hears": list(progress[k].peers)}
            for k in sorted(self.members)
        }  # fmt: skip
        self.standby = rows
        (self.options.out / "standby.json").write_text(json.dumps(rows, indent=2))
        worst = max(progress[k].clock_bound_ms for k in self.members)
        self.line("standby", f"{len(rows)} drones connected; clocks within {worst:.2f} ms of the ground station's "
                             f"(needs <= {limit_ms:g} ms); mesh complete, every drone hears every other")  # fmt: skip

    def _exclude_before_launch(self, failed: dict[int, str]) -> None:
        for k, why in sorted(failed.items()):
            member = self.members.pop(k)
            self.excluded[member.vehicle.id] = f"before take-off: {why}"
            self.line("standby", f"drone {k} (vehicle {member.vehicle.id}) {why}")
            if member.child is not None:
                member.child.end(signal.SIGTERM)
        fleet = self.fleet
        if fleet.on_vehicle_failure == "abort_all":
            self._stand_down("a vehicle failed before take-off")
            raise FlightAborted(f"nobody takes off: on_vehicle_failure is abort_all and {sorted(failed)} failed")
        if len(self.members) < fleet.min_vehicles:
            self._stand_down("too few vehicles")
            raise FlightAborted(f"nobody takes off: {len(self.members)} left, min_vehicles is {fleet.min_vehicles}")

    def _stand_down(self, reason: str) -> None:
        """Tell every onboard process still waiting for a launch that none will come: the stop, repeated until
        every remote one (which may connect late: Zenoh retries with a back-off of up to 4 s) has said it
        ended, or STAND_DOWN_S."""
        assert self.station is not None
        remote = [k for k, v in enumerate(self.fleet.enabled) if v.onboard == "remote"]
        deadline = time.monotonic() + STAND_DOWN_S
        while True:
            self.station.stop(f"stood down: {reason}")
            progress = self._phases()
            if all(k in progress and progress[k].phase in ENDED for k in remote) or time.monotonic() > deadline:
                return
            time.sleep(0.2)

    def _launch(self) -> None:
        assert self.station is not None
        members = sorted(self.members)
        leader = 0 if 0 in self.members else members[0]
        takeoff = self.fleet.takeoff
        start = self.station.now() + LAUNCH_DELAY_S
        self.launch = Launch(tuple(members), leader, start, takeoff.stage_size, takeoff.stage_interval_s)
        self.events["launch_s"] = start
        self.last_takeoff_s = self.launch.takeoff_s(members[-1])
        stages = -(-len(members) // takeoff.stage_size)
        self.line("launch", f"drones {members}, leader {leader}, {stages} stages of {takeoff.stage_size}, "
                            f"{takeoff.stage_interval_s:g} s apart")  # fmt: skip
        self.station.launch(self.launch)
        self.launched = True

    def _wait_ready(self) -> None:
        assert self.station is not None
        deadline = self.last_takeoff_s + READY_MARGIN_S
        next_line = time.monotonic()
        while True:
            ready, progress = self.station.snapshot()
            if any(k in progress and progress[k].phase == "standby" for k in self.members):
                self.station.launch(self.launch)  # repeated until every member has heard it
            if set(self.members) <= ready:
                self.line("takeoff", "every drone airborne and meshed")
                return
            lost = self._check_processes()
            ended = [k for k in self.members if k in progress and progress[k].phase in ENDED]
            if lost or ended:
                self._land_orphans(lost)
                names = self._names([m.drone for m in lost] + ended)
                raise FlightAborted(f"drones {names} lost during take-off: every drone lands")
            if self.station.now() > deadline:
                waiting = sorted(set(self.members) - ready)
                raise FlightAborted(f"drones {waiting} not airborne within {READY_MARGIN_S:g} s of the last "
                                    "take-off: every drone lands")  # fmt: skip
            if time.monotonic() >= next_line:
                ready_now = len(ready & set(self.members))
                self.line("takeoff", f"ready {ready_now}/{len(self.members)} ({self._phase_counts()})")
                next_line += PROGRESS_EVERY_S
            self._check_deadline()
            time.sleep(0.05)

    def _fly(self) -> None:
        assert self.station is not None
        episode_s = self._episode_s()
        start_s = self.station.now() + GO_DELAY_S
        end_s = start_s + episode_s
        self.events["go_s"] = start_s
        finished_at: float | None = None
        next_line = time.monotonic()
        go_sends = 0
        self.outcome = "episode over"
        waypoints = len(self.fleet.waypoints_m)
        while True:
            now = self.station.now()
            progress = {k: p for k, p in self._phases().items() if k in self.members}
            if go_sends < 5 or any(p.phase == "ready" for p in progress.values()):
                self.station.go(start_s, episode_s)
                go_sends += 1
            if finished_at is None and acting_leader_finished(progress):
                finished_at = now
                self.events["mission_finished_s"] = now
                self.line("mission", "finished by the acting leader; settling")
            if finished_at is not None and now >= finished_at + SETTLE_S:
                self.outcome = "mission finished"
                break
            if now >= end_s:
                break
            self._land_orphans(self._check_processes())
            if all(m.lost or (k in progress and progress[k].phase in ENDED) for k, m in self.members.items()):
                self.outcome = "every drone ended its flight before the mission's end (landed by PX4 or lost)"
                break
            if time.monotonic() >= next_line:
                self.say(status_line(self.elapsed(), "mission", progress, len(self.members), waypoints))
                next_line += PROGRESS_EVERY_S
            if time.monotonic() > self.deadline:
                self.outcome = f"wall-clock limit of {self.options.limit_s:g} s reached"
                break
            time.sleep(0.1)
        self.line("landing", self.outcome)

    def _episode_s(self) -> float:
        return fleet_scenario(self.fleet).episode_s

    def _land_orphans(self, lost: list[Member]) -> None:
        for member in lost:
            member.landing = {"lost_s": time.monotonic(), "why": member.lost}
            self.supervisors[member.drone].land(member.vehicle.sysid)
            self.line("warning", f"drone {member.drone} (vehicle {member.vehicle.id}): {member.lost}: landing it "
                                 "through the ground station's link")  # fmt: skip

    def _land(self) -> None:
        assert self.station is not None
        deadline = min(time.monotonic() + LAND_GRACE_S, self.deadline)
        next_line = time.monotonic()
        while time.monotonic() < deadline:
            self.station.stop("mission over")
            progress = {k: p for k, p in self._phases().items() if k in self.members}
            down = [k for k, m in self.members.items() if m.lost or (k in progress and progress[k].phase in ENDED)]
            if len(down) == len(self.members) and not any(m.child and m.child.running for m in self.members.values()):
                break
            if time.monotonic() >= next_line:
                self.say(status_line(self.elapsed(), "landing", progress, len(self.members), 0))
                next_line += PROGRESS_EVERY_S
            time.sleep(0.2)

    def _end_all(self) -> None:
        """On every path: a flight in the air is landed (the stop to every drone, and through the ground
        station's own link where the launch has gone out), then every started process is ended."""
        if self.station is not None and self.launched and "ended_s" not in self.events:
            self.events["ended_s"] = time.monotonic()
            for _ in range(5):
                self.station.stop("the ground station ends the flight")
                time.sleep(0.05)
            progress = self.station.snapshot()[1]
            for member in self.members.values():
                last = progress.get(member.drone)
                if last is not None and last.phase in (*ENDED, "starting", "connecting", "standby"):
                    continue  # down already, or never up
                if member.drone in self.supervisors and not member.landing:
                    self.supervisors[member.drone].land(member.vehicle.sysid)
        landed_by = time.monotonic() + (LAND_GRACE_S if self.launched else 0.0)  # one grace for all of them
        for child in self.children:
            if child.running:
                child.wait(landed_by - time.monotonic())
        for child in self.children:  # all at once, then each in turn: their kill graces run side by side
            child.send_signal(signal.SIGTERM)
        for child in self.children:
            child.end(signal.SIGTERM)
        for supervisor in self.supervisors.values():
            supervisor.stop()
        self.landings.update({k: dict(s.landings.get(self.members[k].vehicle.sysid, {}))
                              for k, s in self.supervisors.items() if k in self.members})  # fmt: skip
        self.supervisors.clear()
        if self.station is not None:
            station, self.station = self.station, None
            station.close()  # never raises

    # -- the report --------------------------------------------------------------------------------------
    def _report(self, success: bool | None) -> bool:
        out = self.options.out
        drones: dict[str, Any] = {}
        progress = self._phases() if self.station is not None else {}
        for k, member in sorted(self.members.items()):
            summary = read_json(out / f"drone_{k}.summary.json") if member.child is not None else None
            last = progress.get(k)
            drones[str(k)] = {
                "vehicle_id": member.vehicle.id,
                "onboard": member.vehicle.onboard,
                "phase": summary.get("phase") if summary else (last.phase if last else "no word"),
                "waypoints_reached": summary.get("waypoints_reached") if summary else (
                    last.waypoints_reached if last else 0),
                "exit_code": None if member.child is None else member.child.returncode,
                "error": (summary or {}).get("error", ""),
                "lost": member.lost,
                "ground_landing": self._landing(k),
            }  # fmt: skip
        landed_by_ground = {k: d for k, d in drones.items() if d["lost"]}
        finished = self.outcome == "mission finished"
        every_landed = all(d["phase"] == "landed" for d in drones.values())
        if success is None:
            success = finished and every_landed and not landed_by_ground
        failures = []
        if not finished:
            failures.append(f"the mission was not finished ({self.outcome})")
        if not every_landed:
            failures.append("not every drone landed by itself: " + ", ".join(
                f"{k} {d['phase']}" for k, d in drones.items() if d["phase"] != "landed"))  # fmt: skip
        report = {
            "fleet": self.fleet.source,
            "sha256": self.fleet.sha256,
            "success": success,
            "outcome": self.outcome,
            "failures": failures if not success else [],
            "flew": {k: d["vehicle_id"] for k, d in drones.items()},
            "excluded": {str(v): why for v, why in sorted(self.excluded.items())},
            "drones": drones,
            "landed_by_ground_station": landed_by_ground,
            "launch": None
            if not self.launched
            else {
                "members": list(self.launch.members),
                "leader": self.launch.leader,
                "stage_size": self.launch.stage_size,
                "stage_interval_s": self.launch.stage_interval_s,
            },
            "standby": self.standby,
            "timeline_s": self._timeline(),
            "preflight_s": None if self.preflight is None else round(self.preflight.elapsed_s, 2),
            "wall_s": round(self.elapsed(), 1),
        }
        (out / "fleet_report.json").write_text(json.dumps(report, indent=2))
        (out / "fleet_report.md").write_text(_markdown(report))
        self.line("report", f"{out / 'fleet_report.md'}: {'SUCCESS' if success else 'FAILED'}"
                            + ("" if success else f" ({'; '.join(failures) or self.outcome})"))  # fmt: skip
        return success

    def _timeline(self) -> dict[str, float]:
        """When the go, the mission's end and the flight's end came, in seconds after the first take-off."""
        first = self.events.get("launch_s")
        if first is None:
            return {}
        return {k.removesuffix("_s"): round(v - first, 2) for k, v in self.events.items() if k != "launch_s"}

    def _landing(self, drone: int) -> dict[str, Any] | None:
        """The landing the ground station asked of drone's vehicle over its own link: when, and the answer."""
        supervisor = self.supervisors.get(drone)
        member = self.members[drone]
        landing = supervisor.landings.get(member.vehicle.sysid) if supervisor else self.landings.get(drone)
        if not landing:
            return None
        asked, accepted = landing.get("asked_s"), landing.get("accepted_s")
        lost = member.landing.get("lost_s")
        return {
            "result": landing.get("result"),
            "asked_after_lost_s": None if asked is None or lost is None else round(asked - lost, 3),
            "accepted_after_asked_s": None if asked is None or accepted is None else round(accepted - asked, 3),
        }


def _markdown(report: dict[str, Any]) -> str:
    lines = [
        f"# Fleet flight: {'SUCCESS' if report['success'] else 'FAILED'}",
        "",
        f"Fleet file `{report['fleet']}` (sha256 `{report['sha256'][:16]}`): {report['outcome']}.",
        "",
        "| drone | vehicle | onboard | phase | waypoints | landed by the ground station |",
        "|---|---|---|---|---|---|",
    ]
    for k, d in report["drones"].items():
        lines.append(f"| {k} | {d['vehicle_id']} | {d['onboard']} | {d['phase']} | {d['waypoints_reached']} | "
                     f"{d['lost'] or 'no'} |")  # fmt: skip
    if report["excluded"]:
        lines += ["", "Excluded:", ""] + [f"- vehicle {v}: {why}" for v, why in report["excluded"].items()]
    if report["failures"]:
        lines += ["", "Failures:", ""] + [f"- {f}" for f in report["failures"]]
    return "\n".join(lines) + "\n"


def fly(fleet: Fleet, options: FlyOptions, say=print) -> int:
    """Fly the fleet (module docstring); the exit code. SIGTERM and SIGHUP act as Ctrl-C (and SIGINT does even
    when a background shell ignored it): every vehicle lands."""
    import threading

    previous = {}
    if threading.current_thread() is threading.main_thread():
        signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {sig: signal.signal(sig, signal.default_int_handler) for sig in signals}
    try:
        return FleetFlight(fleet, options, say).run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


__all__ = ["FleetFlight", "FlyOptions", "fly", "mesh_endpoints", "onboard_configs", "require_onboard_links"]
