"""`flightstack.signing`, the MAVLink 2 signing relay the drone side puts between MAVSDK and a signing
vehicle, checked against pymavlink's own signing: what it signs, pymavlink accepts; what it strips, pymavlink
parses; unsigned, wrongly signed, replayed and MAVLink 1 frames are refused; over real UDP sockets, the
relay passes a signing SITL vehicle's heartbeats to a client and signs the client's commands, and a stranger
who sends to the relay's vehicle side is ignored."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.signing import Signer, SigningRelay, Verifier, frames, read_key
from sim_bullet.sitl import SitlConfig, SitlServer
from sim_bullet.sitl.vehicle import enable_signing
from tests.support import free_udp_ports

KEY = bytes(range(32))


def signed_by_pymavlink(message, key: bytes = KEY, sysid: int = 1) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    enable_signing(mav, key, 0)
    return message.pack(mav)


def plain(message, sysid: int = 245) -> bytes:
    return message.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=190))


def parse(data: bytes, key: bytes | None = None) -> list:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    if key is not None:
        enable_signing(mav, key, 0)
    return [m for m in mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


ARM = mavlink2.MAVLink(None).command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
HEARTBEAT = mavlink2.MAVLink(None).heartbeat_encode(2, 12, 0, 0, 0)


def test_what_the_signer_signs_pymavlink_accepts_and_each_timestamp_is_newer() -> None:
    signer = Signer(KEY, link_id=4)
    first, second = signer.sign(plain(ARM)), signer.sign(plain(ARM))
    assert [m.get_type() for m in parse(first + second, KEY)] == ["COMMAND_LONG", "COMMAND_LONG"]
    assert first[-13] == 4 and int.from_bytes(second[-12:-6], "little") > int.from_bytes(first[-12:-6], "little")
    assert parse(first, bytes(32)) == []  # another key does not verify it
    with pytest.raises(ValueError, match="unsigned MAVLink 2"):
        signer.sign(first)


def test_the_verifier_strips_good_frames_and_refuses_the_rest() -> None:
    verifier = Verifier(KEY)
    good = signed_by_pymavlink(HEARTBEAT)
    stripped, why = verifier.verify(good)
    assert why == "" and [m.get_type() for m in parse(stripped)] == ["HEARTBEAT"] and not stripped[2] & 1
    assert verifier.verify(good) == (None, "replayed")
    assert verifier.verify(plain(HEARTBEAT)) == (None, "unsigned")
    assert verifier.verify(signed_by_pymavlink(HEARTBEAT, key=bytes(32))) == (None, "bad_signature")
    v1 = HEARTBEAT.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1), force_mavlink1=True)
    assert verifier.verify(v1) == (None, "mavlink1")
    tampered = bytearray(signed_by_pymavlink(HEARTBEAT))
    tampered[12] ^= 0x01  # one payload bit
    assert verifier.verify(bytes(tampered)) == (None, "bad_signature")


def test_a_datagram_splits_into_its_frames_and_garbage_is_counted() -> None:
    one, two = plain(ARM), signed_by_pymavlink(HEARTBEAT)
    found, garbage = frames(b"\x00\x01" + one + two + b"\xfd\x20")
    assert found == [one, two] and garbage == 4


def test_a_key_file_must_hold_64_hex_digits(tmp_path) -> None:
    path = tmp_path / "mavlink.key"
    path.write_text(KEY.hex() + "\n")
    assert read_key(path) == KEY
    path.write_text("abc")
    with pytest.raises(ValueError, match="64 hex digits"):
        read_key(path)


def test_the_relay_carries_a_signing_vehicle_and_ignores_a_stranger() -> None:
    (vehicle_side,) = free_udp_ports(1)
    config = SitlConfig(
        offboard_ports=(vehicle_side,),
        gcs_port=None,
        scenario_overrides={"arena.obstacles": None},
        signing_keys={0: KEY},
    )

    async def scenario(server: SitlServer) -> dict:
        relay = SigningRelay(KEY, ("127.0.0.1", vehicle_side))
        port = await relay.start()
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # an unsigned client, as MAVSDK is
        client.bind(("127.0.0.1", port))
        client.setblocking(False)
        loop = asyncio.get_running_loop()
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            heartbeats, acks = 0, []
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not acks:
                try:
                    data, relay_inner = client.recvfrom(65535)
                except BlockingIOError:
                    await asyncio.sleep(0.01)
                    continue
                messages = parse(data)
                heartbeats += sum(m.get_type() == "HEARTBEAT" for m in messages)
                acks += [m for m in messages if m.get_type() == "COMMAND_ACK"]
                if heartbeats:
                    await loop.sock_sendto(client, plain(ARM), relay_inner)  # the relay signs it
                    stranger.sendto(signed_by_pymavlink(HEARTBEAT, key=bytes(32)), ("127.0.0.1", vehicle_side))
            return {"heartbeats": heartbeats, "acks": acks, "stats": relay.stats}
        finally:
            client.close()
            stranger.close()
            relay.close()

    with SitlServer(config) as server:
        server.start()
        out = asyncio.run(scenario(server))
        armed = server.vehicles[0].commander.armed
    assert out["heartbeats"] >= 1 and out["acks"] and out["acks"][0].result == mavlink2.MAV_RESULT_ACCEPTED
    assert armed  # the unsigned client's arm reached the vehicle signed
    assert out["stats"].to_vehicle >= 1 and out["stats"].refused.get("foreign", 0) >= 1


def test_the_relay_process_refuses_a_bad_key_and_runs_until_told_to_stop(tmp_path) -> None:
    import json
    import subprocess
    import sys

    from tests.support import REPO

    bad = tmp_path / "bad.key"
    bad.write_text("not a key")
    stats = tmp_path / "relay.json"
    command = [sys.executable, "-m", "flightstack.signing", "--listen", "127.0.0.1:0", "--client-port", "0"]
    refused = subprocess.run([*command, "--key", str(bad), "--stats", str(stats)], capture_output=True, text=True,
                             cwd=REPO, timeout=30)  # fmt: skip
    assert refused.returncode == 2 and "64 hex digits" in refused.stderr
    good = tmp_path / "good.key"
    good.write_text(KEY.hex())
    process = subprocess.Popen([*command, "--key", str(good), "--stats", str(stats)], stdout=subprocess.PIPE, text=True,
                               cwd=REPO)  # fmt: skip
    try:
        assert process.stdout is not None and process.stdout.readline().strip() == "ready"
        process.terminate()
        assert process.wait(timeout=10) == 0
    finally:
        process.kill()
    assert json.loads(stats.read_text()) == {"to_vehicle": 0, "to_client": 0, "refused": {}}
