"""One drone's onboard process: `flightstack onboard --config drone_<i>.json` (or `python -m flightstack.onboard`).

Everything the drone needs is in its config file (`OnboardConfig`, JSON): the loop's configuration (specs,
rate, geofence, mission), the safety thresholds, the MAVSDK address of its vehicle, its Zenoh endpoints (the
swarm mesh, and the ground station's control endpoint), the policy, the takeoff altitude and, for a scripted
motor failure, the mission time at which it cuts its own motors. Nothing here knows the simulator exists.
With `credentials` both Zenoh sessions are mutual TLS with access control, with `mavlink_key` MAVSDK talks to
the vehicle through a MAVLink 2 signing relay (`flightstack.signing`; docs/security.md); the first log line
says which protections are on, and so does the summary.

The flight, in order:
1. open the control session to the ground station and the peer link to the swarm; publish progress (the
   phase, leader, waypoints) on `swarm/v1/<swarm>/progress/<id>` twice a second from here on (every
   mission-control message and key is `flightstack.control`'s), and measure this drone's clock against the
   ground station's, the swarm's timebase, with clock exchanges on the control session from here on
   (`flightstack.timesync`);
2. connect to the vehicle, arm, take off; wait until every other drone's liveliness token is seen and the
   clock is measured within `SYNC_MAX_BOUND_S` (the estimate goes to stdout, the flight log's `timebase`
   event and the summary);
3. announce readiness (`ready/<id>`) and wait for the ground station's go (`go`: the common start on the
   timebase);
4. run the `DroneLoop` (its peer stamps, start and aligned ticks on the timebase) from that start until the
   ground station says stop (`stop`), the episode's duration has passed, the vehicle goes down, or the
   process that started this one is gone;
5. land, write the summary (`OnboardConfig.summary_path`) and exit.

A drone given `fail_at_s` instead cuts its motors (MAVSDK kill) at that mission time and exits without
landing: its loop ends when the vehicle reports itself disarmed, its peer messages stop, and the others
elect a new leader (see `flightstack.loop`).

Exit codes: 0 the drone flew its part (a scripted failure included), 1 the flight went wrong (vehicle refused
or timed out, no go, landing failed), 2 the config file is unusable.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import itertools
import json
import math
import os
import re
import secrets
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .action import ActionSpec
from .control import (
    MAX_START_IN_S,
    PHASES,
    PROGRESS_PEERS_MAX,
    ControlDropReason,
    ControlMessageError,
    DropCounts,
    Go,
    Launch,
    Progress,
    Ready,
    Stop,
    TimeReply,
    TimeRequest,
    decode,
    encode,
    go_key,
    launch_key,
    presence_key,
    progress_key,
    ready_key,
    stop_key,
    time_key,
)
from .estimation import NeighbourConfig, NeighbourTracks, OwnStateConfig, OwnStateEstimator
from .flightlog import FlightLog
from .guidance import GuidanceConfig
from .loop import DroneLoop, LoopConfig, MissionConfig, Policy, check_realtime_priority, realtime, settle_heap
from .observation import ObservationSpec
from .peer import PeerLink, security_line, zenoh_config
from .ports import free_ports
from .profile import load_profile
from .safety import Geofence, SafetyConfig, SafetyMonitor
from .signing import read_key
from .timesync import MAX_ROUND_TRIP_S, ClockSync, TimeSample
from .usage import UsageMeter
from .vehicle import VehicleError, WallClock
from .zones import ZoneRadii

CONFIG_FORMAT = "flightstack-onboard-v1"
PROGRESS_PERIOD_S = 0.5
RELAY_START_TIMEOUT_S = 10.0
DROP_BURST = 10
"""Refused messages within one progress period that make the drone warn on stderr: garbage or forgeries, or
a peer publishing another version."""
CONNECT_TIMEOUT_S = 30.0
TAKEOFF_TIMEOUT_S = 30.0
MESH_TIMEOUT_S = 20.0
GO_TIMEOUT_S = 60.0
LAND_TIMEOUT_S = 20.0
PX4_LANDING_TIMEOUT_S = 120.0
"""A landing PX4 flies on someone else's word may be a return first: it is waited for this long."""
SYNC_FAST_PERIOD_S = 0.05
SYNC_PERIOD_S = 0.5
SYNC_TIMEOUT_S = 10.0
FINISH_SETTLE_S = 3.0
"""Without the ground station (`ground_lost_action: finish`), a drone lands this long after the mission's
end, as the ground station would have had it."""
SYNC_MAX_BOUND_S = 0.005
"""A drone announces itself ready only once its clock is known to the timebase within this much."""
GROUND_LOST_ACTIONS = ("finish", "hold", "land")


# -- the config file ---------------------------------------------------------------------------------------
def loop_config_to_dict(config: LoopConfig) -> dict[str, Any]:
    """A LoopConfig as JSON-ready data (the specs as their metadata entries); `loop_config_from_dict` reads it."""
    data = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    data["obs_spec"] = config.obs_spec.to_metadata()
    data["action_spec"] = config.action_spec.to_metadata()
    data["geofence_m"] = list(config.geofence_m)
    if config.mission is not None:
        mission = config.mission
        data["mission"] = {
            "waypoints_m": [list(w) for w in mission.waypoints_m],
            "guidance": dataclasses.asdict(mission.guidance),
            "leader_timeout_s": mission.leader_timeout_s,
            "initial_leader": mission.initial_leader,
        }
    return data


def loop_config_from_dict(data: dict[str, Any]) -> LoopConfig:
    data = dict(data)
    data["obs_spec"] = ObservationSpec.from_metadata(data["obs_spec"])
    data["action_spec"] = ActionSpec.from_metadata(data["action_spec"])
    data["geofence_m"] = tuple(float(v) for v in data["geofence_m"])
    mission = data.get("mission")
    if mission is not None:
        data["mission"] = MissionConfig(
            waypoints_m=tuple(tuple(float(v) for v in w) for w in mission["waypoints_m"]),  # type: ignore[misc]
            guidance=GuidanceConfig(**mission["guidance"]),
            leader_timeout_s=float(mission["leader_timeout_s"]),
            initial_leader=int(mission["initial_leader"]),
        )
    return LoopConfig(**data)


def safety_config_to_dict(config: SafetyConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def safety_config_from_dict(data: dict[str, Any]) -> SafetyConfig:
    return SafetyConfig(**{**data, "geofence": Geofence(**data["geofence"])})


@dataclass(frozen=True)
class OnboardConfig:
    """What one drone's process is told (the JSON file `flightstack onboard --config` reads)."""

    loop: LoopConfig
    """The onboard loop's configuration; its takeoff_altitude_m is ignored (this process takes off itself)."""
    safety: SafetyConfig
    address: str
    """MAVSDK connection URL of this drone's vehicle, e.g. udpin://0.0.0.0:14540."""
    swarm: str
    """Swarm name in the Zenoh keys."""
    listen: tuple[str, ...]
    """Zenoh endpoints of this drone's peer session (the swarm mesh)."""
    connect: tuple[str, ...]
    """Peers' endpoints this drone's peer session connects to."""
    control: str
    """The ground station's Zenoh endpoint (readiness, go, stop, progress)."""
    policy: str
    """'baseline' (flightstack.baseline flocking) or a path to an exported .onnx policy."""
    zones: ZoneRadii
    """The swarm's zone radii (the baseline's spacing)."""
    takeoff_altitude_m: float
    duration_s: float
    """Mission length from the go time; the loop stops by itself after it."""
    log_path: str
    summary_path: str
    profile: str = "cf21"
    """Vehicle profile (name or YAML path): the estimators' noise."""
    fail_at_s: float | None = None
    """Mission time at which this drone cuts its motors (a scripted motor failure); None: it does not."""
    lease_ms: int = 500
    header: dict[str, Any] = field(default_factory=dict)
    """Extra fields for the flight log's header (scenario, seed, ...)."""
    realtime_priority: int | None = None
    """SCHED_FIFO priority of the control loop's thread while it flies (`flightstack.loop.realtime`; needs
    CAP_SYS_NICE or an rtprio limit, else the loop flies at normal priority and the summary says so);
    None: normal priority."""
    mavlink_key: str | None = None
    """The vehicle's MAVLink 2 signing key (drone_<k>/mavlink.key of `flightstack keys init`): MAVSDK then
    talks to the vehicle through a signing relay (`flightstack.signing`), which listens where `address`
    says; None: unsigned MAVLink."""
    credentials: str | None = None
    """This drone's credentials folder (`flightstack keys init` makes drone_<k>/): the mesh and the control
    session are then mutual TLS with access control (`flightstack.peer.zenoh_config`), their endpoints
    tls/...; None: plain TCP, for loopback and tests."""
    clock_offset_s: float = 0.0
    """Test aid: this process's clock reads this much ahead of CLOCK_MONOTONIC (`WallClock(offset_s=...)`),
    so that drones on one machine fly as if each had a computer of its own. 0 on a real drone."""
    clock_drift_ppm: float = 0.0
    """Test aid: this process's clock runs this many parts per million fast (negative: slow), within
    +-1000. 0 on a real drone."""
    await_launch: bool = False
    """A fleet's drone (`flightstack fleet fly`): once connected to its vehicle and its clock measured, it
    waits in `standby` for the ground station's launch, which says whether it flies, who leads first and when
    it takes off (a staged take-off); it arms only then. False: it takes off as soon as it is connected."""
    launch_timeout_s: float = 600.0
    """How long a drone in standby waits for the launch before it gives up (exit 1, never armed)."""
    ground_lost_action: str = "land"
    """What the drone does when the ground station is gone in flight (its parent process gone, for a drone
    started by it; no clock reply for `ground_lost_timeout_s`, for any drone): `land`, `hold` (hover where
    it is until the episode ends, then land) or `finish` (fly the mission to its end, then land)."""
    ground_lost_timeout_s: float = 5.0
    """How long without any answer from the ground station before it counts as gone."""
    zenoh_mode: str = "peer"
    """"peer": the mesh is peer to peer (`listen`, `connect`); "client": both sessions are Zenoh clients of
    the router in `connect` (the ground station's, for a fleet beyond a peer mesh); `listen` is then empty."""

    def __post_init__(self) -> None:
        check_realtime_priority(self.realtime_priority)
        if self.zenoh_mode not in ("peer", "client"):
            raise ValueError(f"zenoh_mode: must be 'peer' or 'client', got {self.zenoh_mode!r}")
        if self.ground_lost_action not in GROUND_LOST_ACTIONS:
            raise ValueError(
                f"ground_lost_action: must be one of {GROUND_LOST_ACTIONS}, got {self.ground_lost_action!r}"
            )
        for name in ("launch_timeout_s", "ground_lost_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
                raise ValueError(f"{name}: must be a positive number of seconds, got {value!r}")
        if not math.isfinite(self.clock_offset_s) or abs(self.clock_offset_s) > 1e6:
            raise ValueError(f"clock_offset_s: must be finite and within +-1e6 s, got {self.clock_offset_s!r}")
        if not math.isfinite(self.clock_drift_ppm) or abs(self.clock_drift_ppm) > 1000.0:
            raise ValueError(f"clock_drift_ppm: must lie in [-1000, 1000], got {self.clock_drift_ppm!r}")

    def to_dict(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["loop"] = loop_config_to_dict(self.loop)
        data["safety"] = safety_config_to_dict(self.safety)
        data["zones"] = dataclasses.asdict(self.zones)
        data["listen"], data["connect"] = list(self.listen), list(self.connect)
        return {"format": CONFIG_FORMAT, **data}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OnboardConfig:
        data = dict(data)
        if data.pop("format", None) != CONFIG_FORMAT:
            raise ValueError(f"not an onboard config (format must be {CONFIG_FORMAT!r})")
        data["loop"] = loop_config_from_dict(data["loop"])
        data["safety"] = safety_config_from_dict(data["safety"])
        data["zones"] = ZoneRadii(**data["zones"])
        data["listen"], data["connect"] = tuple(data["listen"]), tuple(data["connect"])
        return cls(**data)

    def write(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def read(cls, path: str | Path) -> OnboardConfig:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: unusable onboard config: {exc}") from exc


def make_policy(config: OnboardConfig) -> Policy:
    from .policy_runtime import load_policy

    loop = config.loop
    return load_policy(config.policy, loop.obs_spec, loop.action_spec, config.zones, argument="onboard config policy")


class _LinkHeldOpen:
    """The vehicle link as the loop sees it: the loop closes its link when it ends, but this process still
    has to land the vehicle, so `close` here does nothing and the process closes the real link itself."""

    def __init__(self, link) -> None:
        self._link = link
        self.drone_id = link.drone_id

    def __getattr__(self, name: str):
        return getattr(self._link, name)

    async def close(self) -> None:
        return None


class ControlLink:
    """This drone's Zenoh session to the ground station: progress and readiness out, go and stop in, and the
    clock exchange that measures this drone's clock against the ground station's (`sync`, a
    `flightstack.timesync.ClockSync`; one exchange per `exchange()`).

    The callbacks decode strictly and never raise. The first valid go fixes the start on the swarm's
    timebase (`start_s`; the ground station repeats the go until every drone flies); a refused one is
    counted and dropped, and so is a go heard before this drone's clock is measured, or one whose start
    lies more than `MAX_START_IN_S` ahead. A message on the stop key stops this drone even when it cannot be
    read (the refusal is counted too): a stop lost to a parse error would leave the drone flying, a landing
    is the safe side.
    """

    def __init__(
        self,
        swarm: str,
        drone_id: int,
        endpoint: str,
        lease_ms: int = 500,
        clock: Callable[[], float] = time.monotonic,
        credentials: str | None = None,
        sync: ClockSync | None = None,
        mode: str = "peer",
        swarm_size: int | None = None,
    ) -> None:
        """endpoint: the ground station's control endpoint (`OnboardConfig.control`); clock: the drone's own
        clock, which the clock exchange measures into `sync` (a new ClockSync by default); credentials: as
        `OnboardConfig.credentials`."""
        import zenoh

        self.swarm, self.drone_id = swarm, drone_id
        self.swarm_size = swarm_size
        """A launch naming a drone outside 0 .. swarm_size - 1 is refused (None: not checked)."""
        self._clock = clock
        self.go = threading.Event()
        self.stop = threading.Event()
        self.start_s = math.nan
        """The common start on the swarm's timebase (`Go.start_at_s`); NaN before the go."""
        self.launch = threading.Event()
        self.launch_order: Launch | None = None
        """The first accepted launch (`flightstack.control.Launch`); None before it."""
        self.last_reply_s = math.nan
        """When the ground station last answered a clock exchange, on this drone's clock."""
        self.stop_reason = ""
        self.emergency = False
        """The stop asked for the swarm's emergency stop (`flightstack.control.Stop.emergency`)."""
        self.drops = DropCounts()
        """Refused go, stop and time messages, by reason."""
        self.sync = ClockSync() if sync is None else sync
        self._rounds: dict[int, tuple[float, list[tuple[float, TimeReply]]]] = {}
        self._rounds_lock = threading.Lock()
        self._nonces = itertools.count(secrets.randbits(62))
        self._session = zenoh.open(zenoh_config((), (endpoint,), mode=mode, lease_ms=lease_ms, credentials=credentials))
        self._declared = [
            self._session.declare_subscriber(launch_key(self.swarm), self._on_launch),
            self._session.declare_subscriber(go_key(self.swarm), self._on_go),
            self._session.declare_subscriber(stop_key(self.swarm), self._on_stop),
        ]
        self._progress = self._session.declare_publisher(progress_key(self.swarm, self.drone_id))
        self._presence = self._session.liveliness().declare_token(presence_key(self.swarm, self.drone_id))

    def exchange(self) -> None:
        """Send one clock exchange (`flightstack.timesync`); its replies are fitted when the query ends."""
        import zenoh

        nonce = next(self._nonces)
        payload = encode(TimeRequest(nonce))
        with self._rounds_lock:
            self._rounds[nonce] = (self._clock(), [])
        self._session.get(
            time_key(self.swarm),
            zenoh.handlers.Callback(self._on_time_reply, lambda: self._end_round(nonce)),
            payload=payload,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=MAX_ROUND_TRIP_S * 4,
        )

    def _on_time_reply(self, reply) -> None:
        arrived_s = self._clock()
        try:
            answer = decode(reply.ok.payload.to_bytes(), TimeReply)
        except Exception as exc:  # an error reply or garbage: counted, never raised
            self.drops.count(exc)
            return
        with self._rounds_lock:
            round_ = self._rounds.get(answer.nonce)
            if round_ is not None:
                round_[1].append((arrived_s, answer))
        if round_ is None:
            self.sync.refuse("unknown_nonce")
        else:
            self.last_reply_s = arrived_s

    def _end_round(self, nonce: int) -> None:
        """The query is over: fit its fastest reply, unless two replies of it disagree (a second replier)."""
        with self._rounds_lock:
            sent_s, replies = self._rounds.pop(nonce, (math.nan, []))
        samples = [TimeSample(sent_s, r.received_s, r.sent_s, arrived_s) for arrived_s, r in replies]
        if not samples:
            return
        low = max(s.t3 - s.t4 for s in samples)
        high = min(s.t2 - s.t1 for s in samples)
        if len(samples) > 1 and low > high:
            self.sync.refuse("conflict")
            return
        self.sync.add(min(samples, key=lambda s: s.round_trip_s))

    def _on_launch(self, sample) -> None:
        try:
            launch = decode(sample.payload.to_bytes(), Launch)
            if self.swarm_size is not None and launch.members[-1] >= self.swarm_size:
                raise ControlMessageError(
                    ControlDropReason.BAD_FIELD,
                    f"a launch of drone {launch.members[-1]} in a swarm of {self.swarm_size}",
                )
            self._check_time("take-off", launch.takeoff_s(launch.members[-1]))
        except Exception as exc:  # a Zenoh callback never raises: the refusal is counted
            self.drops.count(exc)
            return
        if not self.launch.is_set():
            self.launch_order = launch
            self.launch.set()

    def _check_time(self, what: str, at_s: float) -> None:
        """A time on the timebase the ground station gave: refused before this drone's clock is measured, or
        when it lies more than MAX_START_IN_S ahead."""
        if not self.sync.locked:
            raise ControlMessageError(ControlDropReason.BAD_FIELD, f"a {what} before this drone's clock is measured")
        ahead_s = at_s - self.sync.to_reference(self._clock())
        if ahead_s > MAX_START_IN_S:
            raise ControlMessageError(ControlDropReason.BAD_FIELD, f"a {what} {ahead_s:.1f} s ahead")

    def ground_silent_s(self, now_s: float) -> float:
        """Seconds since the ground station last answered a clock exchange (inf: never)."""
        return math.inf if math.isnan(self.last_reply_s) else now_s - self.last_reply_s

    def _on_go(self, sample) -> None:
        try:
            go = decode(sample.payload.to_bytes(), Go)
            self._check_time("go", go.start_at_s)
        except Exception as exc:  # a Zenoh callback never raises: the refusal is counted
            self.drops.count(exc)
            return
        if not self.go.is_set():
            self.start_s = go.start_at_s
            self.go.set()

    def _on_stop(self, sample) -> None:
        try:
            stop = decode(sample.payload.to_bytes(), Stop)
            self.stop_reason, self.emergency = stop.reason or "stop", stop.emergency
        except Exception as exc:  # unreadable, and still a stop (class docstring)
            self.drops.count(exc)
            reason = exc.reason if isinstance(exc, ControlMessageError) else "internal"
            self.stop_reason = f"stop (unreadable message: {reason})"
        self.stop.set()

    def publish_progress(self, progress: Progress) -> None:
        self._progress.put(encode(progress))

    def announce_ready(self) -> None:
        self._session.put(ready_key(self.swarm, self.drone_id), encode(Ready(drone_id=self.drone_id)))

    def close(self) -> None:
        entities: list[Any] = [*self._declared, self._progress, self._presence]
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()


class Onboard:
    """One drone's flight (module docstring), composed of its vehicle link, peer link, control link and loop."""

    def __init__(self, config: OnboardConfig, policy: Policy | None = None) -> None:
        """`policy`: the one `config.policy` names, already loaded (`make_policy`); None loads it here."""
        from .mavsdk_link import MavsdkLink

        self.config = config
        self.drone_id = config.loop.drone_id
        self.clock = WallClock(config.clock_offset_s, config.clock_drift_ppm)
        self.sync = ClockSync()
        """This drone's clock against the swarm's timebase, measured by the control link's exchanges."""
        self._parent_pid = os.getppid()
        self._phase = "starting"
        self.error = ""
        self.killed_at_s: float | None = None
        self.airborne_at_s: float | None = None
        self.landed = False
        self.landed_by = ""
        """Set when PX4 landed the vehicle on someone else's word (the operator, a failsafe), not this drone."""
        self.scheduling = "not flown"
        """What the control loop's thread ran at (`flightstack.loop.realtime`)."""
        self.usage: dict[str, Any] = {}
        """This process's CPU share and threads while the loop flew (`flightstack.usage.UsageMeter`)."""
        profile = load_profile(config.profile)
        self.vehicle = MavsdkLink(self.drone_id, config.address, clock=self.clock)
        self.peers = PeerLink(
            config.swarm,
            self.drone_id,
            zenoh_config(
                config.listen,
                config.connect,
                mode=config.zenoh_mode,
                lease_ms=config.lease_ms,
                credentials=config.credentials,
            ),
            clock=self.clock.now,
        )
        self.control: ControlLink | None = None
        self.relay: asyncio.subprocess.Process | None = None
        self.relay_stats: dict[str, Any] | None = None
        """The signing relay's counters (`flightstack.signing.RelayStats`) when it ran."""
        self.relay_stats_path = Path(config.summary_path).with_suffix(".relay.json")
        loop_config = dataclasses.replace(config.loop, takeoff_altitude_m=None)
        header = {
            **config.header,
            "drone_id": self.drone_id,
            "policy": config.policy,
            "obs_spec": loop_config.obs_spec.spec_id,
            "action_spec": loop_config.action_spec.spec_id,
            "rate_hz": loop_config.rate_hz,
            "swarm_size": loop_config.swarm_size,
            "clock": "CLOCK_MONOTONIC",
            "timebase": "swarm_t_s: the ground station's clock, through this drone's measured offset and drift",
        }
        self.log = FlightLog(config.log_path, header)
        self.loop = DroneLoop(
            loop_config,
            vehicle=_LinkHeldOpen(self.vehicle),
            peers=self.peers,
            policy=make_policy(config) if policy is None else policy,
            safety=SafetyMonitor(config.safety),
            clock=self.clock,
            estimator=OwnStateEstimator(OwnStateConfig.from_profile(profile)),
            tracks=NeighbourTracks(NeighbourConfig.from_profile(profile)),
            log=self.log,
            timebase=self.sync,
        )

    @property
    def phase(self) -> str:
        """Where the flight stands (PHASES); each change goes out to the ground station at once."""
        return self._phase

    @phase.setter
    def phase(self, value: str) -> None:
        if value not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {value!r}")
        self._phase = value
        self._publish_progress()

    def progress(self) -> Progress:
        loop = self.loop
        waypoints = loop.config.mission.waypoints_m if loop.config.mission is not None else ()
        return Progress(
            drone_id=self.drone_id,
            phase=self.phase,
            t_s=self.clock.now(),
            airborne=self.phase in ("ready", "flying", "landing") and self.killed_at_s is None,
            leader=loop.leader_id,
            waypoints_reached=loop.waypoints_reached,
            waypoints_total=len(waypoints),
            mission_finished=loop.mission_finished,
            safety=loop.safety.state.value,
            refused=sum(self.refused().values()),
            clock_bound_ms=self._clock_bound_ms(),
            peers=tuple(sorted(self.peers.alive_peers() - {self.drone_id}))[:PROGRESS_PEERS_MAX],
        )

    def _clock_bound_ms(self) -> float:
        bound_ms = self.sync.bound_s(self.clock.now()) * 1e3 if self.sync.locked else -1.0
        return bound_ms if math.isfinite(bound_ms) else -1.0

    def refused(self) -> dict[str, int]:
        """Messages refused so far by reason: the peer link's ("peer.<reason>") and the control link's
        ("control.<reason>")."""
        counts = {f"peer.{reason}": n for reason, n in self.peers.drops().items()}
        if self.control is not None:
            counts |= {f"control.{reason}": n for reason, n in self.control.drops.counts().items()}
        counts |= {f"time.{reason}": n for reason, n in self.sync.refused().items()}
        return counts

    def timebase(self) -> dict[str, Any]:
        """This drone's clock against the swarm's timebase: the estimate, its bound now, the exchanges."""
        estimate = self.sync.estimate
        if estimate is None:
            return {"measured": False, "accepted": 0, "refused": self.sync.refused()}
        return {
            "measured": True,
            "locked": self.sync.locked,
            **estimate.to_dict(),
            "bound_now_ms": self.sync.bound_s(self.clock.now()) * 1e3,
            "accepted": self.sync.accepted,
            "refused": self.sync.refused(),
        }

    def timebase_line(self) -> str:
        """The measured clock, for a log line."""
        estimate = self.sync.estimate
        if estimate is None:
            return "clock: not measured against the ground station"
        return (
            f"clock: {estimate.offset_s:+.6f} s, {estimate.drift * 1e6:+.1f} ppm against the ground station, "
            f"within {self.sync.bound_s(self.clock.now()) * 1e3:.3f} ms ({self.sync.accepted} exchanges, "
            f"fastest round trip {estimate.round_trip_s * 1e3:.3f} ms)"
        )

    def summary(self) -> dict[str, Any]:
        return {
            **self.progress().to_dict(),
            "error": self.error,
            "killed_at_s": self.killed_at_s,
            "killed_at_swarm_s": None if self.killed_at_s is None else self.sync.to_reference(self.killed_at_s),
            "airborne_at_s": self.airborne_at_s,
            "start_s": None if self.control is None or not self.control.go.is_set() else self.control.start_s,
            "timebase": self.timebase(),
            "landed": self.landed,
            "landed_by": self.landed_by,
            "scheduling": self.scheduling,
            "process": self.usage,
            "stats": self.loop.stats.summary(),
            "control_drops": {} if self.control is None else self.control.drops.counts(),
            "peer_drops": self.peers.drops(),
            "peer_drop_details": self.peers.drop_details(),
            "refused_by_reason": self.refused(),
            "security": security_line(self.config.credentials),
            "mavlink_signing": self.relay_stats,
        }

    async def fly(self) -> int:
        """The whole flight (module docstring); returns the exit code."""
        reporter = syncing = None
        try:
            print(f"flightstack onboard: drone {self.drone_id}: {security_line(self.config.credentials)}", flush=True)
            self.control = ControlLink(
                self.config.swarm,
                self.drone_id,
                self.config.control,
                self.config.lease_ms,
                clock=self.clock.now,
                credentials=self.config.credentials,
                sync=self.sync,
                mode=self.config.zenoh_mode,
                swarm_size=self.config.loop.swarm_size,
            )
            reporter = asyncio.create_task(self._report_progress())
            syncing = asyncio.create_task(self._synchronise())
            self.peers.start()
            self.phase = "connecting"
            if self.config.mavlink_key is not None:
                await self._start_relay()
            await self.vehicle.connect(timeout_s=CONNECT_TIMEOUT_S)
            if self.config.await_launch:  # a fleet's drone may start long before its ground station
                await self._wait_for_clock(self.config.launch_timeout_s)
                self.phase = "standby"
                launch = await self._wait_for_launch()
                if launch is None or self.drone_id not in launch.members:
                    self.phase = "stood_down"
                    return 0
                self.loop.set_roster(launch.members, launch.leader)
                await self._wait_for_slot(launch)
            await self.vehicle.arm()
            self.phase = "taking_off"
            await self.vehicle.takeoff(self.config.takeoff_altitude_m, timeout_s=TAKEOFF_TIMEOUT_S)
            self.airborne_at_s = self.clock.now()
            await self._wait_for_mesh()
            if not self.config.await_launch:
                await self._wait_for_clock()
            settle_heap()  # start-up is over: nothing of it is walked by the collector in flight
            self.phase = "ready"
            start_s = await self._wait_for_go()
            self.phase = "flying"
            await self._run_loop(start_s)
            if self.killed_at_s is not None:
                self.phase = "failed"
                return 0
            self.phase = "landing"
            await self.vehicle.land(timeout_s=PX4_LANDING_TIMEOUT_S if self.landed_by else LAND_TIMEOUT_S)
            self.landed = True
            self.phase = "landed"
            return 0
        except (VehicleError, TimeoutError) as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            self.phase = "error"
            await self._land_after_error()
            return 1
        finally:
            for task in (reporter, syncing):
                if task is not None:
                    task.cancel()
                    await asyncio.gather(task, return_exceptions=True)
            self._publish_progress()
            self.log.close()
            self.peers.close()
            await self.vehicle.close()
            await self._stop_relay()  # after the link: its last messages still go out signed
            if self.control is not None:
                self.control.close()

    async def _run_loop(self, start_s: float) -> None:
        helpers = [asyncio.create_task(self._stop_when_told())]
        failure = None
        if self.config.fail_at_s is not None:
            failure = asyncio.create_task(self._fail_at(start_s + self.config.fail_at_s))
        try:
            meter = UsageMeter().start()
            with realtime(self.config.realtime_priority) as self.scheduling:
                self.log.write({"event": "scheduling", "t_s": self.clock.now(), "scheduling": self.scheduling})
                try:
                    await self.loop.run(start_s=start_s, duration_s=self.config.duration_s)
                finally:
                    self.usage = meter.result()
                    self.log.write({"event": "timebase", "t_s": self.clock.now(), **self.timebase()})
        finally:
            if failure is not None and self.killed_at_s is not None:
                # The kill began: let it see the disarm through (bounded by the link's own timeout), so the
                # link is not left believing it still flies offboard.
                await asyncio.gather(failure, return_exceptions=True)
            elif failure is not None:
                helpers.append(failure)
            for helper in helpers:
                helper.cancel()
            await asyncio.gather(*helpers, return_exceptions=True)
        reason = self.loop.stats.stop_reason
        if reason.startswith("vehicle landing"):
            self.landed_by = reason  # an operator's land or e-stop, or PX4's failsafe: seen to the ground below
        elif reason.startswith("vehicle") and self.killed_at_s is None:
            raise VehicleError(f"the loop ended: {reason}")

    async def _fail_at(self, t_s: float) -> None:
        """The scripted motor failure at t_s on the timebase: cut the motors (the loop then sees the vehicle
        disarmed and ends)."""
        await self.clock.sleep_until(self.sync.to_local(t_s))
        self.killed_at_s = self.clock.now()
        self.log.write({"event": "motor_failure", "t_s": self.killed_at_s, "scripted": True})
        await self.vehicle.kill()

    async def _stop_when_told(self) -> None:
        assert self.control is not None
        settled_at: float | None = None
        lost = ""
        while not self.control.stop.is_set():
            now = self.clock.now()
            if not lost:
                lost = self._ground_lost(now)
                if lost:
                    self._on_ground_lost(lost)
                    if self.config.ground_lost_action == "land":
                        return
            if lost and self.config.ground_lost_action == "finish" and self.loop.mission_finished:
                settled_at = now if settled_at is None else settled_at
                if now - settled_at >= FINISH_SETTLE_S:
                    self.loop.stop(f"mission finished without the ground station ({lost})")
                    return
            await asyncio.sleep(0.05)
        if self.control.emergency:
            # Relayed on the mesh: every drone's safety monitor lands it, whatever its control link does.
            with contextlib.suppress(Exception):
                self.peers.send_estop(f"ground station: {self.control.stop_reason}")
        self.loop.stop(f"ground station: {self.control.stop_reason}")

    def _orphaned(self) -> bool:
        """The starting process (the ground station) died without a stop."""
        return os.getppid() != self._parent_pid

    def _ground_lost(self, now_s: float) -> str:
        """Why the ground station counts as gone ("" while it is not): the process that started this one
        ended, or no clock exchange has been answered for `ground_lost_timeout_s`."""
        if self._orphaned():
            return "the process that started this one is gone"
        assert self.control is not None
        silent_s = self.control.ground_silent_s(now_s)
        if silent_s > self.config.ground_lost_timeout_s:
            return f"no answer from the ground station for {silent_s:.1f} s"
        return ""

    def _on_ground_lost(self, why: str) -> None:
        """Act as the config says: land now, hold where the drone is, or finish the mission first."""
        action = self.config.ground_lost_action
        self.log.write({"event": "ground_station_lost", "t_s": self.clock.now(), "why": why, "action": action})
        print(f"flightstack onboard: drone {self.drone_id}: ground station lost ({why}): {action}", flush=True)
        if action == "land":
            self.loop.stop(f"ground station lost: {why}")
        elif action == "hold":
            self.loop.hold(f"ground station lost: {why}")

    async def _wait_for_mesh(self) -> None:
        others = set(self.loop.members) - {self.drone_id}
        deadline = self.clock.now() + MESH_TIMEOUT_S
        while not self.peers.alive_peers() >= others:
            if self.clock.now() > deadline:
                missing = sorted(others - self.peers.alive_peers())
                raise TimeoutError(f"peers {missing} not alive within {MESH_TIMEOUT_S:g} s")
            await asyncio.sleep(0.05)

    async def _synchronise(self) -> None:
        """Clock exchanges with the ground station: every SYNC_FAST_PERIOD_S until the estimate locks, then
        every SYNC_PERIOD_S for the rest of the flight (the drift fit follows the clock)."""
        assert self.control is not None
        while True:
            with contextlib.suppress(Exception):  # the ground station is not needed to fly on a locked estimate
                self.control.exchange()
            await asyncio.sleep(SYNC_PERIOD_S if self.sync.locked else SYNC_FAST_PERIOD_S)

    async def _wait_for_clock(self, timeout_s: float = SYNC_TIMEOUT_S) -> None:
        """Until this drone's clock is measured against the timebase within SYNC_MAX_BOUND_S; then say so."""
        deadline = self.clock.now() + timeout_s
        while not (self.sync.locked and self.sync.bound_s(self.clock.now()) <= SYNC_MAX_BOUND_S):
            if self.clock.now() > deadline:
                raise TimeoutError(f"clock not measured within {SYNC_MAX_BOUND_S * 1e3:g} ms in "
                                   f"{timeout_s:g} s ({self.timebase_line()})")  # fmt: skip
            await asyncio.sleep(0.05)
        print(f"flightstack onboard: drone {self.drone_id}: {self.timebase_line()}", flush=True)
        self.log.write({"event": "timebase", "t_s": self.clock.now(), **self.timebase()})

    async def _wait_for_launch(self) -> Launch | None:
        """The ground station's launch; None when it stood this drone down with a stop instead."""
        assert self.control is not None
        deadline = self.clock.now() + self.config.launch_timeout_s
        while not self.control.launch.is_set():
            if self.control.stop.is_set():
                return None
            if self._orphaned():
                raise TimeoutError("the process that started this one is gone, no launch will come")
            if self.clock.now() > deadline:
                raise TimeoutError(f"no launch from the ground station within {self.config.launch_timeout_s:g} s")
            await asyncio.sleep(0.05)
        launch = self.control.launch_order
        assert launch is not None
        self.log.write({"event": "launch", "t_s": self.clock.now(), "members": list(launch.members),
                        "leader": launch.leader, "takeoff_s": launch.takeoff_s(self.drone_id)
                        if self.drone_id in launch.members else None})  # fmt: skip
        return launch

    async def _wait_for_slot(self, launch: Launch) -> None:
        """Until this drone's take-off time in the staged take-off (a stop meanwhile: TimeoutError)."""
        assert self.control is not None
        at_s = self.sync.to_local(launch.takeoff_s(self.drone_id))
        while self.clock.now() < at_s:
            if self.control.stop.is_set():
                raise TimeoutError(f"stopped before take-off: {self.control.stop_reason}")
            await asyncio.sleep(min(0.05, max(at_s - self.clock.now(), 0.0)))

    async def _wait_for_go(self) -> float:
        assert self.control is not None
        deadline = self.clock.now() + GO_TIMEOUT_S
        while not self.control.go.is_set():
            if self.control.stop.is_set():
                raise TimeoutError(f"stopped before the go: {self.control.stop_reason}")
            if self._orphaned():
                raise TimeoutError("the process that started this one is gone, no go will come")
            if self.clock.now() > deadline:
                raise TimeoutError(f"no go from the ground station within {GO_TIMEOUT_S:g} s")
            self.control.announce_ready()
            await asyncio.sleep(0.2)
        return self.control.start_s

    async def _land_after_error(self) -> None:
        """A flight that went wrong in the air still ends on the ground, if the vehicle lets it."""
        if self.killed_at_s is not None:
            return
        if not self.vehicle.telemetry().armed:
            return  # down already: crashed or disarmed, nothing left to land
        try:
            await self.vehicle.land(timeout_s=LAND_TIMEOUT_S)
            self.landed = True
        except VehicleError as exc:
            self.error += f"; landing failed: {exc}"

    async def _start_relay(self) -> None:
        """MAVSDK through the signing relay (`OnboardConfig.mavlink_key`), a process of its own
        (`python -m flightstack.signing`): its hashing never takes this loop's thread."""
        assert self.config.mavlink_key is not None
        match = re.fullmatch(r"udpin://([^:/]+):(\d+)", self.config.address)
        if match is None:
            raise VehicleError(f"signing needs a udpin://HOST:PORT vehicle address, got {self.config.address!r}")
        try:
            read_key(self.config.mavlink_key)
        except (OSError, ValueError) as exc:
            raise VehicleError(f"MAVLink signing key: {exc}") from exc
        port = free_ports(1, "udp")[0]
        command = [sys.executable, "-m", "flightstack.signing", "--key", self.config.mavlink_key,
                   "--listen", f"{match.group(1)}:{match.group(2)}", "--client-port", str(port),
                   "--stats", str(self.relay_stats_path)]  # fmt: skip
        self.relay = await asyncio.create_subprocess_exec(*command, stdout=asyncio.subprocess.PIPE)
        assert self.relay.stdout is not None
        try:
            line = await asyncio.wait_for(self.relay.stdout.readline(), RELAY_START_TIMEOUT_S)
        except TimeoutError:
            line = b""
        if line.strip() != b"ready":
            raise VehicleError(f"the signing relay did not start (exit code {self.relay.returncode}, said {line!r})")
        self.vehicle.address = f"udpin://127.0.0.1:{port}"
        print(f"flightstack onboard: drone {self.drone_id}: MAVLink 2 signing relay (pid {self.relay.pid}) on "
              f"{self.config.address} for MAVSDK at {self.vehicle.address}", flush=True)  # fmt: skip

    async def _stop_relay(self) -> None:
        """End the relay process and keep its counters for the summary."""
        if self.relay is None:
            return
        if self.relay.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.relay.terminate()
            try:
                await asyncio.wait_for(self.relay.wait(), RELAY_START_TIMEOUT_S)
            except TimeoutError:
                self.relay.kill()
                await self.relay.wait()
        with contextlib.suppress(OSError, ValueError):
            self.relay_stats = json.loads(self.relay_stats_path.read_text())

    async def _report_progress(self) -> None:
        before: dict[str, int] = {}
        while True:
            self._publish_progress()
            before = self._note_refusals(before)
            await asyncio.sleep(PROGRESS_PERIOD_S)

    def _note_refusals(self, before: dict[str, int]) -> dict[str, int]:
        """Log the refusal counts when they changed since `before`, warn on a burst; returns the counts."""
        counts = self.refused()
        if counts != before:
            new = sum(counts.values()) - sum(before.values())
            self.log.write({"event": "refused", "t_s": self.clock.now(), "counts": counts, "new": new})
            if new >= DROP_BURST:
                grown = {k: n - before.get(k, 0) for k, n in counts.items() if n != before.get(k, 0)}
                details = self.peers.drop_details()
                last = "; ".join(f"{k}: {details[k[5:]]}" for k in grown if k.startswith("peer.") and k[5:] in details)
                print(
                    f"flightstack onboard: drone {self.drone_id} warning: {new} messages refused in "
                    f"{PROGRESS_PERIOD_S:g} s ({', '.join(f'{k} {n}' for k, n in grown.items())})"
                    + (f"; last: {last}" if last else ""),
                    file=sys.stderr,
                    flush=True,
                )
        return counts

    def _publish_progress(self) -> None:
        if self.control is not None:
            with contextlib.suppress(Exception):  # the ground station is not needed to fly
                self.control.publish_progress(self.progress())


async def run_onboard(config: OnboardConfig, policy: Policy | None = None) -> int:
    """Fly one drone; writes the summary JSON (config.summary_path) whatever happens. Returns the exit code."""
    onboard = Onboard(config, policy)
    code = 1
    try:
        code = await onboard.fly()
    except Exception:
        onboard.error = traceback.format_exc()
        onboard.phase = "error"
        raise
    finally:
        Path(config.summary_path).write_text(json.dumps({**onboard.summary(), "exit_code": code}, indent=2))
    return code


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="flightstack onboard", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="the drone's onboard config (JSON)")
    args = parser.parse_args(argv)
    return onboard_main(args.config)


def onboard_main(config_path: str) -> int:
    try:
        config = OnboardConfig.read(config_path)
        policy = make_policy(config)  # a policy it cannot fly is refused before anything connects
    except ValueError as exc:
        print(f"flightstack onboard: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # the ground station's terminate lands cleanly
    try:
        return asyncio.run(run_onboard(config, policy))
    except KeyboardInterrupt:
        return 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "Onboard",
    "OnboardConfig",
    "loop_config_from_dict",
    "loop_config_to_dict",
    "run_onboard",
]
