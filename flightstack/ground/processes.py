"""Process supervision at the ground station: every process it starts (a SITL, one onboard process per drone)
is a `Child` in its own process group, with its output in a log file, and is ended the same way on every path.

Why a process group of its own: a child may start helpers of its own, and a terminal's Ctrl-C or a closed
terminal must reach the ground station only, which then ends its children in order. Why SIGTERM first and
not SIGINT: a non-interactive shell may have started the ground station with SIGINT ignored, which its
children inherit; the SITL and the onboard processes end cleanly on SIGTERM. SIGKILL follows a grace period,
and whatever the group left behind is killed with it. A child can also be given a parent-death signal
(Linux): it gets that signal if the ground station dies without ending it, even by SIGKILL.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

KILL_GRACE_S = 5.0
"""How long a child has to end on a signal before SIGKILL."""


def child_env() -> dict[str, str]:
    """The environment of a started process: one math thread each (several Python processes share the cores)
    and unbuffered output, so that a log shows the last line a process wrote before it died."""
    threads = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    return {**os.environ, **threads, "PYTHONUNBUFFERED": "1"}


def _set_parent_death_signal(sig: int) -> None:
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(sig), 0, 0, 0)


class Child:
    """One started process in its own process group, its output (stdout and stderr) in a log file."""

    def __init__(
        self, name: str, command: Sequence[str], log_path: Path, parent_death_signal: int | None = None
    ) -> None:
        """parent_death_signal (Linux): what the child gets if this process dies without ending it. It is set
        with prctl in the forked child before exec, which is safe only while this process has no threads: start
        such a child before opening any Zenoh session."""
        self.name = name
        self.log_path = Path(log_path)
        self._log = self.log_path.open("w")
        preexec = None
        if parent_death_signal is not None and sys.platform == "linux":
            preexec = functools.partial(_set_parent_death_signal, parent_death_signal)
        try:
            self.process = subprocess.Popen(
                list(command),
                stdout=self._log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                env=child_env(),
                preexec_fn=preexec,
            )
        except BaseException:
            self._log.close()
            raise

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def running(self) -> bool:
        return self.process.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.process.poll()

    def send_signal(self, sig: int) -> None:
        """`sig` to the child's whole process group, if the child still runs."""
        if self.running:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, sig)

    def wait(self, timeout_s: float) -> bool:
        """Wait up to timeout_s for the child to exit; True if it has."""
        try:
            self.process.wait(timeout=max(timeout_s, 0.0))
            return True
        except subprocess.TimeoutExpired:
            return False

    def end(self, sig: int = signal.SIGTERM, grace_s: float = KILL_GRACE_S) -> None:
        """`sig` to the group, SIGKILL after grace_s; then SIGKILL to whatever the group left behind (helpers
        that outlive the group's leader). Safe to call again on an ended child."""
        self.send_signal(sig)
        if not self.wait(grace_s):
            self.send_signal(signal.SIGKILL)
            self.wait(grace_s)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self._log.close()

    def tail(self, lines: int = 8) -> str:
        """The last lines of the child's log ("" if it cannot be read), for an error message."""
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


__all__ = ["KILL_GRACE_S", "Child", "child_env"]
