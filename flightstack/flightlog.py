"""The per-drone flight log: every tick's estimate, observation, action, timing and safety state, written as
the drone flies and readable after a crash.

Format ("flightstack-log-v1"): JSON lines. The first line is the header (format id, drone id, the
observation and action spec ids, whatever else the caller describes the flight with); every later line is
one record (a tick, or an event such as a takeover or the loop's stop). Why JSON lines: a record is complete
exactly when its newline is on disk, so a process killed in the middle of a write leaves every earlier
record intact and at most one partial last line, which `read_log` reports and skips; the file is readable by
any tool without this package. numpy arrays are written as lists (`to_jsonable`), non-finite floats as the
JSON extension tokens Python's json reads back (NaN, Infinity), because a NaN policy output is exactly what
a log must keep.

Writes are buffered and flushed at least every `flush_interval_s` seconds of wall time (and on close), so a
crash loses at most that much; `fsync_on_close` additionally asks the OS to put the file on the disk.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import IO, Any

import numpy as np

LOG_FORMAT = "flightstack-log-v1"


class FlightLogError(ValueError):
    """A file that is not a flight log of this format (the message names the file and the line)."""


def to_jsonable(value: Any) -> Any:
    """Numbers, strings, lists and dicts of them from numpy arrays and scalars, tuples, enums and dataclass-free
    nests of those."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    return value


class FlightLog:
    """Append-only writer of one drone's log. Use as a context manager or call `close()`."""

    def __init__(
        self,
        path: str | Path,
        header: Mapping[str, Any],
        *,
        flush_interval_s: float = 1.0,
        fsync_on_close: bool = True,
        clock=time.monotonic,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = flush_interval_s
        self.fsync_on_close = fsync_on_close
        self._clock = clock
        self._file: IO[str] | None = self.path.open("x", encoding="utf-8")
        self.records = 0
        self._write_line({"format": LOG_FORMAT, **to_jsonable(dict(header))})
        self.flush()

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record; flushes when the last flush is `flush_interval_s` old."""
        self._write_line(to_jsonable(dict(record)))
        self.records += 1
        if self._clock() - self._flushed_at >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
        self._flushed_at = self._clock()

    def close(self) -> None:
        """Flush (and fsync if asked) and close; closing twice is harmless."""
        if self._file is None:
            return
        file, self._file = self._file, None
        file.flush()
        if self.fsync_on_close:
            os.fsync(file.fileno())
        file.close()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _write_line(self, data: dict) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: the flight log is closed")
        self._file.write(json.dumps(data, separators=(",", ":")) + "\n")


@dataclass(frozen=True)
class LogContents:
    """What `read_log` found: the header, every complete record, and whether the file ended mid-record."""

    path: Path
    header: dict[str, Any]
    records: list[dict[str, Any]]
    truncated: bool
    truncated_bytes: int  # size of the partial last record (0 when not truncated)

    def ticks(self) -> list[dict[str, Any]]:
        """The per-tick records (those with a "tick" field), in order."""
        return [r for r in self.records if "tick" in r]

    def series(self, name: str) -> np.ndarray:
        """One field of every tick record as an array (e.g. "position_m" gives (T, 3))."""
        return np.array([r[name] for r in self.ticks()], dtype=float)


def read_log(path: str | Path) -> LogContents:
    """Read a flight log, written completely or cut short by a crash.

    A last line without its newline is a record the crash interrupted: it is left out and reported
    (`truncated`). A complete line that does not parse, or a missing or foreign header, raises
    FlightLogError, because that is not what a crash does to an append-only file."""
    path = Path(path)
    data = path.read_bytes()
    lines = data.split(b"\n")
    tail = lines.pop()  # after the last newline: empty for a complete file
    truncated_bytes = len(tail)
    if not lines:
        raise FlightLogError(f"{path}: no complete header line (file of {len(data)} bytes)")
    records: list[dict[str, Any]] = []
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FlightLogError(f"{path}:{number}: not a JSON record ({exc})") from exc
        if not isinstance(record, dict):
            raise FlightLogError(f"{path}:{number}: a record must be a JSON object")
        records.append(record)
    header = records.pop(0)
    if header.get("format") != LOG_FORMAT:
        raise FlightLogError(f"{path}:1: format {header.get('format')!r}, expected {LOG_FORMAT!r}")
    return LogContents(path, header, records, truncated_bytes > 0, truncated_bytes)


__all__ = ["LOG_FORMAT", "FlightLog", "FlightLogError", "LogContents", "read_log", "to_jsonable"]
