"""Peer message codec, key expressions, and PeerLink over real Zenoh sessions on loopback.

Every wait polls with a deadline; ports are chosen free at run time.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from flightstack.peer import (
    BODY,
    HEADER,
    MAX_DRONE_ID,
    MAX_SEQ,
    MESSAGE_SIZE,
    PEER_SCHEMA,
    POSITION_LIMIT_M,
    SEQ_RESYNC_S,
    SEQ_SLACK,
    VELOCITY_LIMIT_M_S,
    DropReason,
    PeerLink,
    PeerMessageError,
    PeerState,
    decode,
    drone_id_of_key,
    encode,
    estop_key,
    liveliness_key,
    state_key,
    state_selector,
    zenoh_config,
)
from tests.support import REPO

SWARM = "test"
WAIT_S = 3.0
LEASE_MS = 500


def wait_for(condition: Callable[[], Any], timeout_s: float = WAIT_S, poll_s: float = 0.002) -> Any:
    """Poll until condition() is truthy; return its value, or fail after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def sample_state(drone_id: int = 2, seq: int = 1, **changes: Any) -> PeerState:
    fields = {
        "drone_id": drone_id,
        "stamp_s": 12.5,
        "seq": seq,
        "position_m": (1.0, -2.0, 1.5),
        "velocity_m_s": (0.1, 0.0, -0.2),
        "role": "follower",
        "health": "ok",
    }
    return PeerState(**{**fields, **changes})


def raw_message(
    drone_id: int = 2,
    seq: int = 1,
    stamp_s: float = 12.5,
    position: tuple[float, ...] = (1.0, -2.0, 1.5),
    velocity: tuple[float, ...] = (0.1, 0.0, -0.2),
    role: int = 0,
    health: int = 0,
    header: bytes = HEADER,
) -> bytes:
    """A message packed directly, bypassing PeerState's checks, to feed decode what a faulty sender might."""
    return header + BODY.pack(drone_id, seq, stamp_s, *position, *velocity, role, health)


# ---------------------------------------------------------------- codec


@pytest.mark.parametrize(
    "state",
    [
        sample_state(),
        sample_state(drone_id=0, seq=0, stamp_s=0.0, role="leader", health="failsafe"),
        sample_state(
            drone_id=MAX_DRONE_ID,
            seq=MAX_SEQ,
            stamp_s=sys.float_info.max,
            position_m=(POSITION_LIMIT_M, -POSITION_LIMIT_M, 5e-324),
            velocity_m_s=(VELOCITY_LIMIT_M_S, -VELOCITY_LIMIT_M_S, -0.0),
            health="degraded",
        ),
        sample_state(stamp_s=1.0 / 3.0, position_m=(0.1, 0.2, 0.3), velocity_m_s=(math.pi, -math.e, 1e-300)),
    ],
)
def test_encode_decode_round_trips_exactly(state):
    payload = encode(state)
    assert len(payload) == MESSAGE_SIZE == 85
    assert payload.startswith(bytes([len(PEER_SCHEMA)]) + PEER_SCHEMA.encode())
    back = decode(payload)
    assert back == state
    assert encode(back) == payload
    assert [math.copysign(1.0, v) for v in back.velocity_m_s] == [math.copysign(1.0, v) for v in state.velocity_m_s]


def test_decode_accepts_bytearray_and_memoryview():
    payload = encode(sample_state())
    assert decode(bytearray(payload)) == decode(memoryview(payload)) == sample_state()


def test_peer_state_normalises_arrays_to_float_tuples():
    state = sample_state(drone_id=np.int64(3), position_m=np.array([1, 2, 3]), velocity_m_s=[0, 0, 0])
    assert state.drone_id == 3 and type(state.drone_id) is int
    assert state.position_m == (1.0, 2.0, 3.0) and all(type(v) is float for v in state.position_m)
    assert hash(state) == hash(sample_state(drone_id=3, position_m=(1.0, 2.0, 3.0), velocity_m_s=(0.0, 0.0, 0.0)))


GOOD = encode(sample_state())


@pytest.mark.parametrize(
    ("payload", "reason", "detail"),
    [
        (b"", DropReason.TRUNCATED, "header"),
        (HEADER[:5], DropReason.TRUNCATED, "header"),
        (GOOD[: len(HEADER)], DropReason.TRUNCATED, "expected 85"),
        (GOOD[:-1], DropReason.TRUNCATED, "84 bytes"),
        (GOOD + b"\x00", DropReason.OVERSIZED, "86 bytes"),
        (raw_message(header=bytes([14]) + b"swarm.state.v2"), DropReason.FOREIGN_SCHEMA, "'swarm.state.v2'"),
        (bytes([9]) + b"telemetry" + b"\x00" * 70, DropReason.FOREIGN_SCHEMA, "'telemetry'"),
        (b"\xff\xfe\x00\x13garbage\x80\x81", DropReason.MALFORMED, "no schema header"),
        (json.dumps({"id": 2, "seq": 1}).encode(), DropReason.MALFORMED, "no schema header"),
        (raw_message(position=(math.nan, 0.0, 1.0)), DropReason.NON_FINITE, "position_m"),
        (raw_message(velocity=(0.0, math.inf, 0.0)), DropReason.NON_FINITE, "velocity_m_s"),
        (raw_message(stamp_s=math.nan), DropReason.NON_FINITE, "stamp_s"),
        (raw_message(position=(0.0, 0.0, 1.0e5)), DropReason.OUT_OF_RANGE, "position_m"),
        (raw_message(velocity=(-101.0, 0.0, 0.0)), DropReason.OUT_OF_RANGE, "velocity_m_s"),
        (raw_message(seq=-1), DropReason.OUT_OF_RANGE, "seq -1"),
        (raw_message(drone_id=-3), DropReason.OUT_OF_RANGE, "drone_id -3"),
        (raw_message(stamp_s=-1.0), DropReason.OUT_OF_RANGE, "stamp_s"),
        (raw_message(role=2), DropReason.BAD_ROLE, "role code 2"),
        (raw_message(health=9), DropReason.BAD_HEALTH, "health code 9"),
    ],
)
def test_decode_rejects_malformed_messages_with_a_reason(payload, reason, detail):
    with pytest.raises(PeerMessageError) as caught:
        decode(payload)
    assert caught.value.reason is reason
    assert detail in caught.value.detail


def test_decode_rejects_what_is_not_bytes():
    with pytest.raises(PeerMessageError) as caught:
        decode("not bytes")  # type: ignore[arg-type]
    assert caught.value.reason is DropReason.MALFORMED


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"role": "boss"}, DropReason.BAD_ROLE),
        ({"health": "fine"}, DropReason.BAD_HEALTH),
        ({"seq": -1}, DropReason.OUT_OF_RANGE),
        ({"seq": MAX_SEQ + 1}, DropReason.OUT_OF_RANGE),
        ({"drone_id": True}, DropReason.MALFORMED),
        ({"seq": 1.0}, DropReason.MALFORMED),
        ({"position_m": (0.0, 1.0)}, DropReason.MALFORMED),
        ({"position_m": (0.0, math.nan, 1.0)}, DropReason.NON_FINITE),
        ({"stamp_s": math.inf}, DropReason.NON_FINITE),
    ],
)
def test_an_invalid_state_cannot_be_built(changes, reason):
    with pytest.raises(PeerMessageError) as caught:
        sample_state(**changes)
    assert caught.value.reason is reason
    assert isinstance(caught.value, ValueError)


# ---------------------------------------------------------------- keys and config


def test_key_expressions():
    assert state_key("alpha", 3) == "swarm/v1/alpha/state/3"
    assert state_selector("alpha") == "swarm/v1/alpha/state/*"
    assert estop_key("alpha") == "swarm/v1/alpha/estop"
    assert liveliness_key("alpha", 3) == "swarm/v1/alpha/alive/3"
    assert zenoh.KeyExpr(state_selector("alpha")).intersects(zenoh.KeyExpr(state_key("alpha", 3)))
    assert not zenoh.KeyExpr(state_selector("beta")).intersects(zenoh.KeyExpr(state_key("alpha", 3)))


@pytest.mark.parametrize("swarm", ["", "a/b", "*", "a**", "a b", "$x", 5])
def test_key_expressions_reject_bad_swarm_names(swarm):
    with pytest.raises(ValueError, match="swarm name"):
        state_key(swarm, 1)


@pytest.mark.parametrize("drone_id", [-1, True, 1.5, "3", MAX_DRONE_ID + 1])
def test_key_expressions_reject_bad_ids(drone_id):
    with pytest.raises(ValueError, match="drone_id"):
        liveliness_key("alpha", drone_id)


@pytest.mark.parametrize(
    ("key", "drone_id"),
    [("swarm/v1/a/state/7", 7), ("swarm/v1/a/state/0", 0), ("swarm/v1/a/state/07", None), ("swarm/v1/a/state/x", None)],
)
def test_drone_id_of_key(key, drone_id):
    assert drone_id_of_key(key) == drone_id


def test_zenoh_config_for_loopback_peers():
    config = zenoh_config([endpoint(7001)], [endpoint(7002)], lease_ms=800)
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 800


def test_zenoh_config_for_a_client_of_a_router():
    config = zenoh_config(connect=[endpoint(7447)], mode="client")
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "router"},
        {"mode": "client"},
        {"mode": "client", "listen": ["tcp/127.0.0.1:1"], "connect": ["tcp/127.0.0.1:2"]},
        {"connect": ["127.0.0.1:7447"]},
        {"lease_ms": 10},
    ],
)
def test_zenoh_config_rejects_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        zenoh_config(**kwargs)


# ---------------------------------------------------------------- PeerLink without a network


class _BrokenSample:
    kind = zenoh.SampleKind.PUT

    @property
    def key_expr(self) -> str:
        raise RuntimeError("broken sample")


def test_callbacks_never_raise_on_a_broken_sample():
    link = PeerLink(SWARM, 1, zenoh_config())
    link._on_state(_BrokenSample())
    link._on_liveliness(_BrokenSample())
    assert link.drops() == {"internal": 2}
    assert "broken sample" in link.last_drop_detail(DropReason.INTERNAL)


def test_link_refuses_to_publish_before_start():
    link = PeerLink(SWARM, 1, zenoh_config())
    with pytest.raises(RuntimeError, match="not started"):
        link.publish(sample_state(drone_id=1))


# ---------------------------------------------------------------- PeerLink over Zenoh


@pytest.fixture
def ports() -> tuple[int, int]:
    return free_port(), free_port()


@pytest.fixture
def pair(ports) -> Iterator[tuple[PeerLink, PeerLink]]:
    """Drone 1 listens; drone 2 listens too and connects to drone 1. Both see each other alive."""
    first = PeerLink(SWARM, 1, zenoh_config([endpoint(ports[0])], [], lease_ms=LEASE_MS))
    second = PeerLink(SWARM, 2, zenoh_config([endpoint(ports[1])], [endpoint(ports[0])], lease_ms=LEASE_MS))
    first.start()
    try:
        second.start()
        wait_for(lambda: 2 in first.alive_peers() and 1 in second.alive_peers())
        yield first, second
    finally:
        second.close()
        first.close()


@pytest.fixture
def raw_session(ports) -> Iterator[zenoh.Session]:
    """A bare Zenoh session joined to drone 1, to publish what a PeerLink never would."""
    session = zenoh.open(zenoh_config([], [endpoint(ports[0])], lease_ms=LEASE_MS))
    try:
        yield session
    finally:
        session.close()


def wait_for_short(condition: Callable[[], Any], timeout_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def put_until(session: zenoh.Session, key: str, payload: bytes, condition: Callable[[], Any]) -> None:
    """Put repeatedly until condition() holds: a fresh session's first puts can precede its routes."""
    deadline = time.monotonic() + WAIT_S
    while True:
        session.put(key, payload)
        if wait_for_short(condition):
            return
        if time.monotonic() > deadline:
            pytest.fail(f"nothing on {key} took effect within {WAIT_S} s")


def test_two_links_exchange_states(pair):
    first, second = pair
    mine, theirs = sample_state(drone_id=1, role="leader"), sample_state(drone_id=2, health="degraded")
    before = time.monotonic()
    first.publish(mine)
    second.publish(theirs)
    wait_for(lambda: 1 in second.peers() and 2 in first.peers())
    state, received_s = first.peers()[2]
    assert state == theirs and before <= received_s <= time.monotonic()
    assert second.peers()[1][0] == mine
    assert set(first.fresh_peers(max_age_s=WAIT_S)) == {2}
    assert first.present_peers(max_age_s=WAIT_S) == frozenset({2})
    assert first.received == 1 and first.drops() == {}


def test_latest_state_wins_and_old_sequence_numbers_are_dropped(pair):
    first, second = pair
    seq = 0
    while not wait_for_short(lambda: first.received >= 1):  # a fresh link's first puts can precede its routes
        seq += 1
        second.publish(sample_state(seq=seq, stamp_s=float(seq)))
    latest = seq + 3
    for newer in (seq + 1, latest):
        second.publish(sample_state(seq=newer, stamp_s=float(newer)))
    wait_for(lambda: first.peers()[2][0].seq == latest)
    second.publish(sample_state(seq=latest - 1))
    wait_for(lambda: first.drops().get("out_of_order") == 1)
    assert first.peers()[2][0].seq == latest


def test_a_forged_huge_seq_is_refused_and_the_real_drone_stays_visible(pair, raw_session):
    first, second = pair
    seq = 0
    while not wait_for_short(lambda: first.received >= 1):
        seq += 1
        second.publish(sample_state(seq=seq, stamp_s=float(seq)))
    poison = encode(sample_state(seq=MAX_SEQ, stamp_s=1e6, position_m=(9.0, 9.0, 9.0)))  # a stranger's, as drone 2
    put_until(raw_session, state_key(SWARM, 2), poison, lambda: first.drops().get("seq_jump", 0) >= 1)
    assert "seq 9223372036854775807" in first.last_drop_detail(DropReason.SEQ_JUMP)
    for k in range(1, 6):  # the real drone goes on counting, and is heard at every step
        second.publish(sample_state(seq=seq + k, stamp_s=float(seq + k)))
        wait_for(lambda k=k: first.peers()[2][0].seq == seq + k)
    assert first.peers()[2][0].position_m != (9.0, 9.0, 9.0)
    assert first.drops().get("out_of_order", 0) == 0


def test_a_peer_heard_only_out_of_order_is_taken_up_again_after_the_resync_time(pair, raw_session):
    first, second = pair
    seq = 0
    while not wait_for_short(lambda: first.received >= 1):
        seq += 1
        second.publish(sample_state(seq=seq))
    ahead = seq + SEQ_SLACK  # a forged seq within the jump bound gets through
    put_until(
        raw_session, state_key(SWARM, 2), encode(sample_state(seq=ahead)), lambda: first.peers()[2][0].seq == ahead
    )
    started = time.monotonic()
    while first.peers()[2][0].seq == ahead:  # the real drone's next states, at 10 Hz, are out of order ...
        seq += 1
        second.publish(sample_state(seq=seq))
        time.sleep(0.1)
        assert time.monotonic() - started < SEQ_RESYNC_S + 2.0  # its seq alone would catch up after 10 s
    assert time.monotonic() - started >= SEQ_RESYNC_S * 0.9  # ... until the resync time has passed
    assert first.peers()[2][0].seq <= seq < ahead and first.drops()["out_of_order"] >= 5


def test_publish_refuses_another_drones_state(pair):
    first, _ = pair
    with pytest.raises(ValueError, match="drone 2"):
        first.publish(sample_state(drone_id=2))


def test_bad_payloads_are_counted_and_dropped_without_breaking_the_receiver(pair, raw_session):
    first, second = pair
    bad = [
        (state_key(SWARM, 7), b"\x00garbage\xff" * 3, "malformed"),
        (state_key(SWARM, 7), GOOD[:40], "truncated"),
        (state_key(SWARM, 7), raw_message(header=bytes([14]) + b"swarm.state.v9"), "foreign_schema"),
        (state_key(SWARM, 7), raw_message(drone_id=7, position=(math.nan, 0.0, 0.0)), "non_finite"),
        (state_key(SWARM, 9), encode(sample_state(drone_id=7)), "key_mismatch"),
        (state_key(SWARM, 1), encode(sample_state(drone_id=1)), "self_id"),
    ]
    for key, payload, reason in bad:
        put_until(raw_session, key, payload, lambda reason=reason: first.drops().get(reason, 0) >= 1)
    assert first.peers() == {}
    assert "swarm.state.v9" in first.last_drop_detail(DropReason.FOREIGN_SCHEMA)
    second.publish(sample_state(seq=1))
    wait_for(lambda: 2 in first.peers())
    assert first.peers()[2][0] == sample_state(seq=1)


def test_estop_message_sets_the_flag_on_every_link(pair, raw_session):
    first, second = pair
    assert not first.estop_requested and not second.estop_requested
    second.send_estop("operator pressed stop")
    wait_for(lambda: first.estop_requested and second.estop_requested)
    assert first.estop_reason == "operator pressed stop"
    first.clear_estop()
    assert not first.estop_requested
    put_until(raw_session, estop_key(SWARM), b"\xff\xfe not text", lambda: first.estop_requested)


def test_a_closed_peer_is_noticed_by_liveliness_and_by_staleness(pair):
    first, second = pair
    second.publish(sample_state(seq=1))
    wait_for(lambda: 2 in first.fresh_peers(max_age_s=0.3))
    assert second.close() is True
    started = time.monotonic()
    wait_for(lambda: 2 not in first.alive_peers(), timeout_s=2.0)
    wait_for(lambda: 2 not in first.fresh_peers(max_age_s=0.3), timeout_s=2.0)
    assert time.monotonic() - started < 2.0
    assert first.present_peers(max_age_s=0.3) == frozenset()
    assert 2 in first.peers()  # the last known state stays readable
    assert second.close() is True
    with pytest.raises(RuntimeError):
        second.publish(sample_state())


FROZEN_PEER = """
import sys, time
from flightstack.peer import PeerLink, PeerState, zenoh_config
link = PeerLink("test", 5, zenoh_config([], [sys.argv[1]], lease_ms=int(sys.argv[2])))
link.start()
seq = 0
while True:
    seq += 1
    link.publish(PeerState(5, time.monotonic(), seq, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)))
    time.sleep(0.02)
"""


def test_a_frozen_peer_is_dropped_after_the_lease(pair, ports):
    """SIGSTOP keeps the peer's TCP link open but silent, as a hung or crashed-in-place drone would: only
    the lease (and the staleness timer) can tell it has gone."""
    first, _ = pair
    repo = REPO
    env = {**os.environ, "PYTHONPATH": str(repo)}
    peer = subprocess.Popen([sys.executable, "-c", FROZEN_PEER, endpoint(ports[0]), str(LEASE_MS)], cwd=repo, env=env)
    try:
        wait_for(lambda: 5 in first.alive_peers() and 5 in first.fresh_peers(max_age_s=0.2), timeout_s=10.0)
        peer.send_signal(signal.SIGSTOP)
        frozen = time.monotonic()
        wait_for(lambda: 5 not in first.fresh_peers(max_age_s=0.2), timeout_s=1.0)
        wait_for(lambda: 5 not in first.alive_peers(), timeout_s=3 * LEASE_MS / 1000 + 1.0)
        assert time.monotonic() - frozen < 3 * LEASE_MS / 1000 + 1.0
    finally:
        peer.kill()
        peer.wait(timeout=5)


def test_close_is_bounded_and_idempotent(ports):
    link = PeerLink(SWARM, 3, zenoh_config([endpoint(ports[0])], []), timeout_s=2.0)
    with link:
        assert link.alive_peers() == frozenset()
    started = time.monotonic()
    assert link.close() is True
    assert time.monotonic() - started < 1.0
    with pytest.raises(RuntimeError, match="starts once"):
        link.start()


def test_struct_layout_is_the_documented_one():
    assert BODY.format == "<iqd3d3dBB" and BODY.size == 70
    assert struct.calcsize(BODY.format) + len(HEADER) == MESSAGE_SIZE


# ---------------------------------------------------------------- the aligned tick's wait


def test_a_tick_wait_ends_when_the_last_awaited_state_arrives_or_at_its_bound(pair):
    first, second = pair
    second.publish(sample_state(seq=1, stamp_s=10.0))  # drone 2's state of the previous tick
    wait_for(lambda: 2 in first.peers())
    tick_s, silent_s = 10.02, 9.98
    assert first.awaited_peers(tick_s, silent_s) == [2]

    async def scenario() -> tuple[float, float, float]:
        started = time.monotonic()
        await first.wait_tick_states(tick_s, silent_s, time.monotonic() + 0.3)  # nothing comes: the bound
        bounded = time.monotonic() - started
        waiting = asyncio.create_task(first.wait_tick_states(tick_s, silent_s, time.monotonic() + 5.0))
        await asyncio.sleep(0.05)
        with pytest.raises(RuntimeError, match="already waiting"):
            await first.wait_tick_states(tick_s, silent_s, time.monotonic() + 5.0)
        sent = time.monotonic()
        second.publish(sample_state(seq=2, stamp_s=tick_s))  # this tick's state: the wait ends at its arrival
        await waiting
        woken = time.monotonic() - sent
        started = time.monotonic()
        await first.wait_tick_states(tick_s, silent_s, time.monotonic() + 5.0)  # nothing awaited: at once
        return bounded, woken, time.monotonic() - started

    bounded, woken, immediate = asyncio.run(scenario())
    assert 0.3 <= bounded < 1.0
    assert woken < 1.0 and immediate < 0.05  # far inside the 5 s bounds: woken, not timed out
    assert first.awaited_peers(tick_s, silent_s) == []


def test_a_tick_wait_ends_when_the_awaited_peer_leaves(pair):
    first, second = pair
    second.publish(sample_state(seq=1, stamp_s=10.0))
    wait_for(lambda: 2 in first.peers())

    async def scenario() -> float:
        waiting = asyncio.create_task(first.wait_tick_states(10.02, 9.98, time.monotonic() + 5.0))
        await asyncio.sleep(0.05)
        closed = time.monotonic()
        await asyncio.to_thread(second.close)  # its liveliness token goes: nobody is awaited any more
        await waiting
        return time.monotonic() - closed

    assert asyncio.run(scenario()) < 2.0
    assert 2 not in first.alive_peers()
