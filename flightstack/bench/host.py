"""The machine under the bench: what it is and how busy it was, its own pauses (`hostprobe`), and
`flightstack hostcheck`, which asks whether it is punctual enough for 50 Hz loops at all.

A timing figure is only as good as the machine that gave it, so every result names the machine: its CPU,
the versions of the parts that run in a tick, the load and CPU pressure at the start and the end, and the
kernel's memory monitors (where one runs, its sampling can stop the machine on a fixed grid). The pause
probe runs alongside the measurements; a probe that cannot start or dies leaves the measurements standing
and says why in `host_pauses`.
"""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path

from .common import failure
from .hostprobe import PauseProbe, ProbeResult
from .jitter import JITTER_DRONES, run_floor
from .targets import TARGETS_MS

DAMON_ADMIN = Path("/sys/kernel/mm/damon/admin/kdamonds")


def machine() -> dict:
    """What ran the bench, and how busy the machine was when it started."""
    from importlib.metadata import PackageNotFoundError, version

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": installed("numpy"),
        "onnxruntime": installed("onnxruntime"),
        "zenoh": installed("eclipse-zenoh"),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "cpu_pressure_start": cpu_pressure(),
        "memory_monitor": memory_monitor(),
    }


def memory_monitor(root: Path = DAMON_ADMIN) -> list[dict] | None:
    """The kernel's DAMON memory monitors that are on (Linux), None where the kernel has none. A monitor
    that samples physical memory with a pageout scheme can stop the whole machine on its sampling grid, so
    a result that shows pauses on such a grid can name their cause. Each: its operations, sampling and
    aggregation intervals, actions."""

    def read(path: Path) -> str:
        try:
            return path.read_text().strip()
        except OSError:
            return ""

    if not root.is_dir():
        return None
    monitors = []
    for kdamond in sorted(p for p in root.iterdir() if p.name.isdigit()):
        if read(kdamond / "state") != "on":
            continue
        for context in sorted(p for p in (kdamond / "contexts").glob("[0-9]*")):
            intervals = context / "monitoring_attrs" / "intervals"
            sample, aggregate = read(intervals / "sample_us"), read(intervals / "aggr_us")
            monitors.append(
                {
                    "kdamond": int(kdamond.name),
                    "operations": read(context / "operations"),
                    "sample_ms": int(sample) / 1e3 if sample.isdigit() else None,
                    "aggregation_ms": int(aggregate) / 1e3 if aggregate.isdigit() else None,
                    "actions": [read(scheme / "action") for scheme in sorted(context.glob("schemes/[0-9]*"))],
                }
            )
    return monitors


def cpu_pressure() -> float | None:
    """Linux PSI: share (%) of the last 10 s in which some runnable task waited for a CPU; None elsewhere."""
    try:
        line = Path("/proc/pressure/cpu").read_text().splitlines()[0]
        return float(dict(item.split("=") for item in line.split()[1:])["avg10"])
    except (OSError, IndexError, KeyError, ValueError):
        return None


def start_probe(cpus: list[int] | None = None) -> tuple[PauseProbe | None, str]:
    """A started `PauseProbe` and "", or None and why it could not start (the bench then measures without)."""
    try:
        return PauseProbe(cpus=cpus).start(), ""
    except Exception as exc:  # a machine that refuses the probe still gets its measurements
        return None, f"the host pause probe did not start: {failure(exc)}"


def stop_probe(probe: PauseProbe) -> tuple[dict, ProbeResult | None]:
    """The probe's summary and its ProbeResult, or {"error": why} and None when it failed."""
    try:
        result = probe.stop()
    except Exception as exc:  # the measurements stand; the pause record is what is lost
        return {"error": f"the host pause probe failed: {failure(exc)}"}, None
    return result.summary(), result


def run_hostcheck(seconds: float = 10.0) -> dict:
    """`flightstack hostcheck`: is this machine punctual enough for 50 Hz loops at all? The host pause probe
    and the scheduler floor (`JITTER_DRONES` empty loops) for `seconds`, no Zenoh, no policy; a verdict
    against the jitter target."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be > 0, got {seconds}")
    info = machine()
    probe, error = start_probe()
    try:
        floor = run_floor(JITTER_DRONES, seconds, pauses=probe.pauses if probe is not None else None)
    finally:
        host = stop_probe(probe)[0] if probe is not None else {"error": error}
    target = TARGETS_MS["jitter_p99_6_loops"]
    raw = floor["lateness"]["p99_ms"]
    outside = floor.get("outside_host_pauses", {}).get("lateness", {}).get("p99_ms")
    return {
        "benchmark": "flightstack.hostcheck",
        "seconds": seconds,
        "machine": info,
        "host_pauses": host,
        "scheduler_floor": floor,
        "target_ms": target,
        "fit": raw is not None and raw <= target,
        "verdict": hostcheck_verdict(raw, outside, host, target, floor["lateness"].get("reason", "")),
    }


def hostcheck_verdict(
    raw_ms: float | None, outside_ms: float | None, host: dict, target_ms: float, reason: str = ""
) -> str:
    """One line: fit (empty loops' p99 lateness within the target), not fit because the machine stops
    (within the target between its pauses), not fit even between pauses, or not measured (with why)."""
    if raw_ms is None:
        return f"not measured: {reason or 'no empty-loop wake-up was recorded'}"
    if raw_ms <= target_ms:
        return f"fit: empty loops wake within {raw_ms:.2f} ms p99 (target {target_ms:g} ms)"
    if outside_ms is not None and outside_ms <= target_ms and "paused_share" in host:
        return (
            f"not fit: the machine itself stops ({100 * host['paused_share']:.1f} % of the time, longest "
            f"{host['pause_max_ms'] or 0:.0f} ms); between its pauses loops wake within {outside_ms:.2f} ms p99"
        )
    late = raw_ms if outside_ms is None else outside_ms
    return f"not fit: loops wake {late:.2f} ms late p99 even between the machine's pauses (target {target_ms:g} ms)"
