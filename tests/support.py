"""Helpers shared by the tests that run real services (SITL vehicles, MAVSDK, Zenoh) on loopback."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from flightstack.ports import free_ports

REPO = Path(__file__).resolve().parents[1]
"""The repository's root folder."""


def free_udp_ports(count: int) -> list[int]:
    return free_ports(count, "udp")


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
