"""Free loopback ports chosen at run time: Zenoh endpoints (TCP) and MAVLink links (UDP) of local swarms,
tests and benchmarks. A port is free when chosen; another process may still take it before it is bound,
so callers bind soon after.

Ports are drawn at random below the kernel's ephemeral range (`/proc/sys/net/ipv4/ip_local_port_range`),
not from it: the outgoing connections of every process on the machine take their ports from that range,
so a port chosen there can be gone by the time it is bound (tests running side by side made that happen).
Drawn at random, two processes choosing at once rarely pick the same port.
"""

from __future__ import annotations

import random
import socket
from pathlib import Path

_KINDS = {"tcp": socket.SOCK_STREAM, "udp": socket.SOCK_DGRAM}
LOWEST_PORT = 10000  # below: well-known and registered services
_random = random.SystemRandom()


def _pool() -> tuple[int, int]:
    """[low, high) of the ports drawn from: LOWEST_PORT up to the ephemeral range, or above it if that
    leaves too few."""
    try:
        low, high = (int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        low, high = 32768, 60999  # Linux's default
    if low - LOWEST_PORT >= 4000:
        return LOWEST_PORT, low
    if 65535 - high >= 4000:
        return high + 1, 65536
    return LOWEST_PORT, 65536  # no room outside it: anywhere, bound to check


def _bindable(port: int, kind: str, host: str = "127.0.0.1") -> socket.socket | None:
    probe = socket.socket(socket.AF_INET, _KINDS[kind])
    try:
        probe.bind((host, port))
        return probe
    except OSError:
        probe.close()
        return None


def free_ports(count: int, kind: str = "tcp") -> list[int]:
    """`count` distinct loopback ports of this kind ("tcp" or "udp"), all held open until all are chosen."""
    low, high = _pool()
    probes: list[socket.socket] = []
    try:
        for _ in range(count * 50):
            if len(probes) == count:
                break
            port = _random.randrange(low, high)
            if any(p.getsockname()[1] == port for p in probes):
                continue
            probe = _bindable(port, kind)
            if probe is not None:
                probes.append(probe)
        if len(probes) < count:
            raise OSError(f"no {count} free {kind.upper()} ports found in [{low}, {high})")
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def free_udp_range(count: int, attempts: int = 50) -> int:
    """A base port b with b .. b + count - 1 all free for UDP (the SITL's offboard links use base + i)."""
    low, high = _pool()
    for _ in range(attempts):
        base = _random.randrange(low, high - count)
        probes = []
        try:
            for port in range(base, base + count):
                probe = _bindable(port, "udp", "0.0.0.0")
                if probe is None:
                    break
                probes.append(probe)
            if len(probes) == count:
                return base
        finally:
            for probe in probes:
                probe.close()
    raise OSError(f"no {count} consecutive free UDP ports found in {attempts} attempts")
