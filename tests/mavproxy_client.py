"""MAVProxy as a second, real ground station for the SITL tests: a subprocess on a vehicle's GCS port, fed
commands on stdin, its console output collected line by line so a test can wait for a line that matches.

Everything MAVProxy writes (telemetry log, mav.parm, ~/.mavproxy, caches) goes into the state folder
given: it runs there, with HOME pointed there too, so nothing lands in the repository or the real home.
Its modules are the ground-station part of MAVProxy's default set: link (always), param and ftp
(parameters), wp, fence and rally (plans), arm, mode and cmdlong (commands); the rest of the default set is
left out, terrain above all (it fetches SRTM tiles from the network)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

MODULES = "wp,rally,fence,ftp,param,arm,mode,cmdlong"
PROMPT = re.compile(r"^(?:[A-Z][A-Z0-9_]*> )+")  # "MAV> ", "LOITER> ": written without a newline before output


def mavproxy_available() -> bool:
    """MAVProxy and the one dependency its console imports beyond pymavlink (requirements-gcs-test.txt)."""
    return all(importlib.util.find_spec(name) is not None for name in ("MAVProxy", "serial"))


class MavProxy:
    """One MAVProxy process listening on UDP `gcs_port` (`--master=udpin:`), where a SITL vehicle sends its
    ground-station link; MAVProxy replies from that port, the peer the vehicle listens to, as sysid 255.

    `send` types a command; `expect` waits for the next output line matching a pattern; `seen` searches
    everything so far. As a context manager it starts and stops cleanly (stdin closed, then SIGTERM, then
    SIGKILL, each after a timeout)."""

    def __init__(self, gcs_port: int, state_dir: Path, *extra_args: str) -> None:
        self.gcs_port = gcs_port
        self.state_dir = Path(state_dir)
        self.extra_args = extra_args
        self.lines: list[str] = []  # every output line so far, prompts stripped
        self._cursor = 0  # expect() looks from here on
        self._ended = False  # the output has closed: MAVProxy has exited
        self._changed = threading.Condition()
        self.process: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    def start(self) -> MavProxy:
        home = self.state_dir / "home"
        home.mkdir(parents=True, exist_ok=True)
        command = [
            sys.executable,
            "-m",
            "MAVProxy.mavproxy",
            f"--master=udpin:127.0.0.1:{self.gcs_port}",
            f"--state-basedir={self.state_dir}",
            f"--default-modules={MODULES}",
            *self.extra_args,
        ]
        env = {**os.environ, "HOME": str(home), "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg"}
        env.pop("DISPLAY", None)
        self.process = subprocess.Popen(
            command,
            cwd=self.state_dir,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        self._reader = threading.Thread(target=self._read, name="mavproxy-output", daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        for raw in self.process.stdout:
            with self._changed:
                self.lines.append(PROMPT.sub("", raw.rstrip("\n")))
                self._changed.notify_all()
        with self._changed:
            self._ended = True
            self._changed.notify_all()

    def send(self, command: str) -> None:
        """Type one command line into MAVProxy's console."""
        assert self.process is not None and self.process.stdin is not None
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()

    def expect(self, pattern: str, timeout_s: float = 10.0) -> re.Match[str]:
        """The first output line after the last one expected that matches `pattern` (re.search); fails naming
        the pattern and the last lines after timeout_s or when MAVProxy exits."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                for k in range(self._cursor, len(self.lines)):
                    if match := regex.search(self.lines[k]):
                        self._cursor = k + 1
                        return match
                self._cursor = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or self._ended:
                    why = "MAVProxy exited" if self._ended else f"not within {timeout_s} s"
                    last = "\n".join(self.lines[-30:])
                    raise AssertionError(f"MAVProxy: no line matching {pattern!r} ({why}); last lines:\n{last}")
                self._changed.wait(left)

    def seen(self, pattern: str) -> list[str]:
        """Every output line so far that matches `pattern` (re.search)."""
        regex = re.compile(pattern)
        with self._changed:
            return [line for line in self.lines if regex.search(line)]

    def close(self, timeout_s: float = 5.0) -> None:
        """End MAVProxy: its stdin closed (it exits at end of input), then SIGTERM, then SIGKILL."""
        process = self.process
        if process is None:
            return
        try:
            if process.stdin is not None:
                process.stdin.close()
        except OSError:  # already gone
            pass
        for stop in (None, process.terminate, process.kill):
            if stop is not None:
                stop()
            try:
                process.wait(timeout=timeout_s)
                break
            except subprocess.TimeoutExpired:
                continue
        if self._reader is not None:
            self._reader.join(timeout=timeout_s)
        if process.stdout is not None:
            process.stdout.close()

    def __enter__(self) -> MavProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
