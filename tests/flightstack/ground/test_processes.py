"""Process supervision (flightstack.ground.processes) with real processes: each child leads its own process
group and logs to its file; `end` reaches the whole group, escalates to SIGKILL for a child that ignores
SIGTERM, and leaves nothing behind; a child with a parent-death signal ends when its parent is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from flightstack.ground.processes import Child, child_env
from tests.support import REPO


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_gone(pid: int, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while alive(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def python(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


def wait_for_line(path: Path, count: int = 1, timeout_s: float = 10.0) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while len(lines := path.read_text().splitlines()) < count:
        if time.monotonic() > deadline:
            pytest.fail(f"{path} has {lines} after {timeout_s} s")
        time.sleep(0.02)
    return lines


def test_a_child_leads_its_own_group_and_logs_to_its_file(tmp_path):
    child = Child("echo", python("import os, sys; print('hello', os.environ['OMP_NUM_THREADS']); "
                                 "print('oops', file=sys.stderr)"), tmp_path / "echo.log")  # fmt: skip
    try:
        assert os.getpgid(child.pid) == child.pid != os.getpgrp()
        assert child.wait(10.0) and child.returncode == 0 and not child.running
    finally:
        child.end()
    assert child.tail() == "hello 1\noops"
    assert child.tail(1) == "oops"


def test_end_reaches_the_whole_group(tmp_path):
    helper = "import subprocess, sys, time; p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])"
    child = Child("parent", python(f"{helper}; print(p.pid, flush=True); time.sleep(60)"), tmp_path / "group.log")
    grandchild = int(wait_for_line(tmp_path / "group.log")[0])
    assert alive(grandchild) and os.getpgid(grandchild) == child.pid
    child.end(grace_s=5.0)
    assert not child.running and child.returncode == -signal.SIGTERM
    assert wait_gone(grandchild)


def test_a_child_ignoring_sigterm_is_killed_after_the_grace(tmp_path):
    code = """
        import signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print("ignoring", flush=True)
        time.sleep(60)
    """
    child = Child("stubborn", python(code), tmp_path / "stubborn.log")
    wait_for_line(tmp_path / "stubborn.log")
    started = time.monotonic()
    child.end(grace_s=0.5)
    assert child.returncode == -signal.SIGKILL and 0.5 <= time.monotonic() - started < 5.0
    child.end(grace_s=0.5)  # again: nothing left to end, no error


def test_a_child_ends_when_its_parent_dies_unannounced(tmp_path):
    """The parent (this test's own child) starts a Child with a parent-death signal and is then SIGKILLed:
    it ends nothing itself, yet the Child gets SIGTERM."""
    code = f"""
        import signal, sys, time
        from pathlib import Path
        sys.path.insert(0, {str(REPO)!r})
        from flightstack.ground.processes import Child
        sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
        child = Child("orphan", sleeper, Path({str(tmp_path)!r}) / "orphan.log", parent_death_signal=signal.SIGTERM)
        print(child.pid, flush=True)
        time.sleep(60)
    """
    parent = subprocess.Popen(python(code), stdout=subprocess.PIPE, text=True, env=child_env())
    try:
        assert parent.stdout is not None
        orphan = int(parent.stdout.readline())
        assert alive(orphan)
        parent.kill()
        parent.wait(10)
        assert wait_gone(orphan), "the child outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_a_command_that_cannot_start_raises_and_closes_its_log(tmp_path):
    with pytest.raises(FileNotFoundError):
        Child("missing", [str(tmp_path / "no-such-program")], tmp_path / "missing.log")
    assert (tmp_path / "missing.log").read_text() == ""
