"""What every measurement of the bench shares: the control rate and warm-up, the loopback Zenoh mesh, and
how timing samples become percentiles, over all samples and over those no host pause overlapped.

A set of samples can be empty: a swarm whose states never arrived, a process that failed, a probe that got
nothing. Its percentiles are then None and `reason` says why, so that a row that could not measure is
reported as such (in the JSON, the table and the progress line) instead of breaking the run.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence

import numpy as np

from ..peer import PeerLink, zenoh_config
from ..ports import free_ports
from .hostprobe import overlapping

RATE_HZ = 50.0
WARMUP_S = 0.5  # swarm runs: ticks before this are not recorded (routes, tracks and caches settle)
GEOFENCE_M = (-5.0, 5.0, -5.0, 5.0)
SWARM = "bench"
LINK_WAIT_S = 10.0

Pauses = Callable[[], np.ndarray]
"""The host pauses recorded so far, (n, 2) [start, end] rows on time.monotonic (`PauseProbe.pauses`)."""
Timelines = dict[str, np.ndarray]
"""Where a measurement leaves its samples for the plot: name -> (n, 2) rows [end, length] of each sample's
interval (a wake-up and its lateness, a use and the state's age), seconds on time.monotonic."""


def no_samples(reason: str) -> dict:
    """The percentiles of an empty set of samples, with why it is empty."""
    return {"count": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "mean_ms": None, "reason": reason}


def percentiles_ms(samples_s: Sequence[float] | np.ndarray, empty: str = "no samples") -> dict:
    """count, p50, p99, max and mean of durations given in seconds, reported in milliseconds; no samples:
    `no_samples(empty)` (None values keep the JSON JSON, the reason says why)."""
    values = np.asarray(samples_s, dtype=float) * 1e3
    if values.size == 0:
        return no_samples(empty)
    p50, p99 = np.percentile(values, [50, 99])
    return {
        "count": int(values.size),
        "p50_ms": round(float(p50), 4),
        "p99_ms": round(float(p99), 4),
        "max_ms": round(float(values.max()), 4),
        "mean_ms": round(float(values.mean()), 4),
    }


def failure(exc: BaseException) -> str:
    """An exception as one line for a row that could not measure: its type, message and where it was raised."""
    text = f"{type(exc).__name__}: {exc}"
    frames = traceback.extract_tb(exc.__traceback__)
    if frames:
        text += f" (at {frames[-1].filename.rsplit('/', 1)[-1]}:{frames[-1].lineno})"
    return text


def read_pauses(pauses: Pauses) -> np.ndarray | str:
    """The host pauses so far, or why the probe could not say (it died or stopped answering)."""
    try:
        return pauses()
    except Exception as exc:  # a probe that fails leaves the row's other numbers standing
        return f"host pauses unavailable: {failure(exc)}"


def outside_pauses(values_s, starts_s, ends_s, pauses_s: np.ndarray | str, empty: str = "no samples") -> dict:
    """`percentiles_ms` of the samples whose interval [start, end] no host pause overlaps, and the share of
    samples left out; pauses_s a reason instead of pauses (`read_pauses`): no samples, with that reason.
    empty: why there are no samples at all."""
    if isinstance(pauses_s, str):
        return no_samples(pauses_s) | {"excluded_share": None}
    values = np.asarray(values_s, dtype=float)
    hit = overlapping(pauses_s, starts_s, ends_s)
    stats = percentiles_ms(values[~hit], "every sample overlapped a host pause" if hit.size else empty)
    stats["excluded_share"] = round(float(hit.mean()), 4) if hit.size else 0.0
    return stats


def open_mesh(count: int) -> list[PeerLink]:
    """`count` started PeerLinks, drone i listening on its own free port and connecting to every earlier
    one (a full mesh, explicit endpoints, no multicast), returned once each sees every other alive."""
    ports = free_ports(count)
    endpoints = [f"tcp/127.0.0.1:{port}" for port in ports]
    links: list[PeerLink] = []
    try:
        for i in range(count):
            link = PeerLink(SWARM, i, zenoh_config([endpoints[i]], endpoints[:i], lease_ms=1000))
            link.start()
            links.append(link)
        deadline = time.monotonic() + LINK_WAIT_S
        while any(len(link.alive_peers()) < count - 1 for link in links):
            if time.monotonic() > deadline:
                seen = [len(link.alive_peers()) for link in links]
                raise TimeoutError(f"Zenoh mesh of {count} not complete after {LINK_WAIT_S} s (peers seen {seen})")
            time.sleep(0.01)
    except BaseException:
        close_mesh(links)
        raise
    return links


def close_mesh(links: list[PeerLink]) -> None:
    for link in reversed(links):
        link.close()
