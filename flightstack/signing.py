"""MAVLink 2 signing for a client that does not sign (MAVSDK 4): a relay between it, on this computer, and
the vehicle. The standard library alone: the drone side has no MAVLink dialect package.

    vehicle (signs, refuses unsigned)  <-UDP->  SigningRelay  <-UDP, loopback->  MAVSDK (udpin://127.0.0.1:P)

The relay runs in a process of its own (`python -m flightstack.signing`, started by the onboard process), so
that hashing hundreds of frames a second never takes the control loop's thread or its interpreter lock.

From the vehicle, a frame is passed on only if it is signed with the vehicle's key and its timestamp is
newer than the last one of its stream (link id, system, component); its signature is then stripped.
Towards the vehicle, every MAVLink 2 frame is signed (link id `link_id`, a strictly increasing timestamp);
MAVLink 1 frames cannot carry a signature and are dropped. `RelayStats` counts each kind of refusal.

A signature is the first 6 bytes of SHA-256(key + header + payload + CRC + link id + timestamp), after the
signed flag (incompat flag 0x01) is set in the header; the CRC covers that flag, so setting or clearing it
changes the CRC. The CRC (X.25 / MCRF4XX, seeded with the message's CRC_EXTRA) is affine in its input, so
the change of one header bit changes it by a constant that depends only on the frame's length:
`_flag_delta` adds it without knowing the message or its CRC_EXTRA, so the relay needs no dialect.

Timestamps are 10 us units since 2015-01-01 UTC, the protocol's: the first one sent is the wall clock's, and
a receiver accepts a new stream only within a minute of its own newest timestamp (so the two computers'
clocks must agree to a minute, as with PX4).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import re
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

STX_V2, STX_V1 = 0xFD, 0xFE
SIGNED = 0x01
HEADER = 10
SIGNATURE = 13
EPOCH_S = 1420070400  # 2015-01-01 UTC
NEW_STREAM_WINDOW = 60 * 100_000  # a new stream's timestamp may lie at most a minute behind the newest seen


def timestamp_now() -> int:
    """The wall clock as a signing timestamp: 10 us units since 2015-01-01 UTC."""
    return int(max(time.time() - EPOCH_S, 0.0) * 100_000)


def _crc(data: bytes, crc: int = 0xFFFF) -> int:
    for byte in data:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def _flag_delta(length: int) -> int:
    """What setting (or clearing) the signed flag does to the CRC of a frame with `length` payload bytes:
    the CRC runs over 9 header bytes, the payload and the CRC_EXTRA byte, the flag is bit 0 of the second."""
    n = 9 + length + 1
    flipped = bytearray(n)
    flipped[1] = SIGNED
    return _crc(bytes(flipped), 0) ^ _crc(bytes(n), 0)


_DELTAS = [_flag_delta(n) for n in range(256)]


def read_key(path: str | Path) -> bytes:
    """A 32-byte signing key from its file (64 hex digits, `flightstack keys init` writes one per drone)."""
    text = Path(path).read_text().strip()
    if not re.fullmatch(r"[0-9a-fA-F]{64}", text):
        raise ValueError(f"{path}: a MAVLink signing key is 32 bytes written as 64 hex digits")
    return bytes.fromhex(text)


def frames(datagram: bytes) -> tuple[list[bytes], int]:
    """The MAVLink frames of a datagram (v2 with their signature, v1), and how many bytes were garbage."""
    out, at, garbage = [], 0, 0
    while at < len(datagram):
        stx = datagram[at]
        if stx == STX_V2 and at + HEADER <= len(datagram):
            size = HEADER + datagram[at + 1] + 2 + (SIGNATURE if datagram[at + 2] & SIGNED else 0)
        elif stx == STX_V1 and at + 6 <= len(datagram):
            size = 6 + datagram[at + 1] + 2
        else:
            at, garbage = at + 1, garbage + 1
            continue
        if at + size > len(datagram):
            garbage += len(datagram) - at
            break
        out.append(datagram[at : at + size])
        at += size
    return out, garbage


class Signer:
    """Signs frames for one link (`link_id`) with `key`, with strictly increasing timestamps."""

    def __init__(self, key: bytes, link_id: int) -> None:
        if len(key) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id must be in [0, 255], got {link_id}")
        self.key, self.link_id = key, link_id
        self.timestamp = 0

    def sign(self, frame: bytes) -> bytes:
        """An unsigned MAVLink 2 frame, signed; ValueError for anything else."""
        if frame[0] != STX_V2 or frame[2] & SIGNED or len(frame) != HEADER + frame[1] + 2:
            raise ValueError("only an unsigned MAVLink 2 frame can be signed")
        self.timestamp = max(timestamp_now(), self.timestamp + 1)
        body = bytearray(frame)
        body[2] |= SIGNED
        crc = struct.unpack_from("<H", body, len(body) - 2)[0] ^ _DELTAS[frame[1]]
        struct.pack_into("<H", body, len(body) - 2, crc)
        body += bytes([self.link_id]) + self.timestamp.to_bytes(6, "little")
        return bytes(body) + hashlib.sha256(self.key + body).digest()[:6]


@dataclass
class Verifier:
    """Checks signed frames against `key`, refusing replays per stream (link id, system, component)."""

    key: bytes
    newest: int = 0
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def verify(self, frame: bytes) -> tuple[bytes | None, str]:
        """The frame with its signature stripped, or None and why it was refused."""
        if frame[0] != STX_V2:
            return None, "mavlink1"
        if not frame[2] & SIGNED:
            return None, "unsigned"
        body, signature = frame[:-6], frame[-6:]
        if hashlib.sha256(self.key + body).digest()[:6] != signature:
            return None, "bad_signature"
        link_id, timestamp = frame[-13], int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if (last is not None and timestamp <= last) or (last is None and timestamp + NEW_STREAM_WINDOW < self.newest):
            return None, "replayed"
        self.streams[stream] = timestamp
        self.newest = max(self.newest, timestamp)
        plain = bytearray(frame[:-SIGNATURE])
        plain[2] &= ~SIGNED
        crc = struct.unpack_from("<H", plain, len(plain) - 2)[0] ^ _DELTAS[frame[1]]
        struct.pack_into("<H", plain, len(plain) - 2, crc)
        return bytes(plain), ""


@dataclass
class RelayStats:
    to_vehicle: int = 0
    to_client: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    """Frames not passed on, by reason: unsigned, bad_signature, replayed, mavlink1 (either way), garbage
    (bytes), foreign (datagrams from neither the vehicle nor the client)."""

    def refuse(self, reason: str, count: int = 1) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + count


class SigningRelay:
    """The relay of the module docstring, on the running event loop. `listen` is where the vehicle sends
    (the port MAVSDK would have listened on); `start()` returns the local port MAVSDK connects to
    (udpin://127.0.0.1:PORT). The vehicle's address is the first sender whose frame verifies; the client's
    is the first sender on the loopback side."""

    def __init__(self, key: bytes, listen: tuple[str, int], link_id: int = 0, client_port: int = 0) -> None:
        self.signer, self.verifier = Signer(key, link_id), Verifier(key)
        self.listen = listen
        self.stats = RelayStats()
        self.vehicle: tuple[str, int] | None = None
        self.client: tuple[str, int] | None = None
        self.client_port = client_port
        self._outer: asyncio.DatagramTransport | None = None
        self._inner: asyncio.DatagramTransport | None = None

    async def start(self) -> int:
        loop = asyncio.get_running_loop()
        self._outer, _ = await loop.create_datagram_endpoint(lambda: _Side(self._from_vehicle), local_addr=self.listen)
        # MAVSDK listens on this port (udpin); the relay sends to it from an ephemeral port of its own
        self.client_port = self.client_port or _free_udp_port()
        self._inner, _ = await loop.create_datagram_endpoint(
            lambda: _Side(self._from_client), local_addr=("127.0.0.1", 0)
        )
        return self.client_port

    def _from_vehicle(self, data: bytes, sender: tuple[str, int]) -> None:
        if self.vehicle is not None and sender != self.vehicle:
            self.stats.refuse("foreign")
            return
        passed, (found, garbage) = [], frames(data)
        if garbage:
            self.stats.refuse("garbage", garbage)
        for frame in found:
            plain, why = self.verifier.verify(frame)
            if plain is None:
                self.stats.refuse(why)
                continue
            passed.append(plain)
        if passed and self._inner is not None:
            self.vehicle = self.vehicle or sender
            self._inner.sendto(b"".join(passed), ("127.0.0.1", self.client_port))
            self.stats.to_client += len(passed)

    def _from_client(self, data: bytes, sender: tuple[str, int]) -> None:
        if sender[0] != "127.0.0.1" or (self.client is not None and sender != self.client):
            self.stats.refuse("foreign")
            return
        self.client = sender
        signed, (found, garbage) = [], frames(data)
        if garbage:
            self.stats.refuse("garbage", garbage)
        for frame in found:
            if frame[0] != STX_V2 or frame[2] & SIGNED:
                self.stats.refuse("mavlink1" if frame[0] != STX_V2 else "client_signed")
                continue
            signed.append(self.signer.sign(frame))
        if signed and self.vehicle is not None and self._outer is not None:
            self._outer.sendto(b"".join(signed), self.vehicle)
            self.stats.to_vehicle += len(signed)

    def close(self) -> None:
        for transport in (self._outer, self._inner):
            if transport is not None:
                transport.close()
        self._outer = self._inner = None


class _Side(asyncio.DatagramProtocol):
    def __init__(self, handle) -> None:
        self.handle = handle

    def datagram_received(self, data: bytes, addr) -> None:
        with contextlib.suppress(Exception):  # one bad datagram never ends the relay
            self.handle(data, addr[:2])

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable: the other side is not up yet
        pass


def _free_udp_port() -> int:
    from .ports import free_ports

    return free_ports(1, "udp")[0]


STATS_EVERY_S = 0.5


def main(argv: list[str] | None = None) -> int:
    """`python -m flightstack.signing --key FILE --listen HOST:PORT --client-port P --stats FILE`: the relay
    in a process of its own. Prints "ready" once bound; writes its `RelayStats` as JSON to --stats twice a
    second and at the end; ends on SIGTERM or SIGINT, or when the process that started it is gone."""
    import argparse
    import dataclasses
    import json
    import os
    import signal
    import sys

    parser = argparse.ArgumentParser(prog="python -m flightstack.signing", description=__doc__.split("\n")[0])
    parser.add_argument("--key", type=Path, required=True, help="the vehicle's signing key (64 hex digits)")
    parser.add_argument("--listen", required=True, help="HOST:PORT where the vehicle sends")
    parser.add_argument("--client-port", type=int, required=True, help="the loopback port MAVSDK listens on")
    parser.add_argument("--stats", type=Path, required=True, help="where to write the counters (JSON)")
    args = parser.parse_args(argv)
    host, _, port = args.listen.rpartition(":")
    try:
        key = read_key(args.key)
        listen = (host, int(port))
    except (OSError, ValueError) as exc:
        print(f"flightstack.signing: {exc}", file=sys.stderr)
        return 2
    parent = os.getppid()

    def save(relay: SigningRelay) -> None:
        temporary = args.stats.with_name(args.stats.name + ".tmp")
        temporary.write_text(json.dumps(dataclasses.asdict(relay.stats)))
        os.replace(temporary, args.stats)

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for number in (signal.SIGTERM, signal.SIGINT):  # before "ready": a stop right after it ends cleanly
            loop.add_signal_handler(number, stop.set)
        relay = SigningRelay(key, listen, client_port=args.client_port)
        await relay.start()
        print("ready", flush=True)
        try:
            while not stop.is_set() and os.getppid() == parent:
                save(relay)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), STATS_EVERY_S)
        finally:
            relay.close()
            save(relay)

    try:
        asyncio.run(serve())
    except OSError as exc:  # the port is taken
        print(f"flightstack.signing: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        return 1
    return 0


__all__ = ["RelayStats", "Signer", "SigningRelay", "Verifier", "frames", "main", "read_key", "timestamp_now"]

if __name__ == "__main__":
    raise SystemExit(main())
