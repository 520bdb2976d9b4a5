"""What a process costs the computer it runs on: its CPU time over a span of wall time, and its threads.

A drone's summary states its own process's share of a CPU and its thread count over the flight, so that a
flight that ran late can be told from one that starved its neighbours: a drone on a companion computer
reports it the same way as one of a SITL swarm sharing a host. The ground station reads the processes it
started itself (the SITL) from /proc the same way. Linux only for other processes and for thread counts;
elsewhere those figures are None and the process's own CPU time comes from `os.times`.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass


def _clock_ticks() -> int:
    try:
        return os.sysconf("SC_CLK_TCK")
    except (AttributeError, ValueError, OSError):
        return 100


CLOCK_TICKS = _clock_ticks()


def cpu_seconds(pid: int | None = None) -> float | None:
    """User + system CPU seconds of a process so far (None: this one), None when it cannot be read (gone,
    not Linux)."""
    if pid is None or pid == os.getpid():
        times = os.times()
        return times.user + times.system
    try:
        with open(f"/proc/{pid}/stat") as file:
            stat = file.read()
    except OSError:
        return None
    # The command name (field 2) may hold spaces and parentheses: the fields that follow start after the last ')'.
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def thread_count(pid: int | None = None) -> int | None:
    """Threads of a process (None: this one), every thread and not only Python's; None off Linux."""
    try:
        return len(os.listdir(f"/proc/{os.getpid() if pid is None else pid}/task"))
    except OSError:
        return None


@dataclass
class UsageMeter:
    """One process's CPU share and threads over a window: `start()`, then `result()` at its end.

    The share is CPU seconds over wall seconds: 1.0 is one CPU kept busy the whole window. Threads is the
    most seen at either end or at a `sample()` in between."""

    pid: int | None = None
    """None: this process."""

    def __post_init__(self) -> None:
        self._cpu0: float | None = None
        self._wall0 = 0.0
        self._threads: int | None = None

    def start(self) -> UsageMeter:
        self._cpu0, self._wall0 = cpu_seconds(self.pid), time.monotonic()
        self._threads = None
        self.sample()
        return self

    def sample(self) -> None:
        threads = thread_count(self.pid)
        if threads is not None:
            self._threads = max(self._threads or 0, threads)

    def result(self) -> dict[str, float | int | None]:
        """{"cpu_s", "wall_s", "cpu_share", "threads"}; the CPU figures are None when the process could not
        be read at either end (never started, already gone)."""
        self.sample()
        cpu1, wall_s = cpu_seconds(self.pid), time.monotonic() - self._wall0
        cpu_s = None if self._cpu0 is None or cpu1 is None else cpu1 - self._cpu0
        share = None if cpu_s is None or wall_s <= 0 else cpu_s / wall_s
        return {
            "cpu_s": None if cpu_s is None else round(cpu_s, 3),
            "wall_s": round(wall_s, 3),
            "cpu_share": None if share is None else round(share, 3),
            "threads": self._threads,
        }


__all__ = ["UsageMeter", "cpu_seconds", "thread_count"]
