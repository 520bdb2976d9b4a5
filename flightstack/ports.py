"""Free loopback ports chosen at run time: Zenoh endpoints (TCP) and MAVLink links (UDP) of local swarms,
tests and benchmarks. A port is free when chosen; another process may still take it before it is bound,
so callers bind soon after."""

from __future__ import annotations

import socket

_KINDS = {"tcp": socket.SOCK_STREAM, "udp": socket.SOCK_DGRAM}


def free_ports(count: int, kind: str = "tcp") -> list[int]:
    """`count` distinct loopback ports of this kind ("tcp" or "udp"), all held open until all are chosen."""
    probes = []
    try:
        for _ in range(count):
            probe = socket.socket(socket.AF_INET, _KINDS[kind])
            probes.append(probe)
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def free_udp_range(count: int, attempts: int = 50) -> int:
    """A base port b with b .. b + count - 1 all free for UDP (the SITL's offboard links use base + i)."""
    for _ in range(attempts):
        (base,) = free_ports(1, "udp")
        if base + count > 65535:
            continue
        probes = []
        try:
            for port in range(base, base + count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                probes.append(sock)
                sock.bind(("0.0.0.0", port))
            return base
        except OSError:
            continue
        finally:
            for sock in probes:
                sock.close()
    raise OSError(f"no {count} consecutive free UDP ports found in {attempts} attempts")
