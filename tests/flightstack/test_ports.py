"""Free ports: distinct, bindable, and outside the kernel's ephemeral range, where other processes' outgoing
connections would take them before they are bound."""

from __future__ import annotations

import socket
from pathlib import Path

from flightstack.ports import free_ports, free_udp_range


def _ephemeral() -> tuple[int, int]:
    low, high = (int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    return low, high


def test_ports_are_distinct_bindable_and_outside_the_ephemeral_range():
    low, high = _ephemeral()
    for kind, sock_type in (("tcp", socket.SOCK_STREAM), ("udp", socket.SOCK_DGRAM)):
        ports = free_ports(40, kind)
        assert len(set(ports)) == 40
        assert all(not low <= p <= high for p in ports), (low, high, ports)
        for port in ports:
            with socket.socket(socket.AF_INET, sock_type) as sock:
                sock.bind(("127.0.0.1", port))


def test_a_udp_range_is_consecutive_and_free():
    low, high = _ephemeral()
    base = free_udp_range(12)
    assert not low <= base <= high and not low <= base + 11 <= high
    socks = []
    try:
        for port in range(base, base + 12):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(sock)
            sock.bind(("0.0.0.0", port))
    finally:
        for sock in socks:
            sock.close()
