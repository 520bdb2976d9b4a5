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


def wait_for(condition, timeout_s: float = 5.0, poll_s: float = 0.01):
    """Poll until condition() is truthy and return its value; fail the test after timeout_s."""
    import pytest

    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        if time.monotonic() > deadline:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)
    return value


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
