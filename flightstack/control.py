"""Mission control between the ground station and the drones: its messages, their wire codec and their key
expressions, defined here once for every sender and receiver (`flightstack.onboard` on a drone,
`flightstack.ground.station` at the ground station).

Ground to drone: `Launch` (who flies, who leads first and when each drone takes off: a fleet's staged
take-off, `flightstack fleet fly`), `Go` (the common start on the swarm's timebase and the mission's length)
and `Stop` (land now; `emergency` also asks the drone to relay the swarm's emergency stop to its peers).
Drone to ground: `Ready` (airborne, meshed, its clock measured, waiting for the go) and `Progress` (where its
flight stands, twice a second). The clock exchange (`TimeRequest` as a query's payload, `TimeReply` as its
reply) measures each drone's clock against the ground station's (`flightstack.timesync`).

Wire format: one JSON object in UTF-8, the schema version first, then the message's type and its fields,
e.g. `{"v":4,"type":"go","start_at_s":5012.8,"duration_s":34.0}`. Why JSON here when the peer state is packed
binary (`flightstack.peer`): these messages are few (a handful a second per drone), their fields grow with
the mission, and an operator reads them with any Zenoh tool. What the binary codec gets from its fixed size,
this one gets from strict decoding: a payload over `MAX_MESSAGE_BYTES`, text that is not JSON, NaN or
Infinity, a repeated name, a missing or unknown field, a field of the wrong type (a bool is no number) or
out of range, another schema version or another message type is refused with a `ControlMessageError` whose
`reason` names the fault. Receivers count refusals (`DropCounts`) and drop the message; they never raise in
a Zenoh callback. One exception, on the safe side: a drone treats a refused message on the stop key as a
stop all the same (`flightstack.onboard.ControlLink`). A new schema is a new `v`, never a silent
reinterpretation of a field (version 3 turned the go's delay into a time on the timebase and added the
clock exchange; version 4 added the fleet's launch, the standby and stood-down phases, and the clock bound
and the peers seen to the progress).

The swarm's emergency stop is not a message here: it lives on the peer mesh (`flightstack.peer.estop_key`,
`PeerLink.send_estop`), where every drone hears it without the ground station, and any sample on its key
latches, readable or not. `Stop.emergency` is how the ground station asks for it.

Keys, under the swarm's prefix beside the peer state: `swarm/v1/<swarm>/ready/<id>`, `.../progress/<id>`,
`.../launch`, `.../go`, `.../stop`, `.../time` (the ground station's queryable) and `.../present/<id>` (each
drone's liveliness token on its control session). A ready or progress
message names its drone twice, in the key and in the body; the two must agree (`decode(..., key=...)`), so a
drone cannot speak for another by mistake.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import operator
import threading
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, ClassVar, TypeVar

from .leadership import NO_LEADER
from .peer import KEY_PREFIX, MAX_DRONE_ID, _id_chunk, _swarm_chunk, drone_id_of_key
from .safety import SafetyState

CONTROL_VERSION = 4
"""The schema version every message carries as "v"."""
MAX_MESSAGE_BYTES = 1024
"""Larger payloads are refused before parsing; every valid message is well under it."""
MAX_START_IN_S = 60.0
"""A start further ahead than this is refused: a start that far off is a mistake (or a clock that is not the
timebase), not a mission."""
MAX_TEXT_CHARS = 160
"""The longest free text (a stop's reason); with JSON escapes it still fits MAX_MESSAGE_BYTES."""
PHASES = (
    "starting", "connecting", "standby", "taking_off", "ready", "flying", "landing", "landed", "failed", "error",
    "stood_down",
)  # fmt: skip
"""Where a drone's flight stands, in the order it passes them (the last four end it). `standby`: connected to
its vehicle, its clock measured, waiting for the ground station's launch (a fleet's drones only);
`stood_down`: the launch left it out, and it never armed."""
MAX_MEMBERS = 64
"""The most drones a launch names (64 ids of ten digits still fit MAX_MESSAGE_BYTES)."""
PROGRESS_PEERS_MAX = 48
"""The most peers a progress message lists (48 ids of ten digits beside its other fields still fit)."""
SAFETY_STATES = tuple(state.value for state in SafetyState)


class ControlDropReason(StrEnum):
    """Why a received control message was refused."""

    OVERSIZED = "oversized"
    NOT_JSON = "not_json"
    NOT_AN_OBJECT = "not_an_object"
    WRONG_VERSION = "wrong_version"
    WRONG_TYPE = "wrong_type"
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    BAD_FIELD = "bad_field"
    KEY_MISMATCH = "key_mismatch"
    INTERNAL = "internal"


class ControlMessageError(ValueError):
    """A control message (received, or being built) is not valid; `reason` is a ControlDropReason."""

    def __init__(self, reason: ControlDropReason, detail: str) -> None:
        self.reason = ControlDropReason(reason)
        self.detail = detail
        super().__init__(f"control message refused ({self.reason}): {detail}")


# -- field checks (shared by construction and decoding) -----------------------------------------------------
def _bad(message: object, name: str, expected: str, value: object) -> ControlMessageError:
    return ControlMessageError(
        ControlDropReason.BAD_FIELD, f"{type(message).__name__}.{name} must be {expected}, got {value!r}"
    )


def _check_int(message: object, name: str, low: int, high: int) -> None:
    """An integer (a numpy one is stored as int; a bool or a float is refused) in low..high."""
    value = getattr(message, name)
    try:
        number = None if isinstance(value, bool) else operator.index(value)
    except TypeError:
        number = None
    if number is None or not low <= number <= high:
        raise _bad(message, name, f"an integer in {low}..{high}", value)
    object.__setattr__(message, name, number)


def _check_float(message: object, name: str, low: float = -math.inf, low_open: bool = False) -> None:
    """A finite number (stored as float; a bool is refused) at or above low, or above it."""
    value = getattr(message, name)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _bad(message, name, "a number", value)
    try:
        value = float(value)
    except OverflowError:  # an integer beyond any float
        value = math.inf
    if not math.isfinite(value) or value < low or (low_open and value == low):
        bound = "" if low == -math.inf else f" {'>' if low_open else '>='} {low:g}"
        raise _bad(message, name, f"a finite number{bound}", value)
    object.__setattr__(message, name, value)


def _check_bool(message: object, name: str) -> None:
    value = getattr(message, name)
    if not isinstance(value, bool):
        raise _bad(message, name, "true or false", value)


def _check_text(message: object, name: str, choices: tuple[str, ...] | None = None) -> None:
    value = getattr(message, name)
    if choices is not None:
        if not isinstance(value, str) or value not in choices:
            raise _bad(message, name, f"one of {list(choices)}", value)
    elif not isinstance(value, str) or len(value) > MAX_TEXT_CHARS:
        raise _bad(message, name, f"text of at most {MAX_TEXT_CHARS} characters", value)


# -- the messages -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ready:
    """A drone is airborne and meshed and waits for the go (repeated until the go comes)."""

    TYPE: ClassVar[str] = "ready"
    drone_id: int

    def __post_init__(self) -> None:
        _check_int(self, "drone_id", 0, MAX_DRONE_ID)


@dataclass(frozen=True)
class Go:
    """The ground station's start: every drone's loop starts at start_at_s on the swarm's timebase (the
    ground station's clock, `flightstack.timesync`) and flies duration_s at most.

    Why a time on the timebase and not a delay: every drone reads the same number, so drones whose ticks
    lie on the timebase's grid (`LoopConfig.tick_grid`) all pick the same first tick, bit for bit, and a
    drone that hears only a late copy of the go still starts with the others; the start's error is the
    drone's measured clock bound, not the go's unmeasured latency. A drone refuses a start more than
    `MAX_START_IN_S` ahead of its own reading of the timebase (`flightstack.onboard.ControlLink`)."""

    TYPE: ClassVar[str] = "go"
    start_at_s: float
    """The common start on the swarm's timebase, >= 0."""
    duration_s: float

    def __post_init__(self) -> None:
        _check_float(self, "start_at_s", 0.0)
        _check_float(self, "duration_s", 0.0, low_open=True)


def _check_members(message: object, name: str, most: int = MAX_MEMBERS) -> None:
    value = getattr(message, name)
    if not isinstance(value, list | tuple) or not 1 <= len(value) <= most:
        raise _bad(message, name, f"a list of 1..{most} drone ids", value)
    ids = []
    for item in value:
        try:
            number = None if isinstance(item, bool) else operator.index(item)
        except TypeError:
            number = None
        if number is None or not 0 <= number <= MAX_DRONE_ID:
            raise _bad(message, name, f"drone ids in 0..{MAX_DRONE_ID}", value)
        ids.append(number)
    if ids != sorted(set(ids)):
        raise _bad(message, name, "ascending drone ids without repeats", value)
    object.__setattr__(message, name, tuple(ids))


@dataclass(frozen=True)
class Launch:
    """The ground station's take-off order for a fleet (`flightstack fleet fly`): the drones that fly (the
    others stand down without arming), the first leader among them, and the staged take-off on the swarm's
    timebase: the drone of rank r in `members` takes off at `takeoff_at_s + (r // stage_size) *
    stage_interval_s`. Repeated until every member takes off; a drone acts on the first it accepts."""

    TYPE: ClassVar[str] = "launch"
    members: tuple[int, ...]
    leader: int
    takeoff_at_s: float
    stage_size: int
    stage_interval_s: float

    def __post_init__(self) -> None:
        _check_members(self, "members")
        _check_int(self, "leader", 0, MAX_DRONE_ID)
        if self.leader not in self.members:
            raise _bad(self, "leader", f"one of the members {list(self.members)}", self.leader)
        _check_float(self, "takeoff_at_s", 0.0)
        _check_int(self, "stage_size", 1, MAX_MEMBERS)
        _check_float(self, "stage_interval_s", 0.0)

    def takeoff_s(self, drone_id: int) -> float:
        """When `drone_id` (a member) takes off, on the timebase."""
        return self.takeoff_at_s + (self.members.index(drone_id) // self.stage_size) * self.stage_interval_s


@dataclass(frozen=True)
class TimeRequest:
    """A drone's query for the timebase (`flightstack.timesync`): the nonce names the exchange."""

    TYPE: ClassVar[str] = "time_request"
    nonce: int

    def __post_init__(self) -> None:
        _check_int(self, "nonce", 0, 2**63 - 1)


@dataclass(frozen=True)
class TimeReply:
    """The ground station's answer to a `TimeRequest`: when it received the query and when it replied, on
    its clock (the swarm's timebase)."""

    TYPE: ClassVar[str] = "time_reply"
    nonce: int
    received_s: float
    sent_s: float

    def __post_init__(self) -> None:
        _check_int(self, "nonce", 0, 2**63 - 1)
        _check_float(self, "received_s")
        _check_float(self, "sent_s")
        if self.sent_s < self.received_s:
            raise _bad(self, "sent_s", f"at least received_s {self.received_s!r}", self.sent_s)


@dataclass(frozen=True)
class Stop:
    """The ground station's end of the mission: every loop stops and its drone lands."""

    TYPE: ClassVar[str] = "stop"
    reason: str
    emergency: bool = False
    """Also relay the swarm's emergency stop on the peer mesh, so that every drone's safety monitor lands it
    now, even one whose link to the ground station is down."""

    def __post_init__(self) -> None:
        _check_text(self, "reason")
        _check_bool(self, "emergency")


@dataclass(frozen=True)
class Progress:
    """Where one drone's flight stands: sent twice a second and at every change of phase."""

    TYPE: ClassVar[str] = "progress"
    drone_id: int
    phase: str
    """One of PHASES."""
    t_s: float
    """When this was sent, on the drone's clock."""
    airborne: bool
    leader: int
    """The leader this drone follows (itself when it leads), NO_LEADER (-1) when it knows none."""
    waypoints_reached: int
    waypoints_total: int
    mission_finished: bool
    safety: str
    """The safety monitor's state (SAFETY_STATES)."""
    refused: int = 0
    """Messages this drone has refused so far (peer states and control messages, every reason together)."""
    clock_bound_ms: float = -1.0
    """How well this drone's clock is known against the timebase now (ms); -1 before it is measured."""
    peers: tuple[int, ...] = ()
    """The drones whose liveliness this drone sees on the mesh, ascending (at most PROGRESS_PEERS_MAX)."""

    def __post_init__(self) -> None:
        _check_int(self, "drone_id", 0, MAX_DRONE_ID)
        _check_int(self, "refused", 0, 2**63 - 1)
        if self.clock_bound_ms != -1.0:
            _check_float(self, "clock_bound_ms", 0.0)
        else:
            object.__setattr__(self, "clock_bound_ms", -1.0)
        if self.peers or not isinstance(self.peers, list | tuple):
            _check_members(self, "peers", PROGRESS_PEERS_MAX)
        else:
            object.__setattr__(self, "peers", ())
        _check_text(self, "phase", PHASES)
        _check_float(self, "t_s")
        _check_bool(self, "airborne")
        _check_int(self, "leader", NO_LEADER, MAX_DRONE_ID)
        _check_int(self, "waypoints_total", 0, MAX_DRONE_ID)
        _check_int(self, "waypoints_reached", 0, self.waypoints_total)
        _check_bool(self, "mission_finished")
        _check_text(self, "safety", SAFETY_STATES)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


ControlMessage = Ready | Launch | Go | Stop | Progress | TimeRequest | TimeReply
M = TypeVar("M", Ready, Launch, Go, Stop, Progress, TimeRequest, TimeReply)


# -- the codec ----------------------------------------------------------------------------------------------
def encode(message: ControlMessage) -> bytes:
    """The message's wire form (module docstring); its fields were checked when it was built."""
    if not isinstance(message, Ready | Launch | Go | Stop | Progress | TimeRequest | TimeReply):
        raise TypeError(f"not a control message: {type(message).__name__}")
    body = {"v": CONTROL_VERSION, "type": message.TYPE, **dataclasses.asdict(message)}
    payload = json.dumps(body, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ControlMessageError(ControlDropReason.OVERSIZED, f"{len(payload)} bytes > {MAX_MESSAGE_BYTES}")
    return payload


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def _unique_names(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    names = [name for name, _ in pairs]
    if len(set(names)) != len(names):
        repeated = sorted({name for name in names if names.count(name) > 1})
        raise ValueError(f"names repeated: {repeated}")
    return dict(pairs)


def decode(payload: bytes | bytearray | memoryview, expected: type[M], key: str | None = None) -> M:
    """The message of type `expected` in payload, or ControlMessageError naming what is wrong. With `key` (the
    key it arrived on), a message that names a drone must name the key's drone."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ControlMessageError(ControlDropReason.OVERSIZED, f"{len(payload)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        data = json.loads(bytes(payload).decode("utf-8"), parse_constant=_refuse_constant,
                          object_pairs_hook=_unique_names)  # fmt: skip
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ControlMessageError(ControlDropReason.NOT_JSON, f"{exc}; starts {bytes(payload[:32])!r}") from None
    if not isinstance(data, dict):
        raise ControlMessageError(ControlDropReason.NOT_AN_OBJECT, f"a JSON {type(data).__name__}, not an object")
    version = data.pop("v", None)
    if type(version) is not int or version != CONTROL_VERSION:
        raise ControlMessageError(
            ControlDropReason.WRONG_VERSION, f"schema version {version!r}, this receiver reads {CONTROL_VERSION}"
        )
    kind = data.pop("type", None)
    if kind != expected.TYPE:
        raise ControlMessageError(ControlDropReason.WRONG_TYPE, f"type {kind!r} where {expected.TYPE!r} belongs")
    names = [f.name for f in dataclasses.fields(expected)]
    if missing := [name for name in names if name not in data]:
        raise ControlMessageError(ControlDropReason.MISSING_FIELD, f"{expected.TYPE} lacks {missing}")
    if unknown := sorted(set(data) - set(names)):
        raise ControlMessageError(ControlDropReason.UNKNOWN_FIELD, f"{expected.TYPE} has no {unknown}")
    message = expected(**data)
    if key is not None and hasattr(message, "drone_id") and drone_id_of_key(key) != message.drone_id:
        raise ControlMessageError(ControlDropReason.KEY_MISMATCH, f"drone {message.drone_id} sent on {key!r}")
    return message


class DropCounts:
    """Refused control messages by reason, with the last refusal's detail of each; safe to update from Zenoh
    callback threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last: dict[str, str] = {}

    def count(self, error: BaseException) -> None:
        """One refusal: a ControlMessageError by its reason, anything else as INTERNAL."""
        if isinstance(error, ControlMessageError):
            reason, detail = str(error.reason), error.detail
        else:
            reason, detail = str(ControlDropReason.INTERNAL), f"{type(error).__name__}: {error}"
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            self._last[reason] = detail[:200]

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def last(self) -> dict[str, str]:
        with self._lock:
            return dict(self._last)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


# -- key expressions ----------------------------------------------------------------------------------------
def ready_key(swarm: str, drone_id: int) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/ready/{_id_chunk(drone_id)}"


def ready_selector(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/ready/*"


def progress_key(swarm: str, drone_id: int) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/progress/{_id_chunk(drone_id)}"


def progress_selector(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/progress/*"


def presence_key(swarm: str, drone_id: int) -> str:
    """A drone's liveliness token on its control session: the ground station sees an onboard process go
    (its session closed, or silent for the lease) without waiting for its progress to stop."""
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/present/{_id_chunk(drone_id)}"


def presence_selector(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/present/*"


def launch_key(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/launch"


def go_key(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/go"


def stop_key(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/stop"


def time_key(swarm: str) -> str:
    """The ground station's time queryable (`flightstack.timesync`)."""
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/time"


__all__ = [
    "CONTROL_VERSION",
    "MAX_MEMBERS",
    "MAX_MESSAGE_BYTES",
    "MAX_TEXT_CHARS",
    "NO_LEADER",
    "PHASES",
    "PROGRESS_PEERS_MAX",
    "SAFETY_STATES",
    "ControlDropReason",
    "ControlMessage",
    "ControlMessageError",
    "DropCounts",
    "Go",
    "Launch",
    "Progress",
    "Ready",
    "Stop",
    "TimeReply",
    "TimeRequest",
    "decode",
    "encode",
    "go_key",
    "launch_key",
    "presence_key",
    "presence_selector",
    "progress_key",
    "progress_selector",
    "ready_key",
    "ready_selector",
    "stop_key",
    "time_key",
]
