"""A raw MAVLink ground station for the SITL tests: a UDP socket and pymavlink, for what MAVSDK cannot be made
to send (garbage, nonsense fields, other system ids, floods)."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Iterator

from pymavlink.dialects.v20 import common as mavlink2

from sim_bullet.sitl import SitlConfig, SitlServer


class RawClient:
    """A ground station made of a UDP socket and pymavlink, for what MAVSDK cannot be made to send."""

    def __init__(self, sysid: int = 255) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.vehicle: tuple[str, int] | None = None
        self.received: list = []  # everything, in order
        self.inbox: list = []  # not yet taken by wait_for

    def pump(self, seconds: float) -> list:
        """Receive for `seconds`; returns the messages (also kept in `received` and `inbox`)."""
        got = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                data, sender = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.vehicle = sender
            got += [m for m in (self.parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        self.received += got
        self.inbox += got
        return got

    def drain(self) -> list[tuple[float, object]]:
        """Whatever has arrived, without waiting: (arrival time, message) pairs (also kept in `received`)."""
        got = []
        self.sock.setblocking(False)
        try:
            while True:
                try:
                    data, sender = self.sock.recvfrom(65535)
                except BlockingIOError:
                    break
                self.vehicle = sender
                now = time.monotonic()
                got += [(now, m) for m in (self.parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        finally:
            self.sock.settimeout(0.05)
        self.received += [m for _, m in got]
        return got

    def wait_for(self, accept, timeout_s: float = 3.0):
        """The first message in the inbox that `accept`s, waiting up to timeout_s for it."""
        deadline = time.monotonic() + timeout_s
        while True:
            for i, message in enumerate(self.inbox):
                if accept(message):
                    del self.inbox[: i + 1]
                    return message
            self.inbox.clear()
            if time.monotonic() >= deadline:
                raise AssertionError(f"no matching message within {timeout_s} s")
            self.pump(0.05)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.vehicle)

    def send(self, message) -> None:
        self.send_raw(message.pack(self.mav))

    def command(self, command: int, *params: float, timeout_s: float = 2.0):
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s)

    def close(self) -> None:
        self.sock.close()


@contextlib.contextmanager
def running_vehicle(overrides: dict) -> Iterator[tuple[SitlServer, RawClient]]:
    client = RawClient()
    config = SitlConfig(offboard_ports=(client.port,), gcs_port=None, scenario_overrides=overrides, params={})
    server = SitlServer(config)
    server.start()
    try:
        client.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        yield server, client
    finally:
        client.close()
        server.close()
