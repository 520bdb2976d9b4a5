"""A secured mesh (`zenoh_config(credentials=...)`: mutual TLS and deny-by-default access rules from
`flightstack keys init`) against intruders, real Zenoh sessions on loopback. Genuine drones exchange states
and liveliness; a stranger without a certificate, or with one from another CA, reaches nobody; the holder of
drone 2's certificate can speak as drone 2 only, never as drone 1 and never for the e-stop; the ground
station's e-stop lands everyone; a revoked drone is refused by nodes that load the new rules."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from flightstack.ground.keys import init_swarm, revoke_drone
from flightstack.peer import PeerLink, PeerState, encode, estop_key, state_key, zenoh_config
from flightstack.ports import free_ports
from tests.support import wait_for

SWARM = "sec"
LEASE_MS = 500
WAIT_S = 5.0


def state(drone_id: int, seq: int, position=(1.0, 2.0, 1.0)) -> PeerState:
    return PeerState(drone_id, float(seq), seq, position, (0.0, 0.0, 0.0), "follower")


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("sec") / "keys"
    init_swarm(folder, SWARM, 3)
    return folder


@pytest.fixture
def mesh(keys: Path) -> Iterator[tuple[list[PeerLink], list[str]]]:
    """Drones 0 and 1 on a secured mesh (1 connects to 0); returns their links and endpoints."""
    endpoints = [f"tls/127.0.0.1:{port}" for port in free_ports(2)]
    links = [
        PeerLink(
            SWARM, i, zenoh_config([endpoints[i]], endpoints[:i], lease_ms=LEASE_MS, credentials=keys / f"drone_{i}")
        )
        for i in range(2)
    ]
    for link in links:
        link.start()
    try:
        wait_for(lambda: 1 in links[0].alive_peers() and 0 in links[1].alive_peers())
        yield links, endpoints
    finally:
        for link in links:
            link.close()


def session(endpoint: str, credentials: Path | None) -> zenoh.Session:
    """An intruder's session, connecting to `endpoint` with `credentials` (None: no certificate at all)."""
    if credentials is None:
        config = zenoh_config((), (endpoint,), lease_ms=LEASE_MS)  # plain: it has no certificate to offer
    else:
        config = zenoh_config((), (endpoint,), lease_ms=LEASE_MS, credentials=credentials)
    return zenoh.open(config)


def test_genuine_drones_hear_each_other(mesh) -> None:
    (first, second), _ = mesh
    second.publish(state(1, 1))
    first.publish(state(0, 1))
    wait_for(lambda: 1 in first.peers() and 0 in second.peers())
    assert first.peers()[1][0] == state(1, 1) and first.drops() == {}


def test_a_stranger_without_a_certificate_reaches_nobody(mesh) -> None:
    (first, second), endpoints = mesh
    for endpoint in (endpoints[0], endpoints[0].replace("tls/", "tcp/")):
        intruder = session(endpoint, None)
        try:
            for k in range(20):
                intruder.put(estop_key(SWARM), b"stop everything")
                intruder.put(state_key(SWARM, 1), encode(state(1, 10_000 + k, position=(9.0, 9.0, 9.0))))
                time.sleep(0.02)
        finally:
            intruder.close()
    second.publish(state(1, 5))  # a genuine state still gets through, and nothing forged ever did
    wait_for(lambda: first.peers().get(1, (None,))[0] == state(1, 5))
    assert not first.estop_requested and not second.estop_requested
    assert first.received == 1 and first.drops() == {}  # the forgeries never reached the receiver at all


def test_a_certificate_from_another_ca_is_refused(mesh, tmp_path: Path) -> None:
    (first, _), endpoints = mesh
    init_swarm(tmp_path / "other", SWARM, 3)  # same swarm name and drone names, another authority
    intruder = session(endpoints[0], tmp_path / "other" / "drone_1")
    try:
        for k in range(20):
            intruder.put(estop_key(SWARM), b"stop")
            intruder.put(state_key(SWARM, 1), encode(state(1, k + 1)))
            time.sleep(0.02)
    finally:
        intruder.close()
    assert not first.estop_requested and 1 not in first.peers()


def test_drone_2s_certificate_speaks_as_drone_2_only(mesh, keys: Path) -> None:
    (first, second), endpoints = mesh
    second.publish(state(1, 1))
    wait_for(lambda: 1 in first.peers())
    rogue = session(endpoints[0], keys / "drone_2")
    try:
        deadline = time.monotonic() + 3.0
        k = 0
        while 2 not in first.peers() and time.monotonic() < deadline:  # its own state is allowed ...
            k += 1
            rogue.put(state_key(SWARM, 2), encode(state(2, k)))
            rogue.put(state_key(SWARM, 1), encode(state(1, 1000 + k, position=(9.0, 9.0, 9.0))))  # ... not drone 1's
            rogue.put(estop_key(SWARM), b"stop")  # ... nor the e-stop
            time.sleep(0.02)
        assert 2 in first.peers()
    finally:
        rogue.close()
    assert first.peers()[1][0] == state(1, 1)  # drone 1's genuine state stands, never the forgery
    assert not first.estop_requested and not second.estop_requested


def test_the_ground_stations_estop_reaches_every_drone(mesh, keys: Path) -> None:
    (first, second), endpoints = mesh
    ground = session(endpoints[0], keys / "ground")
    try:
        deadline = time.monotonic() + WAIT_S
        while not (first.estop_requested and second.estop_requested) and time.monotonic() < deadline:
            ground.put(estop_key(SWARM), b"operator")
            time.sleep(0.05)
    finally:
        ground.close()
    assert first.estop_requested and second.estop_requested and first.estop_reason == "operator"


def test_a_revoked_drone_is_refused_by_a_node_with_the_new_rules(keys: Path, tmp_path: Path) -> None:
    folder = tmp_path / "keys"
    shutil.copytree(keys, folder)
    revoke_drone(folder, 2)
    assert "drone-2" not in {s["id"] for s in json.loads((folder / "drone_0" / "access.json").read_text())["subjects"]}
    endpoint = f"tls/127.0.0.1:{free_ports(1)[0]}"
    link = PeerLink(SWARM, 0, zenoh_config([endpoint], [], lease_ms=LEASE_MS, credentials=folder / "drone_0"))
    link.start()
    revoked = session(endpoint, folder / "drone_2")  # the revoked drone still holds a valid certificate
    genuine = session(endpoint, folder / "drone_1")
    try:
        for k in range(1, 40):
            revoked.put(state_key(SWARM, 2), encode(state(2, k)))
            genuine.put(state_key(SWARM, 1), encode(state(1, k)))
            time.sleep(0.02)
        wait_for(lambda: 1 in link.peers())
        assert 2 not in link.peers()
    finally:
        revoked.close()
        genuine.close()
        link.close()
