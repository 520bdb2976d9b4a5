"""The peer link: one drone's broadcast state (docs/architecture.md, contract "Peer message"), its wire codec,
its key expressions, and `PeerLink`, the Zenoh session that publishes it and keeps the latest state of every
neighbour.

Wire format (`PEER_SCHEMA` "swarm.state.v1"): a header, one length byte followed by the schema id in ASCII,
then the fixed little-endian body `BODY` (drone_id int32, seq int64, stamp_s float64, position_m 3 x
float64, velocity_m_s 3 x float64, role uint8, health uint8): 85 bytes in all. Why packed binary rather
than JSON: the size is fixed, so a truncated or padded message is caught by its length alone; float64
fields round-trip every Python float bit for bit (JSON needs repr care and its Python reader accepts NaN
and Infinity); it is about a third of JSON's size; decoding is one `struct.unpack`, cheap enough for a
Zenoh callback at swarm rates. The schema id in clear text makes a foreign message name itself in the drop
reason, and a new version is a new id (and a new `swarm/vN` key), never a silent reinterpretation.
Integers are signed so that a sender's negative sequence number or id arrives as what it is and is
rejected, instead of wrapping into a huge valid-looking one.

Presence is two signals: the Zenoh liveliness token each link declares (gone at once on a clean close,
after the lease on a crash; `zenoh_config` shortens the lease) and the age of a peer's last message
(`PeerLink.fresh_peers`), which also catches a peer whose session lives but whose loop died.

Threads: Zenoh runs the subscriber callbacks on its own threads. They decode, then hold one lock only to
store the result or count a drop, never block on anything else and never raise. The `PeerLink` methods
read snapshots under the same lock. An aligned tick waiting for its neighbours' states
(`wait_tick_states`) is woken from the callback that completes them, through its event loop's
`call_soon_threadsafe`, so the tick reads them the moment the last one is stored.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import zenoh

PEER_SCHEMA = "swarm.state.v1"
KEY_PREFIX = "swarm/v1"
ROLES = ("follower", "leader")
HEALTHS = ("ok", "degraded", "failsafe")
MAX_DRONE_ID = 2**31 - 1
MAX_SEQ = 2**63 - 1
# Plausibility bounds: far beyond any arena or Crazyflie-class speed, tight enough to catch garbage.
POSITION_LIMIT_M = 1.0e4
VELOCITY_LIMIT_M_S = 100.0
# Sequence numbers: a state may run ahead of the last one stored by at most SEQ_SLACK plus SEQ_RATE_MAX_HZ
# per second since it arrived (no loop publishes faster), so that one forged huge seq cannot silence a
# drone; and a peer heard only out of order for SEQ_RESYNC_S is taken up again at its newest seq.
SEQ_SLACK = 100
SEQ_RATE_MAX_HZ = 1000.0
SEQ_RESYNC_S = 1.0

HEADER = bytes([len(PEER_SCHEMA)]) + PEER_SCHEMA.encode("ascii")
BODY = struct.Struct("<iqd3d3dBB")
MESSAGE_SIZE = len(HEADER) + BODY.size

_SCHEMA_ID = re.compile(rb"[a-z][a-z0-9_.\-]*")
_KEY_CHUNK = re.compile(r"[A-Za-z0-9_\-]+")


class DropReason(StrEnum):
    """Why a received message was not stored. The first eight come from `decode`, the rest from `PeerLink`."""

    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    FOREIGN_SCHEMA = "foreign_schema"
    MALFORMED = "malformed"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    BAD_ROLE = "bad_role"
    BAD_HEALTH = "bad_health"
    KEY_MISMATCH = "key_mismatch"
    SELF_ID = "self_id"
    OUT_OF_ORDER = "out_of_order"
    SEQ_JUMP = "seq_jump"
    INTERNAL = "internal"


class PeerMessageError(ValueError):
    """A peer message (or a PeerState being built) is not valid; `reason` is a DropReason."""

    def __init__(self, reason: DropReason, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


def _vector(name: str, value: Any, limit: float) -> tuple[float, float, float]:
    if type(value) is tuple and len(value) == 3 and all(type(x) is float for x in value):
        # What decode unpacks and loops send: three Python floats, checked without numpy (a Zenoh callback
        # builds one state per message; the numpy path below is much slower for three floats).
        if all(abs(x) <= limit for x in value):  # False for NaN as for anything beyond the limit
            return value
        if not all(math.isfinite(x) for x in value):
            raise PeerMessageError(DropReason.NON_FINITE, f"{name} not finite: {list(value)}")
        raise PeerMessageError(DropReason.OUT_OF_RANGE, f"{name} {list(value)} beyond +-{limit}")
    try:
        array = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise PeerMessageError(DropReason.MALFORMED, f"{name} is not numeric: {value!r}") from exc
    if array.shape != (3,):
        raise PeerMessageError(DropReason.MALFORMED, f"{name} must have 3 components, got {array.size}")
    if not np.isfinite(array).all():
        raise PeerMessageError(DropReason.NON_FINITE, f"{name} not finite: {array.tolist()}")
    if (np.abs(array) > limit).any():
        raise PeerMessageError(DropReason.OUT_OF_RANGE, f"{name} {array.tolist()} beyond +-{limit}")
    return (float(array[0]), float(array[1]), float(array[2]))


def _integer(name: str, value: Any, maximum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise PeerMessageError(DropReason.MALFORMED, f"{name} must be an integer, got {value!r}")
    if not 0 <= value <= maximum:
        raise PeerMessageError(DropReason.OUT_OF_RANGE, f"{name} {value} outside 0..{maximum}")
    return int(value)


@dataclass(frozen=True)
class PeerState:
    """One drone's broadcast state. World ENU, SI units; stamp_s is the sender's clock.

    Building one validates it with the same checks `decode` applies, so an invalid state can be neither
    sent nor received; vectors are stored as tuples of floats, so states compare and hash exactly.
    """

    drone_id: int
    stamp_s: float
    seq: int
    position_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    role: str = "follower"
    health: str = "ok"

    def __post_init__(self) -> None:
        object.__setattr__(self, "drone_id", _integer("drone_id", self.drone_id, MAX_DRONE_ID))
        object.__setattr__(self, "seq", _integer("seq", self.seq, MAX_SEQ))
        stamp = self.stamp_s
        if isinstance(stamp, bool) or not isinstance(stamp, int | float | np.floating | np.integer):
            raise PeerMessageError(DropReason.MALFORMED, f"stamp_s must be a number, got {stamp!r}")
        if not math.isfinite(stamp):
            raise PeerMessageError(DropReason.NON_FINITE, f"stamp_s not finite: {stamp!r}")
        if stamp < 0:
            raise PeerMessageError(DropReason.OUT_OF_RANGE, f"stamp_s {stamp!r} is negative")
        object.__setattr__(self, "stamp_s", float(stamp))
        object.__setattr__(self, "position_m", _vector("position_m", self.position_m, POSITION_LIMIT_M))
        object.__setattr__(self, "velocity_m_s", _vector("velocity_m_s", self.velocity_m_s, VELOCITY_LIMIT_M_S))
        if self.role not in ROLES:
            raise PeerMessageError(DropReason.BAD_ROLE, f"role {self.role!r} not one of {ROLES}")
        if self.health not in HEALTHS:
            raise PeerMessageError(DropReason.BAD_HEALTH, f"health {self.health!r} not one of {HEALTHS}")


def encode(state: PeerState) -> bytes:
    """The 85-byte wire form of a state (module docstring)."""
    return HEADER + BODY.pack(
        state.drone_id,
        state.seq,
        state.stamp_s,
        *state.position_m,
        *state.velocity_m_s,
        ROLES.index(state.role),
        HEALTHS.index(state.health),
    )


def decode(payload: bytes) -> PeerState:
    """The state in a wire message; PeerMessageError (with a DropReason) for anything else."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise PeerMessageError(DropReason.MALFORMED, f"payload must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    if not payload.startswith(HEADER):
        if HEADER.startswith(payload):
            raise PeerMessageError(DropReason.TRUNCATED, f"{len(payload)} bytes, header alone is {len(HEADER)}")
        size = payload[0]
        schema = payload[1 : 1 + size]
        if size > 0 and len(schema) == size and _SCHEMA_ID.fullmatch(schema):
            raise PeerMessageError(
                DropReason.FOREIGN_SCHEMA, f"schema {schema.decode('ascii')!r}, expected {PEER_SCHEMA!r}"
            )
        raise PeerMessageError(DropReason.MALFORMED, f"no schema header: starts {payload[:16]!r}")
    if len(payload) < MESSAGE_SIZE:
        raise PeerMessageError(DropReason.TRUNCATED, f"{len(payload)} bytes, expected {MESSAGE_SIZE}")
    if len(payload) > MESSAGE_SIZE:
        raise PeerMessageError(DropReason.OVERSIZED, f"{len(payload)} bytes, expected {MESSAGE_SIZE}")
    fields = BODY.unpack_from(payload, len(HEADER))
    drone_id, seq, stamp_s = fields[:3]
    role_code, health_code = fields[9:]
    if role_code >= len(ROLES):
        raise PeerMessageError(DropReason.BAD_ROLE, f"role code {role_code} unknown (0..{len(ROLES) - 1})")
    if health_code >= len(HEALTHS):
        raise PeerMessageError(DropReason.BAD_HEALTH, f"health code {health_code} unknown (0..{len(HEALTHS) - 1})")
    return PeerState(drone_id, stamp_s, seq, fields[3:6], fields[6:9], ROLES[role_code], HEALTHS[health_code])


def _swarm_chunk(swarm: str) -> str:
    if not isinstance(swarm, str) or not _KEY_CHUNK.fullmatch(swarm):
        raise ValueError(f"swarm name must be letters, digits, '_' or '-', got {swarm!r}")
    return swarm


def _id_chunk(drone_id: int) -> str:
    if isinstance(drone_id, bool) or not isinstance(drone_id, int | np.integer) or not 0 <= drone_id <= MAX_DRONE_ID:
        raise ValueError(f"drone_id must be an integer in 0..{MAX_DRONE_ID}, got {drone_id!r}")
    return str(int(drone_id))


def state_key(swarm: str, drone_id: int) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/state/{_id_chunk(drone_id)}"


def state_selector(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/state/*"


def estop_key(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/estop"


def liveliness_key(swarm: str, drone_id: int) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/alive/{_id_chunk(drone_id)}"


def liveliness_selector(swarm: str) -> str:
    return f"{KEY_PREFIX}/{_swarm_chunk(swarm)}/alive/*"


# Mission control (ready, go, stop, progress) has its own schema and keys beside these: `flightstack.control`.
def drone_id_of_key(key: str) -> int | None:
    """The id in the last chunk of a drone's key (state, liveliness, ready, progress), None if it is not a
    canonical id."""
    last = key.rsplit("/", 1)[-1]
    if not last.isdigit() or (len(last) > 1 and last[0] == "0") or int(last) > MAX_DRONE_ID:
        return None
    return int(last)


CREDENTIAL_FILES = ("ca.pem", "cert.pem", "key.pem", "access.json")
"""What a node's credentials folder holds (`flightstack keys init` makes one per drone and one for the ground
station): the swarm's CA certificate, the node's certificate and private key, the access-control rules."""


def zenoh_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str = "peer",
    lease_ms: int = 1000,
    credentials: str | Path | None = None,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and no multicast scouting (loopback, and many radio links, carry
    no multicast: peers find each other only through the endpoints they are given).

    mode "peer": listen on `listen` and connect to `connect` (e.g. "tcp/127.0.0.1:7447"), peer to peer.
    mode "client": connect to the router(s) in `connect`; a client does not listen.
    mode "router": listen on `listen` and route between the clients (and peers) that connect to it: a fleet
    beyond a peer mesh, whose drones each keep one link, to the ground station's router.
    lease_ms: how long a silent link (a crashed peer) lives on, and with it its liveliness token; Zenoh's
    default is 10 s, too long to notice a lost neighbour. Keep-alives go out four times per lease.
    Opening does not wait for scouted peers: with multicast off there are none to wait for.
    credentials: a node's credentials folder (`CREDENTIAL_FILES`): every link is then TLS with mutual
    authentication against the swarm's CA (only "tls/" endpoints, no other protocol accepted), and the
    folder's access rules apply, deny by default (`flightstack.ground.keys`). Without it the session is plain
    TCP that anyone who reaches the endpoints may join: for loopback and tests. ValueError names a missing
    file, a private key that others can read, or access rules that are not JSON.
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode must be 'peer', 'client' or 'router', got {mode!r}")
    endpoints = [*listen, *connect]
    if not all(isinstance(e, str) and re.fullmatch(r"[a-z]+/\S+", e) for e in endpoints):
        raise ValueError(f"endpoints must look like 'tcp/127.0.0.1:7447', got {endpoints!r}")
    if mode == "client" and (listen or not connect):
        raise ValueError("a client listens on nothing and connects to at least one router")
    if mode == "router" and not listen:
        raise ValueError("a router listens on at least one endpoint")
    if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
        raise ValueError(f"lease_ms must be an integer >= 100, got {lease_ms!r}")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode in ("peer", "router"):
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if mode == "peer":
        config.insert_json5("open/return_conditions/connect_scouted", "false")
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(lease_ms))
    if credentials is not None:
        _secure(config, Path(credentials), endpoints)
    return config


def _secure(config: zenoh.Config, folder: Path, endpoints: Sequence[str]) -> None:
    """Mutual TLS and access control from a credentials folder (`zenoh_config`)."""
    missing = [name for name in CREDENTIAL_FILES if not (folder / name).is_file()]
    if missing:
        raise ValueError(f"{folder}: the credentials lack {missing} (`flightstack keys init` makes them)")
    if plain := [e for e in endpoints if not e.startswith("tls/")]:
        raise ValueError(f"with credentials every endpoint is TLS (tls/HOST:PORT), got {plain}")
    mode = (folder / "key.pem").stat().st_mode
    if mode & 0o077:
        raise ValueError(f"{folder / 'key.pem'} is readable by others (mode {mode & 0o777:o}): chmod 600 it")
    try:
        access = json.loads((folder / "access.json").read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{folder / 'access.json'}: not JSON ({exc})") from None
    if not isinstance(access, dict) or access.get("default_permission") != "deny":
        raise ValueError(f"{folder / 'access.json'}: access rules must deny by default")
    tls = "transport/link/tls/"
    for key, name in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "cert.pem"),
                      ("listen_private_key", "key.pem"), ("connect_certificate", "cert.pem"),
                      ("connect_private_key", "key.pem")):  # fmt: skip
        config.insert_json5(tls + key, json.dumps(str((folder / name).resolve())))
    config.insert_json5(tls + "enable_mtls", "true")
    # Drones reach each other by address; the CA's signature and the common name (matched by the access
    # rules) are the identity, not a host name.
    config.insert_json5(tls + "verify_name_on_connect", "false")
    config.insert_json5("transport/link/protocols", '["tls"]')
    config.insert_json5("access_control", json.dumps(access))


def security_line(credentials: str | Path | None) -> str:
    """What protects a session made with these credentials, for a log line."""
    if credentials is None:
        return "Zenoh: plain TCP, no authentication or access control (no credentials given: loopback and tests only)"
    folder = Path(credentials)
    name = "?"
    with contextlib.suppress(OSError, ValueError, IndexError):
        text = (folder / "cert.pem").read_text()
        name = _common_name(text)
    access = json.loads((folder / "access.json").read_text())
    return (
        f"Zenoh: mutual TLS as {name} (CA {folder / 'ca.pem'}), access control deny-by-default "
        f"({len(access.get('subjects', []))} subjects)"
    )


def _common_name(pem: str) -> str:
    """The subject common name of a PEM certificate, read without a crypto library (DER walk for CN, 2.5.4.3)."""
    import base64

    der = base64.b64decode("".join(line for line in pem.splitlines() if line and not line.startswith("-----")))
    marker = bytes([0x06, 0x03, 0x55, 0x04, 0x03])  # OID 2.5.4.3
    names = []
    at = der.find(marker)
    while at >= 0:
        length = der[at + len(marker) + 1]
        start = at + len(marker) + 2
        names.append(der[start : start + length].decode("utf-8", "replace"))
        at = der.find(marker, start)
    return names[-1]  # the issuer's comes first, the subject's last


_T = TypeVar("_T")


def _bounded(call: Callable[[], _T], timeout_s: float, what: str) -> _T:
    """Run a blocking Zenoh call on a helper thread and give up waiting after timeout_s (TimeoutError);
    the call's own exception is re-raised here. A call that overruns finishes (or hangs) on its daemon
    thread, which the process does not wait for at exit."""
    result: list[Any] = []
    done = threading.Event()

    def work() -> None:
        try:
            result.append((True, call()))
        except BaseException as exc:  # handed to the caller below
            result.append((False, exc))
        finally:
            done.set()

    threading.Thread(target=work, name=f"peerlink-{what}", daemon=True).start()
    if not done.wait(timeout_s):
        raise TimeoutError(f"{what} did not finish within {timeout_s} s")
    ok, value = result[0]
    if not ok:
        raise value
    return value


def _finish(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


def awaited_peers(
    latest: dict[int, tuple[PeerState, float]], alive: Iterable[int], tick_s: float, silent_before_s: float
) -> list[int]:
    """Aligned ticks: the alive peers still publishing (newest state stamped at or after `silent_before_s`)
    whose state of the tick at `tick_s` (stamped at or after it) has not arrived yet. A peer alive but never
    heard, or silent since before `silent_before_s`, is not awaited."""
    return [i for i in alive if i in latest and silent_before_s <= latest[i][0].stamp_s < tick_s]


class PeerLink:
    """One drone's Zenoh session: publishes its own state, keeps the latest valid state of every peer.

    `start()` opens the session and declares, in this order: the estop subscriber, the liveliness
    subscriber (with history, so peers already up are reported), the state subscriber (remote samples only),
    the state publisher and the drone's own liveliness token. `close()` undeclares them in reverse and
    closes the session, each step bounded by `timeout_s`.

    Stored per peer: the last valid state and when it arrived (`clock()`, default time.monotonic). A message
    whose seq is not above the last stored one from that peer is dropped as out of order, and one whose seq
    runs further ahead than the time since the last allows (`SEQ_SLACK`, `SEQ_RATE_MAX_HZ`) as a seq jump;
    the peer's seq history is forgotten when its liveliness token goes, so a restarted peer counting from 0
    is heard, and a peer heard for `SEQ_RESYNC_S` only out of order (its history was poisoned by a state
    that got through, or it restarted within its old token's lease) is taken up at its newest seq.
    Any sample on the estop key latches `estop_requested` until `clear_estop()`, malformed or not: an
    emergency stop that can be lost to a parse error is no emergency stop.
    """

    def __init__(
        self,
        swarm: str,
        drone_id: int,
        config: zenoh.Config,
        *,
        clock: Callable[[], float] = time.monotonic,
        timeout_s: float = 2.0,
    ) -> None:
        self.swarm = _swarm_chunk(swarm)
        self.drone_id = int(_id_chunk(drone_id))
        self._config = config
        self._clock = clock
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._latest: dict[int, tuple[PeerState, float]] = {}
        self._last_seq: dict[int, int] = {}
        self._alive: set[int] = set()
        self._drops: dict[DropReason, int] = {}
        self._last_drop_detail: dict[DropReason, str] = {}
        self._received = 0
        self._estop = threading.Event()
        self._estop_reason = ""
        self._tick_waiter: tuple[float, float, asyncio.AbstractEventLoop, asyncio.Future] | None = None
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._publisher: zenoh.Publisher | None = None
        self._closed = False

    def start(self) -> None:
        if self._session is not None or self._closed:
            raise RuntimeError("a PeerLink starts once")
        self._session = _bounded(lambda: zenoh.open(self._config), self.timeout_s, "open")
        try:
            session = self._session
            self._declared.append(session.declare_subscriber(estop_key(self.swarm), self._on_estop))
            self._declared.append(
                session.liveliness().declare_subscriber(
                    liveliness_selector(self.swarm), self._on_liveliness, history=True
                )
            )
            self._declared.append(
                session.declare_subscriber(
                    state_selector(self.swarm), self._on_state, allowed_origin=zenoh.Locality.REMOTE
                )
            )
            self._publisher = session.declare_publisher(
                state_key(self.swarm, self.drone_id), express=True, congestion_control=zenoh.CongestionControl.DROP
            )
            self._declared.append(self._publisher)
            self._declared.append(session.liveliness().declare_token(liveliness_key(self.swarm, self.drone_id)))
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> PeerLink:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def publish(self, state: PeerState) -> None:
        if self._publisher is None:
            raise RuntimeError("PeerLink is not started (or already closed)")
        if state.drone_id != self.drone_id:
            raise ValueError(f"this link publishes drone {self.drone_id}, got a state of drone {state.drone_id}")
        self._publisher.put(encode(state))

    def send_estop(self, reason: str = "operator") -> None:
        """Ask every drone of the swarm (this one's own subscriber included) to land now."""
        if self._session is None or self._closed:
            raise RuntimeError("PeerLink is not started (or already closed)")
        self._session.put(estop_key(self.swarm), reason.encode("utf-8"))

    def peers(self) -> dict[int, tuple[PeerState, float]]:
        """Every peer ever heard: {id: (its latest valid state, when it arrived on this link's clock)}."""
        with self._lock:
            return dict(self._latest)

    def fresh_peers(self, max_age_s: float, now_s: float | None = None) -> dict[int, PeerState]:
        """Peers whose latest state arrived within max_age_s (the staleness timer)."""
        now = self._clock() if now_s is None else now_s
        with self._lock:
            return {i: s for i, (s, t) in self._latest.items() if now - t <= max_age_s}

    def awaited_peers(self, tick_s: float, silent_before_s: float) -> list[int]:
        """`awaited_peers` of this link's latest states and liveliness."""
        with self._lock:
            return awaited_peers(self._latest, self._alive, tick_s, silent_before_s)

    async def wait_tick_states(self, tick_s: float, silent_before_s: float, until_s: float) -> None:
        """Aligned ticks: return once `awaited_peers(tick_s, silent_before_s)` is empty, or at until_s on
        this link's clock. Woken by the callback that stores the last awaited state (or sees the last
        awaited peer leave), so the read follows that state's arrival at once, with no polling; one wait
        at a time per link."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        with self._lock:
            if not awaited_peers(self._latest, self._alive, tick_s, silent_before_s):
                return
            if self._tick_waiter is not None:
                raise RuntimeError("another wait_tick_states is already waiting on this link")
            self._tick_waiter = (tick_s, silent_before_s, loop, done)
        try:
            await asyncio.wait((done,), timeout=max(until_s - self._clock(), 0.0))
        finally:
            with self._lock:
                self._tick_waiter = None

    def _wake_tick_waiter(self) -> None:
        """Under the lock, after a state or a liveliness change: wake the tick's wait once nothing is awaited."""
        waiter = self._tick_waiter
        if waiter is not None and not awaited_peers(self._latest, self._alive, waiter[0], waiter[1]):
            self._tick_waiter = None
            with contextlib.suppress(RuntimeError):  # the event loop closed meanwhile: nobody waits any more
                waiter[2].call_soon_threadsafe(_finish, waiter[3])

    def alive_peers(self) -> frozenset[int]:
        """Peers whose liveliness token is present (this drone excluded)."""
        with self._lock:
            return frozenset(self._alive)

    def present_peers(self, max_age_s: float, now_s: float | None = None) -> frozenset[int]:
        """Peers both alive by liveliness and fresh by message age."""
        fresh = self.fresh_peers(max_age_s, now_s)
        with self._lock:
            return frozenset(self._alive.intersection(fresh))

    def drops(self) -> dict[str, int]:
        """Dropped messages so far, by DropReason."""
        with self._lock:
            return {str(reason): count for reason, count in self._drops.items()}

    def drop_details(self) -> dict[str, str]:
        """The last dropped message's detail, by DropReason."""
        with self._lock:
            return {str(reason): detail for reason, detail in self._last_drop_detail.items()}

    def last_drop_detail(self, reason: DropReason) -> str | None:
        with self._lock:
            return self._last_drop_detail.get(reason)

    @property
    def received(self) -> int:
        """Valid peer states stored so far."""
        with self._lock:
            return self._received

    @property
    def estop_requested(self) -> bool:
        return self._estop.is_set()

    @property
    def estop_reason(self) -> str:
        return self._estop_reason

    def clear_estop(self) -> None:
        self._estop.clear()
        self._estop_reason = ""

    def close(self) -> bool:
        """Undeclare everything and close the session; True when each step finished within timeout_s.
        A step that overruns is left to its helper thread. Closing twice is harmless."""
        self._closed = True
        self._publisher = None
        clean = True
        while self._declared:
            entity = self._declared.pop()
            clean &= self._try_bounded(entity.undeclare, "undeclare")
        if self._session is not None:
            session, self._session = self._session, None
            clean &= self._try_bounded(session.close, "close")
        return clean

    def _try_bounded(self, call: Callable[[], Any], what: str) -> bool:
        try:
            _bounded(call, self.timeout_s, what)
        except Exception:  # shutting down: a failed undeclare must not stop the rest
            return False
        return True

    def _drop(self, reason: DropReason, detail: str) -> None:
        with self._lock:
            self._count_drop(reason, detail)

    def _count_drop(self, reason: DropReason, detail: str) -> None:
        """Callers hold self._lock."""
        self._drops[reason] = self._drops.get(reason, 0) + 1
        self._last_drop_detail[reason] = detail

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            received_s = self._clock()
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            try:
                state = decode(sample.payload.to_bytes())
            except PeerMessageError as exc:
                self._drop(exc.reason, f"{key}: {exc.detail}")
                return
            if drone_id_of_key(key) != state.drone_id:
                self._drop(DropReason.KEY_MISMATCH, f"{key} carries drone {state.drone_id}")
                return
            if state.drone_id == self.drone_id:
                self._drop(DropReason.SELF_ID, f"another session publishes this drone's id {self.drone_id}")
                return
            with self._lock:
                last = self._last_seq.get(state.drone_id)
                if last is not None:
                    stored_s = self._latest[state.drone_id][1] if state.drone_id in self._latest else received_s
                    since_s = max(received_s - stored_s, 0.0)
                    if state.seq <= last and since_s < SEQ_RESYNC_S:
                        detail = f"drone {state.drone_id} seq {state.seq} after {last}"
                        self._count_drop(DropReason.OUT_OF_ORDER, detail)
                        return
                    if state.seq > last + SEQ_SLACK + SEQ_RATE_MAX_HZ * since_s:
                        detail = f"drone {state.drone_id} seq {state.seq} after {last}, {since_s:.2f} s later"
                        self._count_drop(DropReason.SEQ_JUMP, detail)
                        return
                self._last_seq[state.drone_id] = state.seq
                self._latest[state.drone_id] = (state, received_s)
                self._received += 1
                self._wake_tick_waiter()
        except Exception as exc:  # a callback must never raise into Zenoh
            self._drop(DropReason.INTERNAL, repr(exc))

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            drone_id = drone_id_of_key(str(sample.key_expr))
            if drone_id is None or drone_id == self.drone_id:
                return
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._alive.add(drone_id)
                else:
                    self._alive.discard(drone_id)
                    self._last_seq.pop(drone_id, None)
                self._wake_tick_waiter()
        except Exception as exc:
            self._drop(DropReason.INTERNAL, repr(exc))

    def _on_estop(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
        except Exception:  # unreadable sample: treat it as the request it most likely is
            pass
        try:
            self._estop_reason = sample.payload.to_bytes()[:200].decode("utf-8", "replace") or "estop"
        except Exception:
            self._estop_reason = "estop (unreadable payload)"
        self._estop.set()
