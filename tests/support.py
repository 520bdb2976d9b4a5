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


def wait_for_sitl(journal: Path, sitl, timeout_s: float = 60.0) -> None:
    """Until a SITL process (a `flightstack.ground.processes.Child` run with `--out`) serves: its ground-truth
    journal has its first tick. A slow start (imports on a busy host) would otherwise fail a preflight."""
    import pytest

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not sitl.running:
            pytest.fail(f"the SITL ended ({sitl.returncode}) before serving:\n{sitl.tail(20)}")
        try:
            if journal.read_text().count("\n") >= 2:
                return
        except OSError:
            pass
        time.sleep(0.1)
    pytest.fail(f"the SITL did not serve within {timeout_s} s:\n{sitl.tail(20)}")
