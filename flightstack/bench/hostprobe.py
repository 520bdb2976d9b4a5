"""Host pauses: the moments this machine runs nothing at all, measured so that a timing benchmark can say
which of its late ticks the design caused and which the machine did.

`PauseProbe` starts one small process per CPU, each pinned to its CPU at the highest real-time priority
the system grants (SCHED_FIFO 99 on Linux with the right to it, else normal priority, and the result says
which). Each sleeps `sleep_s` at a time and records every wake-up more than `threshold_s` later than asked
as a stop of its CPU: the interval from its previous wake-up to this one, on `time.monotonic()`, the
clock every process of the machine shares. At real-time priority no ordinary process can delay it, so a
stop is its CPU not running at all: a virtual machine's virtual CPU descheduled by its host, firmware
interrupts, long non-preemptible kernel sections. A host pause is a time in which every probed CPU was
stopped (the intersection of the CPUs' stops): nothing of the machine ran, whichever CPU a sample was on.
At normal priority the stops also hold the machine's own load.

Why a benchmark needs this: a virtual machine can stand still for whole ticks at a time, all its CPUs at
once (its host runs something else, or the kernel's memory monitor sweeps on its sampling grid), and a CPU
left idle can wake late because its host runs a halted virtual CPU again only when it gets to it. No
scheduling inside the machine can hide such stops, so the benchmark reports its numbers with and without
the samples a pause overlaps (`overlapping`); how often and how long a given machine pauses is in its
results file (calibration/bench/).

Each probe costs some CPU per wake-up and preempts whatever runs on its CPU, so it raises the figures it
sits beside a little; its own share is reported (`probe_cpu_share`), a longer `PROBE_SLEEP_S` costs less
but bounds a pause's interval more loosely, and `flightstack bench --no-host-probe` measures without.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from dataclasses import dataclass

import numpy as np

PROBE_SLEEP_S = 3.0e-3  # a pause's interval is its probe's sleep and the delay: the pause lies within it
PAUSE_THRESHOLD_S = 1.0e-3  # a wake-up this much later than asked is a stop
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
REALTIME_PRIORITY = 99
MAX_PROBED_CPUS = 8  # beyond this, a host pause is a time the first MAX_PROBED_CPUS CPUs all stopped


def _raise_priority() -> str:
    """Make the calling process SCHED_FIFO at REALTIME_PRIORITY where allowed; the priority it runs at."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
    except (AttributeError, OSError):  # not Linux, or no right to real-time scheduling
        return "normal"
    return f"SCHED_FIFO {REALTIME_PRIORITY}"


def _probe_main(conn, cpu: int | None, sleep_s: float, threshold_s: float) -> None:
    """One CPU's probe process: pin itself to `cpu` (None: anywhere), report its priority, then sleep and
    time wake-ups; answer "pauses" with its CPU's stops so far ([start, end] pairs), anything else with
    the final tally and exit."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    priority = _raise_priority()
    stops: list[tuple[float, float]] = []
    wakes = 0
    last = first = time.monotonic()
    cpu_start = time.process_time()  # the loop's cost only, not the imports
    conn.send(("started", priority, first))
    limit = sleep_s + threshold_s
    while True:
        time.sleep(sleep_s)
        now = time.monotonic()
        wakes += 1
        if now - last > limit:
            stops.append((last, now))
        last = now
        if conn.poll():
            try:
                request = conn.recv()
            except EOFError:  # the parent is gone: never outlive it at real-time priority
                return
            if request != "pauses":
                break
            conn.send(stops)  # answered after a wake-up, so a stop under way at the request is in
    conn.send(("stopped", stops, wakes, time.process_time() - cpu_start, first, last))
    conn.close()


def intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The times in both of two sets of disjoint, ordered [start, end] intervals, as such a set."""
    out: list[tuple[float, float]] = []
    i = j = 0
    while i < len(a) and j < len(b):
        start, end = max(a[i, 0], b[j, 0]), min(a[i, 1], b[j, 1])
        if start < end:
            out.append((start, end))
        if a[i, 1] < b[j, 1]:
            i += 1
        else:
            j += 1
    return np.asarray(out, dtype=float).reshape(-1, 2)


def _as_intervals(pairs) -> np.ndarray:
    return np.asarray(pairs, dtype=float).reshape(-1, 2)


def _all_stopped(per_cpu: list[np.ndarray]) -> np.ndarray:
    pauses = per_cpu[0]
    for stops in per_cpu[1:]:
        pauses = intersect(pauses, stops)
    return pauses


def _share(intervals: np.ndarray, window_s: float) -> float:
    return round(float((intervals[:, 1] - intervals[:, 0]).sum()) / window_s, 4) if len(intervals) else 0.0


@dataclass(frozen=True)
class ProbeResult:
    """What the probes saw between `started_s` and `stopped_s` (time.monotonic)."""

    pauses_s: np.ndarray  # (n, 2) [start, end] of each host pause (every probed CPU stopped), ordered, disjoint
    cpu_stops_s: tuple[np.ndarray, ...]  # per probed CPU, its own stops
    cpus: tuple[int | None, ...]  # the CPUs probed (None: one probe, not pinned)
    priority: str
    started_s: float
    stopped_s: float
    wakes: int
    cpu_s: float  # the probes' CPU time, all together
    sleep_s: float
    threshold_s: float

    def summary(self) -> dict:
        """JSON-ready: the window, the host pauses' count, share of the window, median and longest length,
        each CPU's stopped share, and the probes' own cost (CPU seconds per second, all probes together)."""
        window = max(self.stopped_s - self.started_s, 1e-9)
        lengths = self.pauses_s[:, 1] - self.pauses_s[:, 0]
        return {
            "probe": f"one process per CPU at {self.priority}, waking every {self.sleep_s * 1e3:g} ms; a wake-up "
            f"more than {self.threshold_s * 1e3:g} ms late is a stop of its CPU, a host pause is every CPU stopped",
            "priority": self.priority,
            "cpus": [c for c in self.cpus if c is not None],
            "window_s": round(window, 3),
            "pauses": len(lengths),
            "paused_share": _share(self.pauses_s, window),
            "pause_median_ms": round(float(np.median(lengths)) * 1e3, 3) if len(lengths) else None,
            "pause_max_ms": round(float(lengths.max()) * 1e3, 3) if len(lengths) else None,
            "cpu_stopped_share": [_share(stops, window) for stops in self.cpu_stops_s],
            "probe_cpu_share": round(self.cpu_s / window, 4),
        }


class _CpuProbe:
    """One probe process and its pipe."""

    def __init__(self, cpu: int | None, sleep_s: float, threshold_s: float) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.cpu = cpu
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(
            target=_probe_main, args=(child, cpu, sleep_s, threshold_s), name=f"host-pause-probe-{cpu}", daemon=True
        )
        self.process.start()
        child.close()

    def started(self) -> tuple[str, float]:
        """(priority, first wake) once the probe runs."""
        if not self.conn.poll(START_TIMEOUT_S):
            raise TimeoutError(f"the host pause probe of CPU {self.cpu} did not start within {START_TIMEOUT_S} s")
        _, priority, first = self._receive("exited at start")
        return priority, first

    def ask(self, request: str):
        self.conn.send(request)
        if not self.conn.poll(STOP_TIMEOUT_S):
            raise TimeoutError(f"the host pause probe of CPU {self.cpu} did not answer within {STOP_TIMEOUT_S} s")
        return self._receive("died")

    def _receive(self, what: str):
        try:
            return self.conn.recv()
        except EOFError:
            self.process.join(timeout=1.0)
            raise RuntimeError(
                f"the host pause probe of CPU {self.cpu} {what} (exit code {self.process.exitcode})"
            ) from None

    def close(self) -> None:
        self.process.join(timeout=STOP_TIMEOUT_S)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=STOP_TIMEOUT_S)
        self.conn.close()


def probe_cpus() -> list[int | None]:
    """The CPUs this process may run on (at most MAX_PROBED_CPUS); [None] where the OS does not say."""
    try:
        cpus: list[int | None] = [*sorted(os.sched_getaffinity(0))]
        return cpus[:MAX_PROBED_CPUS]
    except AttributeError:  # not Linux
        return [None]


class PauseProbe:
    """The probes of the module docstring; `start()`, `pauses()` for the host pauses so far while they run,
    then `stop()` for the ProbeResult (also a context manager, whose result is `result` after the block).
    cpus: the CPUs to probe (default `probe_cpus()`)."""

    def __init__(
        self, sleep_s: float = PROBE_SLEEP_S, threshold_s: float = PAUSE_THRESHOLD_S, cpus: list[int] | None = None
    ) -> None:
        for name, value in (("sleep_s", sleep_s), ("threshold_s", threshold_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        self.sleep_s, self.threshold_s = float(sleep_s), float(threshold_s)
        self.cpus = list(cpus) if cpus is not None else probe_cpus()
        if not self.cpus:
            raise ValueError("cpus: no CPU to probe")
        self.priority: str | None = None
        self.result: ProbeResult | None = None
        self._probes: list[_CpuProbe] = []
        self._first_s = 0.0

    def start(self) -> PauseProbe:
        if self._probes:
            raise RuntimeError("a PauseProbe starts once")
        try:
            for cpu in self.cpus:
                self._probes.append(_CpuProbe(cpu, self.sleep_s, self.threshold_s))
            started = [probe.started() for probe in self._probes]
        except BaseException:
            self._close()
            raise
        priorities = {priority for priority, _ in started}
        self.priority = priorities.pop() if len(priorities) == 1 else "mixed: " + ", ".join(sorted(priorities))
        self._first_s = max(first for _, first in started)
        return self

    def pauses(self) -> np.ndarray:
        """The host pauses so far, (n, 2) [start, end] rows; a pause under way is in once it ends."""
        if not self._probes or self.result is not None:
            raise RuntimeError("the PauseProbe is not running")
        return _all_stopped([_as_intervals(probe.ask("pauses")) for probe in self._probes])

    def stop(self) -> ProbeResult:
        if not self._probes:
            raise RuntimeError("the PauseProbe was not started")
        if self.result is not None:
            return self.result
        try:
            finals = [probe.ask("stop") for probe in self._probes]
        finally:
            self._close()
        stops = tuple(_as_intervals(final[1]) for final in finals)
        self.result = ProbeResult(
            pauses_s=_all_stopped(list(stops)),
            cpu_stops_s=stops,
            cpus=tuple(self.cpus),
            priority=self.priority or "normal",
            started_s=self._first_s,
            stopped_s=min(final[5] for final in finals),
            wakes=sum(final[2] for final in finals),
            cpu_s=sum(final[3] for final in finals),
            sleep_s=self.sleep_s,
            threshold_s=self.threshold_s,
        )
        return self.result

    def _close(self) -> None:
        for probe in self._probes:
            probe.close()

    @property
    def processes(self) -> list:
        """The probe processes (one per probed CPU)."""
        return [probe.process for probe in self._probes]

    def __enter__(self) -> PauseProbe:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        if self.result is None and self._probes:
            self.stop()


def overlapping(pauses_s: np.ndarray, starts_s, ends_s) -> np.ndarray:
    """For each sample interval [starts_s[i], ends_s[i]], whether any pause (rows of `pauses_s`, disjoint
    and in time order, as a probe records them) overlaps it by more than a point."""
    starts, ends = np.asarray(starts_s, dtype=float), np.asarray(ends_s, dtype=float)
    pauses = np.asarray(pauses_s, dtype=float).reshape(-1, 2)
    if not len(pauses):
        return np.zeros(starts.shape, dtype=bool)
    # The last pause starting before the sample ends; the pauses are disjoint and ordered, so it is the one
    # that ends latest of those, and the sample overlaps some pause exactly when it overlaps this one.
    last = np.searchsorted(pauses[:, 0], ends, side="left") - 1
    return (last >= 0) & (pauses[np.maximum(last, 0), 1] > starts)
