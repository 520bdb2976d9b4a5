"""Process usage (flightstack.usage): a process's CPU share and thread count over a window, its own and another
one's, measured on real processes: a busy child, an idle one, and threads started inside the window."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from flightstack.usage import UsageMeter, cpu_seconds, thread_count

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _child(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code])


@linux_only
def test_a_busy_child_uses_a_cpu_and_a_sleeping_one_none():
    busy = _child("import time\nend = time.monotonic() + 30\nwhile time.monotonic() < end: pass")
    idle = _child("import time\ntime.sleep(30)")
    try:
        time.sleep(0.3)  # both past their start-up
        meters = {name: UsageMeter(child.pid).start() for name, child in (("busy", busy), ("idle", idle))}
        time.sleep(1.0)
        busy_share = meters["busy"].result()
        idle_share = meters["idle"].result()
    finally:
        for child in (busy, idle):
            child.kill()
            child.wait()
    # The busy child spins on one CPU (a loaded host may lend it less, never much more than one).
    assert busy_share["cpu_share"] is not None and 0.3 < busy_share["cpu_share"] <= 1.1
    assert idle_share["cpu_share"] is not None and idle_share["cpu_share"] < 0.05
    assert busy_share["threads"] == 1 and busy_share["wall_s"] >= 1.0
    assert cpu_seconds(busy.pid) is None and thread_count(busy.pid) is None  # gone: unreadable, no error


@linux_only
def test_this_process_counts_the_threads_started_inside_the_window_and_its_own_cpu_time():
    meter = UsageMeter().start()
    stop = threading.Event()
    workers = [threading.Thread(target=stop.wait) for _ in range(3)]
    for worker in workers:
        worker.start()
    before = time.process_time()
    while time.process_time() - before < 0.2:  # burn 0.2 s of this process's CPU
        pass
    meter.sample()
    stop.set()
    for worker in workers:
        worker.join()
    result = meter.result()
    assert result["threads"] >= 4  # the three workers at the sample, and this thread
    assert result["cpu_s"] is not None and result["cpu_s"] >= 0.15
    assert 0 < result["cpu_share"] <= 1.1


def test_a_process_never_read_has_no_cpu_figures():
    result = UsageMeter(pid=2**22 + 12345).start().result()  # beyond any pid this system hands out
    assert result["cpu_s"] is None and result["cpu_share"] is None and result["threads"] is None
