"""Helpers shared by the tests that run real services (SITL vehicles, MAVSDK, Zenoh) on loopback."""

from __future__ import annotations

import asyncio
import socket
import time


def free_udp_ports(count: int) -> list[int]:
    """Distinct free UDP ports on loopback, chosen at run time (held open together, so they differ)."""
    probes = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    try:
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


async def wait_until(read, accept, timeout_s: float, what: str):
    """Poll an async getter until `accept(value)`; fail naming `what` and the last value after timeout_s."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = await read()
        if accept(value):
            return value
        await asyncio.sleep(0.05)
    raise AssertionError(f"{what}: not reached within {timeout_s} s, last value {value}")
