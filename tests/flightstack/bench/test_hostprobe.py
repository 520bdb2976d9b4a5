"""The host pause probe: its interval arithmetic on known intervals, and the real probe processes catching
a stop made on purpose (SIGSTOP for a known time: to a probe, a CPU that stood still)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from flightstack.bench.common import outside_pauses, read_pauses
from flightstack.bench.host import hostcheck_verdict, memory_monitor
from flightstack.bench.hostprobe import PROBE_SLEEP_S, PauseProbe, intersect, overlapping, probe_cpus
from flightstack.bench.swarm import LoopRecord, swarm_outside_pauses
from flightstack.bench.targets import target_row


def test_overlapping_marks_exactly_the_samples_a_pause_touches() -> None:
    pauses = np.array([[10.0, 12.0], [20.0, 20.5], [30.0, 40.0]])
    starts = np.array([0.0, 9.0, 11.0, 12.0, 13.0, 19.0, 20.2, 25.0, 29.0, 31.0, 41.0, 5.0, 12.0])
    ends = np.array([1.0, 10.5, 11.5, 13.0, 19.9, 21.0, 20.3, 29.0, 30.5, 32.0, 42.0, 50.0, 20.0])
    expected = [False, True, True, False, False, True, True, False, True, True, False, True, False]
    # [12, 13] only touches the first pause's end, [25, 29] ends on the third's start: neither overlaps
    assert overlapping(pauses, starts, ends).tolist() == expected
    assert not overlapping(np.zeros((0, 2)), starts, ends).any()


def test_a_host_pause_is_a_time_every_cpu_stopped() -> None:
    cpu0 = np.array([[0.0, 1.0], [2.0, 5.0], [6.0, 7.0]])
    cpu1 = np.array([[0.5, 2.5], [3.0, 4.0], [4.5, 6.5], [8.0, 9.0]])
    assert intersect(cpu0, cpu1).tolist() == [[0.5, 1.0], [2.0, 2.5], [3.0, 4.0], [4.5, 5.0], [6.0, 6.5]]
    assert intersect(cpu0, np.zeros((0, 2))).shape == (0, 2)
    assert intersect(cpu0, cpu0).tolist() == cpu0.tolist()


def test_outside_pauses_leaves_out_the_overlapped_samples() -> None:
    values = np.array([0.001, 0.002, 0.050, 0.003])
    starts = np.array([0.0, 1.0, 2.0, 3.0])
    stats = outside_pauses(values, starts, starts + values, np.array([[2.01, 2.04]]))
    assert stats["count"] == 3 and stats["max_ms"] == pytest.approx(3.0)
    assert stats["excluded_share"] == 0.25
    none_left = outside_pauses(values, starts, starts + values, np.array([[-1.0, 10.0]]))
    assert none_left["count"] == 0 and none_left["p99_ms"] is None and none_left["excluded_share"] == 1.0
    assert none_left["reason"] == "every sample overlapped a host pause"


def test_a_probe_that_stops_answering_leaves_a_reason_not_a_crash() -> None:
    def dead_probe() -> np.ndarray:
        raise RuntimeError("the host pause probe of CPU 0 died (exit code -9)")

    pauses = read_pauses(dead_probe)
    assert pauses == "host pauses unavailable: RuntimeError: the host pause probe of CPU 0 died (exit code -9) " + (
        f"(at test_hostprobe.py:{dead_probe.__code__.co_firstlineno + 1})"
    )
    stats = outside_pauses([0.001], [0.0], [0.001], pauses)
    assert stats["count"] == 0 and stats["reason"] == pauses and stats["excluded_share"] is None


def test_swarm_rows_place_ages_from_publish_to_use_and_ticks_from_deadline() -> None:
    record = LoopRecord()
    record.use(1, 0, 0.004, 0.001, sent_s=100.000)  # used at 100.004
    record.use(2, 0, 0.030, 0.001, sent_s=100.100)  # used at 100.130
    # tick 2: deadline 100.1, woke 100.12 (20 ms late), computed until 100.121
    record.lateness_s, record.deadlines_s, record.tick_ends_s = [0.0005, 0.02], [100.0, 100.1], [100.001, 100.121]
    record.compute_s = [0.0005, 0.001]
    # a pause after tick 2 woke: its compute and the second age are left out, its lateness is not
    out = swarm_outside_pauses([record], np.array([[100.1202, 100.1207]]))
    assert out["age"]["count"] == 1 and out["age"]["max_ms"] == pytest.approx(4.0)
    assert out["jitter"]["count"] == 2 and out["jitter"]["max_ms"] == pytest.approx(20.0)
    assert out["tick_compute"]["count"] == 1 and out["tick_compute"]["max_ms"] == pytest.approx(0.5)
    # a pause before it woke: its lateness is left out
    late = swarm_outside_pauses([record], np.array([[100.105, 100.118]]))
    assert late["jitter"]["count"] == 1 and late["jitter"]["max_ms"] == pytest.approx(0.5)
    assert late["tick_compute"]["count"] == 2


def test_targets_are_met_on_everything_and_say_the_share_left_out() -> None:
    measured = {"p99_ms": 14.0}
    row = target_row("jitter_p99_6_loops", "jitter", measured, {"p99_ms": 1.5, "excluded_share": 0.04})
    assert row["met"] is False and row["met_outside_host_pauses"] is True
    assert row["measured_ms"] == 14.0 and row["measured_outside_host_pauses_ms"] == 1.5
    assert row["excluded_share"] == 0.04
    assert "met_outside_host_pauses" not in target_row("jitter_p99_6_loops", "jitter", measured, None)
    unmeasured = target_row("jitter_p99_6_loops", "jitter", {"p99_ms": None, "reason": "no tick was recorded"}, None)
    assert unmeasured["met"] is False and unmeasured["reason"] == "no tick was recorded"


def _stop_for(processes, seconds: float) -> tuple[float, float]:
    for process in processes:
        os.kill(process.pid, signal.SIGSTOP)
    stopped = time.monotonic()
    time.sleep(seconds)
    resumed = time.monotonic()
    for process in processes:
        os.kill(process.pid, signal.SIGCONT)
    return stopped, resumed


def test_the_probe_records_a_stop_of_known_length() -> None:
    with PauseProbe() as probe:
        assert len(probe.processes) == len(probe_cpus()) >= 1
        time.sleep(0.3)  # the probes are up and waking every PROBE_SLEEP_S
        # every probe stopped: to the probe, the whole machine stood still
        stopped, resumed = _stop_for(probe.processes, 0.15)
        time.sleep(0.05)
        so_far = probe.pauses()
    result = probe.result
    assert result is not None and not any(p.is_alive() for p in probe.processes)
    lengths = so_far[:, 1] - so_far[:, 0]
    longest = so_far[np.argmax(lengths)]
    # the pause holds the stop (each probe slept up to PROBE_SLEEP_S before it and woke after it)
    assert longest[0] <= stopped + 1e-3 and longest[1] >= resumed - 1e-3
    assert longest[0] >= stopped - PROBE_SLEEP_S - 0.05
    assert 0.14 <= lengths.max() <= 1.0
    assert len(result.pauses_s) >= len(so_far)  # stop() returns everything, what pauses() had included
    summary = result.summary()
    assert summary["pauses"] == len(result.pauses_s) and summary["pause_max_ms"] >= 140
    assert 0 < summary["paused_share"] < 1 and result.wakes > 50
    assert len(summary["cpu_stopped_share"]) == len(probe.processes)
    assert all(share >= summary["paused_share"] for share in summary["cpu_stopped_share"])
    assert summary["priority"] in ("normal", "SCHED_FIFO 99")


@pytest.mark.skipif(len(probe_cpus()) < 2, reason="needs two CPUs to stop one alone")
def test_one_cpu_stopping_is_no_host_pause() -> None:
    cpus = probe_cpus()[:2]
    # Keep the second CPU busy: a virtual CPU left idle halts, and its host may take milliseconds to run
    # it again on a timer (itself a stop, and a real one); a busy CPU runs its probe on time.
    spinner = subprocess.Popen(
        [sys.executable, "-c", "while True: pass"], preexec_fn=lambda: os.sched_setaffinity(0, {cpus[1]})
    )
    try:
        with PauseProbe(cpus=cpus) as probe:
            time.sleep(0.3)
            stopped, resumed = _stop_for(probe.processes[:1], 0.15)
            time.sleep(0.05)
    finally:
        spinner.kill()
        spinner.wait()
    result = probe.result
    first_cpu = result.cpu_stops_s[0]
    assert ((first_cpu[:, 0] <= stopped + 1e-3) & (first_cpu[:, 1] >= resumed - 1e-3)).any()
    # the other CPU ran on: of the stop's 150 ms only what the machine itself paused counts, not the whole
    # stop (a virtual machine may pause on its own meanwhile, so a little of it can count)
    paused = intersect(result.pauses_s, np.array([[stopped, resumed]]))
    assert (paused[:, 1] - paused[:, 0]).sum() < 0.12


def test_the_probes_exit_with_their_parent_gone() -> None:
    probe = PauseProbe().start()
    for cpu_probe in probe._probes:
        cpu_probe.conn.close()  # what the parent's death does to the pipe
    for process in probe.processes:
        process.join(timeout=5.0)
        assert not process.is_alive()


def test_bad_probe_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="sleep_s"):
        PauseProbe(sleep_s=0)
    with pytest.raises(ValueError, match="threshold_s"):
        PauseProbe(threshold_s=float("nan"))
    with pytest.raises(RuntimeError, match="not started"):
        PauseProbe().stop()


def test_the_kernel_memory_monitor_is_read_from_sysfs(tmp_path) -> None:
    context = tmp_path / "0" / "contexts" / "0"
    (context / "monitoring_attrs" / "intervals").mkdir(parents=True)
    (context / "schemes" / "0").mkdir(parents=True)
    (tmp_path / "0" / "state").write_text("on\n")
    (context / "operations").write_text("paddr\n")
    (context / "monitoring_attrs" / "intervals" / "sample_us").write_text("500000\n")
    (context / "monitoring_attrs" / "intervals" / "aggr_us").write_text("5000000\n")
    (context / "schemes" / "0" / "action").write_text("pageout\n")
    (tmp_path / "1" / "contexts").mkdir(parents=True)
    (tmp_path / "1" / "state").write_text("off\n")  # a monitor that is off is not reported
    assert memory_monitor(tmp_path) == [
        {"kdamond": 0, "operations": "paddr", "sample_ms": 500.0, "aggregation_ms": 5000.0, "actions": ["pageout"]}
    ]
    assert memory_monitor(tmp_path / "absent") is None


@pytest.mark.slow
def test_hostcheck_reports_the_pauses_the_floor_and_a_verdict(capsys) -> None:
    import json

    from flightstack import cli

    code = cli.main(["hostcheck", "--seconds", "1", "--json"])
    result = json.loads(capsys.readouterr().out)
    floor = result["scheduler_floor"]
    assert result["benchmark"] == "flightstack.hostcheck" and floor["loops"] == 6 and floor["lateness"]["count"] > 200
    assert result["fit"] is (floor["lateness"]["p99_ms"] <= result["target_ms"] == 2.0)
    assert code == (0 if result["fit"] else 1)
    assert result["verdict"].startswith("fit:" if result["fit"] else "not fit:")
    assert result["host_pauses"]["window_s"] >= 1.0 and "memory_monitor" in result["machine"]


def test_the_hostcheck_verdict_names_the_cause() -> None:
    host = {"paused_share": 0.06, "pause_max_ms": 64.0}
    assert hostcheck_verdict(1.2, 1.1, host, 2.0).startswith("fit: empty loops wake within 1.20 ms")
    stops = hostcheck_verdict(12.0, 1.2, host, 2.0)
    assert stops.startswith("not fit: the machine itself stops (6.0 % of the time, longest 64 ms)")
    assert hostcheck_verdict(12.0, 5.0, host, 2.0).startswith("not fit: loops wake 5.00 ms late p99 even between")
    assert "12.00 ms" in hostcheck_verdict(12.0, None, host, 2.0)
    assert hostcheck_verdict(None, None, {"error": "no probe"}, 2.0, "no deadline was waited for") == (
        "not measured: no deadline was waited for"
    )
