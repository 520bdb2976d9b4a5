"""Host pauses: the moments this machine runs nothing at all, measured so that a timing benchmark can say
which of its late ticks the design caused and which the machine did.

`PauseProbe` starts one small process at the highest real-time priority the system grants (SCHED_FIFO 99
on Linux with the right to it, else normal priority, and the result says which). It sleeps `sleep_s` at
a time and records every wake-up more than `threshold_s` later than asked as a pause: the interval from
its previous wake-up to this one, on `time.monotonic()`, the clock every process of the machine shares.
At real-time priority no ordinary process of the machine can delay it, so what it records is the machine
stopping underneath everything: a virtual machine whose virtual CPUs its host deschedules, firmware
interrupts, long non-preemptible kernel sections. At normal priority the pauses also hold the machine's
own load.

Measured on the 2-core development VM: two busy loops pinned to its two CPUs saw both CPUs stopped at the
same time for 4 to 9 % of the wall time, in stops of 5 to 100 ms; an empty 50 Hz sleep loop there has a
p99 lateness of 17 to 53 ms. No scheduling inside the machine can hide such stops; the benchmark reports
its numbers with and without the samples a pause overlaps (`overlapping`).

The probe costs about 60 us of CPU per wake-up on that VM (about 6 % of one core at 1 ms).
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from dataclasses import dataclass

import numpy as np

PROBE_SLEEP_S = 1.0e-3
PAUSE_THRESHOLD_S = 1.0e-3  # a wake-up this much later than asked is a pause
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
REALTIME_PRIORITY = 99


def _raise_priority() -> str:
    """Make the calling process SCHED_FIFO at REALTIME_PRIORITY where allowed; the priority it runs at."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
    except (AttributeError, OSError):  # not Linux, or no right to real-time scheduling
        return "normal"
    return f"SCHED_FIFO {REALTIME_PRIORITY}"


def _probe_main(conn, sleep_s: float, threshold_s: float) -> None:
    """The probe process: report its priority, then sleep and time wake-ups; answer "pauses" with the
    pauses so far ([start, end] pairs), anything else with the final tally and exit."""
    priority = _raise_priority()
    pauses: list[tuple[float, float]] = []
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
            pauses.append((last, now))
        last = now
        if conn.poll():
            try:
                request = conn.recv()
            except EOFError:  # the parent is gone: never outlive it at real-time priority
                return
            if request != "pauses":
                break
            conn.send(pauses)  # answered after a wake-up, so a pause under way at the request is in
    conn.send(("stopped", pauses, wakes, time.process_time() - cpu_start, first, last))
    conn.close()


@dataclass(frozen=True)
class ProbeResult:
    """What a probe saw between `started_s` and `stopped_s` (time.monotonic)."""

    pauses_s: np.ndarray  # (n, 2) [start, end] of each pause, in time order, disjoint
    priority: str
    started_s: float
    stopped_s: float
    wakes: int
    cpu_s: float
    sleep_s: float
    threshold_s: float

    def summary(self) -> dict:
        """JSON-ready: the window, the pauses' count, share of the window, median and longest length, and
        the probe's own cost."""
        window = max(self.stopped_s - self.started_s, 1e-9)
        lengths = self.pauses_s[:, 1] - self.pauses_s[:, 0] if len(self.pauses_s) else np.zeros(0)
        return {
            "probe": f"one process at {self.priority}, waking every {self.sleep_s * 1e3:g} ms; a wake-up more "
            f"than {self.threshold_s * 1e3:g} ms late is a pause",
            "priority": self.priority,
            "window_s": round(window, 3),
            "pauses": len(lengths),
            "paused_share": round(float(lengths.sum()) / window, 4),
            "pause_median_ms": round(float(np.median(lengths)) * 1e3, 3) if len(lengths) else None,
            "pause_max_ms": round(float(lengths.max()) * 1e3, 3) if len(lengths) else None,
            "probe_cpu_share": round(self.cpu_s / window, 4),
        }


class PauseProbe:
    """The probe process of the module docstring; `start()`, `pauses()` for the pauses so far while it runs,
    then `stop()` for its ProbeResult (also a context manager, whose result is `result` after the block)."""

    def __init__(self, sleep_s: float = PROBE_SLEEP_S, threshold_s: float = PAUSE_THRESHOLD_S) -> None:
        for name, value in (("sleep_s", sleep_s), ("threshold_s", threshold_s)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        self.sleep_s, self.threshold_s = float(sleep_s), float(threshold_s)
        self.priority: str | None = None
        self.result: ProbeResult | None = None
        self._process = None
        self._conn = None

    def start(self) -> PauseProbe:
        if self._process is not None:
            raise RuntimeError("a PauseProbe starts once")
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_probe_main, args=(child, self.sleep_s, self.threshold_s), name="host-pause-probe", daemon=True
        )
        self._process.start()
        child.close()
        if not self._conn.poll(START_TIMEOUT_S):
            self._kill()
            raise TimeoutError(f"the host pause probe did not start within {START_TIMEOUT_S} s")
        try:
            _, self.priority, _ = self._conn.recv()
        except EOFError:
            self._kill()
            raise RuntimeError(f"the host pause probe exited at start (exit code {self._process.exitcode})") from None
        return self

    def pauses(self) -> np.ndarray:
        """The pauses recorded so far, (n, 2) [start, end] rows; any pause under way is in once it ends."""
        if self._process is None or self._conn is None or self.result is not None:
            raise RuntimeError("the PauseProbe is not running")
        self._conn.send("pauses")
        if not self._conn.poll(STOP_TIMEOUT_S):
            raise TimeoutError(f"the host pause probe did not answer within {STOP_TIMEOUT_S} s")
        try:
            return np.asarray(self._conn.recv(), dtype=float).reshape(-1, 2)
        except EOFError:
            raise RuntimeError(f"the host pause probe died (exit code {self._process.exitcode})") from None

    def stop(self) -> ProbeResult:
        if self._process is None or self._conn is None:
            raise RuntimeError("the PauseProbe was not started")
        if self.result is not None:
            return self.result
        try:
            self._conn.send("stop")
            if not self._conn.poll(STOP_TIMEOUT_S):
                raise TimeoutError(f"the host pause probe did not answer within {STOP_TIMEOUT_S} s")
            _, pauses, wakes, cpu_s, first, last = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the host pause probe died (exit code {self._process.exitcode})") from None
        finally:
            self._kill()
        self.result = ProbeResult(
            pauses_s=np.asarray(pauses, dtype=float).reshape(-1, 2),
            priority=self.priority or "normal",
            started_s=first,
            stopped_s=last,
            wakes=wakes,
            cpu_s=cpu_s,
            sleep_s=self.sleep_s,
            threshold_s=self.threshold_s,
        )
        return self.result

    def _kill(self) -> None:
        process = self._process
        if process is not None:
            process.join(timeout=STOP_TIMEOUT_S)
            if process.is_alive():
                process.kill()
                process.join(timeout=STOP_TIMEOUT_S)
        if self._conn is not None:
            self._conn.close()

    def __enter__(self) -> PauseProbe:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        if self.result is None and self._process is not None:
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
