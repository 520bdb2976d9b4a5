"""The mission-control schema (flightstack.control): every message round-trips, every malformed, oversized,
wrong-version or wrong-typed payload is refused with its reason, and over real Zenoh sessions on loopback
(free ports at run time) both receivers, the ground station and a drone's control link, count garbage and
go on working.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from flightstack.control import (
    CONTROL_VERSION,
    MAX_MEMBERS,
    MAX_MESSAGE_BYTES,
    MAX_START_IN_S,
    MAX_TEXT_CHARS,
    PHASES,
    PROGRESS_PEERS_MAX,
    SAFETY_STATES,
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
    progress_key,
    progress_selector,
    ready_key,
    ready_selector,
    stop_key,
    time_key,
)
from flightstack.ground.station import GroundStation
from flightstack.onboard import ControlLink
from flightstack.peer import MAX_DRONE_ID, zenoh_config
from flightstack.ports import free_ports
from flightstack.vehicle import WallClock
from tests.support import wait_for

SWARM = "test"
WAIT_S = 5.0


def repeat_until(send: Callable[[], None], condition: Callable[[], Any], timeout_s: float = WAIT_S) -> Any:
    """Send until condition() holds: a route between two fresh sessions takes a moment to be declared."""

    def once() -> Any:
        send()
        return condition()

    return wait_for(once, timeout_s)


def progress(**changes: Any) -> Progress:
    fields = {
        "drone_id": 2,
        "phase": "flying",
        "t_s": 1234.5,
        "airborne": True,
        "leader": 0,
        "waypoints_reached": 1,
        "waypoints_total": 3,
        "mission_finished": False,
        "safety": "nominal",
    }
    return Progress(**{**fields, **changes})


def wire(kind: str = "go", **fields: Any) -> bytes:
    """A payload written by hand, bypassing the messages' checks, as a faulty sender might."""
    body = {"v": CONTROL_VERSION, "type": kind, **({"start_at_s": 1.0, "duration_s": 30.0} | fields)}
    return json.dumps({k: v for k, v in body.items() if v is not ...}).encode()


# ---------------------------------------------------------------- codec
@pytest.mark.parametrize(
    "message",
    [
        Ready(drone_id=0),
        Ready(drone_id=MAX_DRONE_ID),
        Go(start_at_s=0.678901234567, duration_s=34.0),
        Go(start_at_s=0.0, duration_s=5e-324),
        Go(start_at_s=MAX_START_IN_S, duration_s=1.0),
        Stop(reason="mission over"),
        Stop(reason="", emergency=True),
        Stop(reason='é ✈ " \\ \n' * (MAX_TEXT_CHARS // 9)),
        Stop(reason="\x00" * MAX_TEXT_CHARS),  # the worst escape still fits MAX_MESSAGE_BYTES
        progress(),
        progress(leader=-1, waypoints_reached=0, waypoints_total=0, airborne=False, phase="starting"),
        progress(drone_id=MAX_DRONE_ID, leader=MAX_DRONE_ID, t_s=1.0 / 3.0, mission_finished=True),
        progress(phase="standby", clock_bound_ms=0.42, peers=tuple(range(PROGRESS_PEERS_MAX))),
        Launch(members=(0, 2, 5), leader=2, takeoff_at_s=812.5, stage_size=2, stage_interval_s=2.0),
        Launch(
            members=tuple(MAX_DRONE_ID - k for k in range(MAX_MEMBERS))[::-1],
            leader=MAX_DRONE_ID,
            takeoff_at_s=0.0,
            stage_size=MAX_MEMBERS,
            stage_interval_s=0.0,
        ),
    ],
)
def test_every_message_round_trips_exactly(message):
    payload = encode(message)
    assert len(payload) <= MAX_MESSAGE_BYTES
    assert payload.startswith(b'{"v":4,"type":"' + type(message).TYPE.encode() + b'"')
    back = decode(payload, type(message))
    assert back == message and type(back) is type(message)
    assert encode(back) == payload


def test_every_phase_and_safety_state_round_trips():
    for phase in PHASES:
        for safety in SAFETY_STATES:
            message = progress(phase=phase, safety=safety)
            assert decode(encode(message), Progress) == message


def test_numbers_are_stored_as_python_types():
    message = progress(drone_id=np.int64(4), leader=np.int32(4), waypoints_total=np.int64(3), t_s=np.float32(0.5))
    assert type(message.drone_id) is int and type(message.leader) is int and type(message.t_s) is float
    assert decode(encode(message), Progress) == message
    go = Go(start_at_s=1, duration_s=3)
    assert type(go.start_at_s) is float and encode(go) == b'{"v":4,"type":"go","start_at_s":1.0,"duration_s":3.0}'


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: Ready(drone_id=True), "drone_id"),
        (lambda: Ready(drone_id=1.0), "drone_id"),
        (lambda: Ready(drone_id=-1), "drone_id"),
        (lambda: Ready(drone_id=MAX_DRONE_ID + 1), "drone_id"),
        (lambda: Go(start_at_s=math.nan, duration_s=1.0), "start_at_s"),
        (lambda: Go(start_at_s=-0.1, duration_s=1.0), "start_at_s"),
        (lambda: Go(start_at_s=math.inf, duration_s=1.0), "start_at_s"),
        (lambda: Go(start_at_s=1.0, duration_s=0.0), "duration_s"),
        (lambda: Go(start_at_s=1.0, duration_s=math.inf), "duration_s"),
        (lambda: Go(start_at_s="1", duration_s=1.0), "start_at_s"),
        (lambda: Stop(reason="x" * (MAX_TEXT_CHARS + 1)), "reason"),
        (lambda: Stop(reason=None), "reason"),
        (lambda: Stop(reason="r", emergency=1), "emergency"),
        (lambda: progress(phase="cruising"), "phase"),
        (lambda: progress(safety="fine"), "safety"),
        (lambda: progress(leader=-2), "leader"),
        (lambda: progress(waypoints_reached=4), "waypoints_reached"),
        (lambda: progress(airborne="yes"), "airborne"),
        (lambda: progress(clock_bound_ms=math.inf), "clock_bound_ms"),
        (lambda: progress(clock_bound_ms=-0.5), "clock_bound_ms"),
        (lambda: progress(peers=[2, 1]), "peers"),
        (lambda: progress(peers=[1, 1]), "peers"),
        (lambda: progress(peers="123"), "peers"),
        (lambda: progress(peers=[True]), "peers"),
        (lambda: Launch(members=(), leader=0, takeoff_at_s=1.0, stage_size=1, stage_interval_s=1.0), "members"),
        (lambda: Launch(members=(0, 1), leader=3, takeoff_at_s=1.0, stage_size=1, stage_interval_s=1.0), "leader"),
        (
            lambda: Launch(members=(0, 1), leader=0, takeoff_at_s=1.0, stage_size=0, stage_interval_s=1.0),
            "stage_size",
        ),
        (
            lambda: Launch(members=(0, 1), leader=0, takeoff_at_s=1.0, stage_size=1, stage_interval_s=-1.0),
            "stage_interval_s",
        ),
        (
            lambda: Launch(
                members=tuple(range(MAX_MEMBERS + 1)), leader=0, takeoff_at_s=1.0, stage_size=1, stage_interval_s=1.0
            ),
            "members",
        ),
    ],
)
def test_building_an_invalid_message_names_the_field(build, field):
    with pytest.raises(ControlMessageError, match=rf"\.{field} must be") as caught:
        build()
    assert caught.value.reason is ControlDropReason.BAD_FIELD


MALFORMED = [
    (b" " * (MAX_MESSAGE_BYTES + 1), ControlDropReason.OVERSIZED),
    (wire(pad="x" * MAX_MESSAGE_BYTES), ControlDropReason.OVERSIZED),
    (b"", ControlDropReason.NOT_JSON),
    (b"\xff\xfe garbage", ControlDropReason.NOT_JSON),
    (b"start now", ControlDropReason.NOT_JSON),
    (wire()[:-5], ControlDropReason.NOT_JSON),
    (b'{"v":4,"type":"go","start_at_s":NaN,"duration_s":1.0}', ControlDropReason.NOT_JSON),
    (b'{"v":4,"type":"go","start_at_s":1.0,"duration_s":Infinity}', ControlDropReason.NOT_JSON),
    (b'{"v":4,"type":"go","start_at_s":1.0,"start_at_s":2.0,"duration_s":1.0}', ControlDropReason.NOT_JSON),
    (b"[" * 1000, ControlDropReason.NOT_JSON),
    (b'["go", 1.0, 30.0]', ControlDropReason.NOT_AN_OBJECT),
    (b"12.5", ControlDropReason.NOT_AN_OBJECT),
    (wire(v=...), ControlDropReason.WRONG_VERSION),
    (wire(v=CONTROL_VERSION + 1), ControlDropReason.WRONG_VERSION),
    (wire(v=0), ControlDropReason.WRONG_VERSION),
    (wire(v=float(CONTROL_VERSION)), ControlDropReason.WRONG_VERSION),
    (wire(v=str(CONTROL_VERSION)), ControlDropReason.WRONG_VERSION),
    (wire(v=True), ControlDropReason.WRONG_VERSION),
    (wire(type=...), ControlDropReason.WRONG_TYPE),
    (wire("stop"), ControlDropReason.WRONG_TYPE),
    (wire("GO"), ControlDropReason.WRONG_TYPE),
    (wire(duration_s=...), ControlDropReason.MISSING_FIELD),
    (wire(start_at_s=..., duration_s=...), ControlDropReason.MISSING_FIELD),
    (wire(priority=1), ControlDropReason.UNKNOWN_FIELD),
    (wire(start_at_s="10.0"), ControlDropReason.BAD_FIELD),
    (wire(start_at_s=None), ControlDropReason.BAD_FIELD),
    (wire(start_at_s=True), ControlDropReason.BAD_FIELD),
    (wire(start_at_s=[10.0]), ControlDropReason.BAD_FIELD),
    (wire(start_at_s=10**400), ControlDropReason.BAD_FIELD),
    (wire(duration_s=-30.0), ControlDropReason.BAD_FIELD),
]


@pytest.mark.parametrize(("payload", "reason"), MALFORMED)
def test_every_malformed_go_is_refused_with_its_reason(payload, reason):
    with pytest.raises(ControlMessageError) as caught:
        decode(payload, Go)
    assert caught.value.reason is reason
    assert str(reason) in str(caught.value) and isinstance(caught.value, ValueError)


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b'{"v":4,"type":"ready","drone_id":1.5}', Ready),
        (b'{"v":4,"type":"ready","drone_id":"1"}', Ready),
        (b'{"v":4,"type":"ready","drone_id":false}', Ready),
        (b'{"v":4,"type":"ready","drone_id":2147483648}', Ready),
        (b'{"v":4,"type":"stop","reason":7,"emergency":false}', Stop),
        (b'{"v":4,"type":"stop","reason":"over","emergency":"yes"}', Stop),
        (encode(progress()).replace(b'"airborne":true', b'"airborne":1'), Progress),
        (encode(progress()).replace(b'"phase":"flying"', b'"phase":"Flying"'), Progress),
        (encode(progress()).replace(b'"leader":0', b'"leader":null'), Progress),
        (encode(progress()).replace(b'"waypoints_reached":1', b'"waypoints_reached":9'), Progress),
    ],
)
def test_wrong_typed_fields_are_refused(payload, kind):
    with pytest.raises(ControlMessageError) as caught:
        decode(payload, kind)
    assert caught.value.reason is ControlDropReason.BAD_FIELD


def test_another_schema_version_is_refused_naming_both():
    future = encode(Ready(drone_id=1)).replace(b'"v":4', b'"v":5')
    with pytest.raises(ControlMessageError, match=r"schema version 5, this receiver reads 4"):
        decode(future, Ready)


def test_a_drone_speaks_only_on_its_own_key():
    payload = encode(Ready(drone_id=2))
    assert decode(payload, Ready, key=ready_key(SWARM, 2)) == Ready(drone_id=2)
    for key in (ready_key(SWARM, 3), f"swarm/v1/{SWARM}/ready/02", f"swarm/v1/{SWARM}/ready/x"):
        with pytest.raises(ControlMessageError) as caught:
            decode(payload, Ready, key=key)
        assert caught.value.reason is ControlDropReason.KEY_MISMATCH


def test_encode_refuses_what_is_not_a_control_message():
    with pytest.raises(TypeError, match="not a control message"):
        encode({"type": "go"})


def test_drop_counts_by_reason():
    drops = DropCounts()
    for payload, _ in MALFORMED[:3]:
        with pytest.raises(ControlMessageError) as caught:
            decode(payload, Go)
        drops.count(caught.value)
    drops.count(KeyError("boom"))
    assert drops.counts() == {"oversized": 2, "not_json": 1, "internal": 1} and drops.total == 4
    assert "KeyError" in drops.last()["internal"]


def test_key_expressions():
    assert go_key("alpha") == "swarm/v1/alpha/go" and stop_key("alpha") == "swarm/v1/alpha/stop"
    assert ready_key("alpha", 3) == "swarm/v1/alpha/ready/3" and progress_key("alpha", 0) == "swarm/v1/alpha/progress/0"
    assert zenoh.KeyExpr(ready_selector("alpha")).intersects(zenoh.KeyExpr(ready_key("alpha", 7)))
    assert zenoh.KeyExpr(progress_selector("alpha")).intersects(zenoh.KeyExpr(progress_key("alpha", 7)))
    assert not zenoh.KeyExpr(progress_selector("alpha")).intersects(zenoh.KeyExpr(ready_key("alpha", 7)))
    for bad in ("", "a/b", "*", "al pha"):
        with pytest.raises(ValueError, match="swarm name"):
            go_key(bad)
    with pytest.raises(ValueError, match="drone_id"):
        ready_key("alpha", -1)


# ---------------------------------------------------------------- over real Zenoh sessions
@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_ports(1)[0]}"


@pytest.fixture
def station(endpoint) -> Iterator[GroundStation]:
    ground = GroundStation(endpoint, SWARM)
    yield ground
    ground.close()


def drone_clock() -> WallClock:
    """A clock of its own, unlike the ground's: 700 s behind it and 80 ppm fast."""
    return WallClock(offset_s=-700.0, drift_ppm=80.0)


def measure(drone: ControlLink) -> None:
    """Clock exchanges until the drone's estimate locks."""
    repeat_until(drone.exchange, lambda: drone.sync.locked)


@pytest.fixture
def link(station, endpoint) -> Iterator[ControlLink]:
    drone = ControlLink(SWARM, 1, endpoint, clock=drone_clock().now)
    yield drone
    drone.close()


def raw_session(listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> zenoh.Session:
    return zenoh.open(zenoh_config(listen, connect, lease_ms=500))


def test_the_ground_station_and_a_drone_exchange_every_message(station, link):
    repeat_until(link.announce_ready, lambda: station.snapshot()[0] == {1})
    sent = progress(drone_id=1, phase="ready")
    repeat_until(lambda: link.publish_progress(sent), lambda: station.snapshot()[1].get(1) == sent)
    measure(link)
    assert abs(link.sync.to_reference(link._clock()) - time.monotonic()) < 0.005  # the ground's clock, measured
    start_s = time.monotonic() + 2.0  # on the ground station's clock, the swarm's timebase
    repeat_until(lambda: station.go(start_s, 34.0), link.go.is_set)
    assert link.start_s == start_s  # every drone reads the same start, whatever its own clock
    repeat_until(lambda: station.stop("mission over", emergency=True), link.stop.is_set)
    assert link.stop_reason == "mission over" and link.emergency
    assert station.drops.total == 0 and link.drops.total == 0 and link.sync.refused() == {}


def test_garbage_from_a_drone_is_counted_and_dropped_by_the_ground_station(station, endpoint):
    faulty = raw_session(connect=(endpoint,))
    try:
        garbage = [
            (ready_key(SWARM, 5), b"\xff\xfe not json"),
            (ready_key(SWARM, 5), encode(Ready(drone_id=6))),  # speaks for another drone
            (progress_key(SWARM, 5), encode(progress(drone_id=5)).replace(b'"v":4', b'"v":9')),
            (progress_key(SWARM, 5), b"[" * 5000),
            (progress_key(SWARM, 5), encode(progress(drone_id=5)).replace(b"true", b"1")),
        ]

        def send_garbage() -> None:
            for key, payload in garbage:
                faulty.put(key, payload)

        expected = {"not_json", "key_mismatch", "wrong_version", "oversized", "bad_field"}
        repeat_until(send_garbage, lambda: set(station.drops.counts()) == expected)
        assert station.snapshot() == (set(), {})
        # the station still hears a valid drone afterwards
        valid = progress(drone_id=5)
        repeat_until(lambda: faulty.put(progress_key(SWARM, 5), encode(valid)), lambda: 5 in station.snapshot()[1])
        repeat_until(lambda: faulty.put(ready_key(SWARM, 5), encode(Ready(drone_id=5))),
                     lambda: station.snapshot()[0] == {5})  # fmt: skip
        assert station.snapshot()[1][5] == valid
    finally:
        faulty.close()


def test_garbage_from_the_ground_is_counted_and_a_garbled_stop_still_stops(endpoint):
    faulty_ground = raw_session(listen=(endpoint,))
    timebase = faulty_ground.declare_queryable(time_key(SWARM), answer_time)
    drone = ControlLink(SWARM, 1, endpoint, clock=drone_clock().now)
    try:
        bad_go = [b"go!", wire(v=CONTROL_VERSION + 1), wire(duration_s=0.0), wire("stop")]

        def send_bad_go() -> None:
            for payload in bad_go:
                faulty_ground.put(go_key(SWARM), payload)

        repeat_until(send_bad_go, lambda: drone.drops.counts().keys() >= {"not_json", "wrong_version", "bad_field"})
        assert not drone.go.is_set() and math.isnan(drone.start_s) and not drone.stop.is_set()
        go = encode(Go(start_at_s=time.monotonic() + 7.0, duration_s=3.0))
        faulty_ground.put(go_key(SWARM), go)  # before the drone's clock is measured: refused
        wait_for(lambda: "a go before" in drone.drops.last().get("bad_field", ""))
        measure(drone)
        repeat_until(lambda: faulty_ground.put(go_key(SWARM), go), drone.go.is_set)
        start_s = drone.start_s
        faulty_ground.put(go_key(SWARM), encode(Go(start_at_s=1.0, duration_s=3.0)))  # a later go moves nothing
        faulty_ground.put(stop_key(SWARM), b"\x00 stop?")
        wait_for(drone.stop.is_set)
        assert drone.stop_reason == "stop (unreadable message: not_json)" and not drone.emergency
        assert drone.start_s == start_s
        assert drone.drops.counts()["not_json"] >= 2
    finally:
        drone.close()
        timebase.undeclare()
        faulty_ground.close()


def answer_time(query: zenoh.Query) -> None:
    """The ground station's answer to a clock exchange, from a raw session."""
    received_s = time.monotonic()
    request = decode(query.payload.to_bytes(), TimeRequest)
    query.reply(query.key_expr, encode(TimeReply(request.nonce, received_s, time.monotonic())))


def test_a_go_whose_start_has_passed_starts_now_and_one_too_far_ahead_is_refused(station, link):
    measure(link)
    passed_s = time.monotonic() - 5.0
    repeat_until(lambda: station.go(passed_s, 34.0), link.go.is_set)
    assert link.start_s == passed_s  # already due: the loop starts at once, on the grid of the same timebase
    with pytest.raises(ValueError, match="ahead"):
        station.go(time.monotonic() + MAX_START_IN_S + 10.0, 34.0)


def test_drones_joined_as_clients_of_the_ground_stations_router_mesh_through_it(endpoint):
    """A fleet beyond a peer mesh: every drone keeps one link, to the ground station's router, and still hears
    every other drone, its liveliness included, and measures its clock and hears the launch through it."""
    from flightstack.peer import PeerLink, PeerState

    ground = GroundStation(endpoint, SWARM, router=True)
    links = [PeerLink(SWARM, k, zenoh_config((), (endpoint,), mode="client", lease_ms=500)) for k in range(3)]
    control = ControlLink(SWARM, 2, endpoint, clock=drone_clock().now, mode="client")
    try:
        for link in links:
            link.start()
        wait_for(lambda: all(link.alive_peers() >= {0, 1, 2} - {k} for k, link in enumerate(links)))

        def publish_all() -> None:
            for k, link in enumerate(links):
                link.publish(PeerState(k, 1.0 + k, 7, (float(k), 0.0, 1.0), (0.0, 0.0, 0.0)))

        repeat_until(publish_all, lambda: all(set(link.peers()) == {0, 1, 2} - {k} for k, link in enumerate(links)))
        assert links[0].peers()[2][0].position_m == (2.0, 0.0, 1.0)
        measure(control)
        launch = Launch((0, 1, 2), 0, ground.now() + 1.0, 2, 1.5)
        repeat_until(lambda: ground.launch(launch), control.launch.is_set)
        assert control.launch_order == launch and launch.takeoff_s(2) == launch.takeoff_at_s + 1.5
        links[1].close()  # a drone gone: the others see its liveliness go, through the router
        wait_for(lambda: 1 not in links[0].alive_peers() and 1 not in links[2].alive_peers())
    finally:
        control.close()
        for link in links:
            link.close()
        ground.close()


DRONE_PROCESS = """
import sys, time
from flightstack.onboard import ControlLink
link = ControlLink("test", 3, sys.argv[1], lease_ms=500)
print("up", flush=True)
time.sleep(60)
"""


def test_the_ground_station_sees_a_killed_drones_control_session_go_within_its_lease(station, endpoint):
    import signal
    import subprocess
    import sys

    drone = subprocess.Popen([sys.executable, "-c", DRONE_PROCESS, endpoint], stdout=subprocess.PIPE, text=True)
    try:
        assert drone.stdout is not None and drone.stdout.readline().strip() == "up"
        wait_for(lambda: 3 in station.present(), 10.0)
        assert station.gone_s(3) is None
        drone.send_signal(signal.SIGKILL)
        killed_s = station.now()
        wait_for(lambda: station.gone_s(3) is not None, 3.0)
        assert station.gone_s(3) - killed_s < 1.0  # the socket's close, or at most the 0.5 s lease
    finally:
        drone.kill()
        drone.wait()


def test_a_launch_naming_drones_outside_the_swarm_or_too_far_ahead_is_refused_and_a_good_one_kept(station, endpoint):
    drone = ControlLink(SWARM, 1, endpoint, clock=drone_clock().now, swarm_size=3)
    faulty_ground = raw_session((), (endpoint,))  # sends what the station refuses to
    try:
        measure(drone)
        now = station.now()
        outside = Launch((0, 1, 5), 0, now + 1.0, 1, 1.0)
        far = encode(Launch((0, 1), 0, now + 1.0, 1, MAX_START_IN_S))  # drone 1's take-off over a minute away
        repeat_until(lambda: (station.launch(outside), faulty_ground.put(launch_key(SWARM), far)),
                     lambda: drone.drops.counts().get("bad_field", 0) >= 2)  # fmt: skip
        assert not drone.launch.is_set()
        assert "swarm of 3" in json.dumps(drone.drops.last())
        good = Launch((1, 2), 2, now + 2.0, 2, 0.0)
        repeat_until(lambda: station.launch(good), drone.launch.is_set)
        assert drone.launch_order == good
        later = Launch((0, 1, 2), 0, now + 3.0, 1, 1.0)
        station.launch(later)
        time.sleep(0.2)
        assert drone.launch_order == good  # the first accepted launch stands
    finally:
        faulty_ground.close()
        drone.close()
