"""The flight log: round trip, flushing while open, tolerance of a crash's partial last record, refusal of
other damage, and a real flight killed with SIGKILL whose log is read afterwards."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from flightstack.flightlog import LOG_FORMAT, FlightLog, FlightLogError, read_log
from flightstack.safety import SafetyState


class StepClock:
    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


def test_records_round_trip_with_arrays_enums_and_non_finite_values(tmp_path):
    path = tmp_path / "log.jsonl"
    with FlightLog(path, {"drone_id": 3, "obs_spec": "swarm-obs-v1/x"}) as log:
        log.write({"tick": 0, "position_m": np.array([1.0, 2.0, 3.5]), "action": np.array([[np.nan, 1.0]])})
        log.write({"tick": 1, "state": SafetyState.HOLD, "count": np.int64(4), "pair": (1, 2.5)})
        log.write({"event": "stop", "reason": "done"})
    contents = read_log(path)
    assert contents.header == {"format": LOG_FORMAT, "drone_id": 3, "obs_spec": "swarm-obs-v1/x"}
    assert not contents.truncated and contents.truncated_bytes == 0
    assert len(contents.records) == 3 and [r["tick"] for r in contents.ticks()] == [0, 1]
    first, second = contents.ticks()
    assert first["position_m"] == [1.0, 2.0, 3.5] and np.isnan(first["action"][0][0])
    assert second == {"tick": 1, "state": "hold", "count": 4, "pair": [1, 2.5]}
    assert contents.records[-1]["event"] == "stop"


def test_series_stacks_one_field_of_every_tick(tmp_path):
    path = tmp_path / "log.jsonl"
    with FlightLog(path, {}) as log:
        for k in range(4):
            log.write({"tick": k, "position_m": [k, 0.0, 1.0]})
    series = read_log(path).series("position_m")
    assert series.shape == (4, 3) and series[:, 0].tolist() == [0, 1, 2, 3]


def test_the_log_reaches_the_file_within_the_flush_interval_while_open(tmp_path):
    path = tmp_path / "log.jsonl"
    clock = StepClock()
    log = FlightLog(path, {"drone_id": 0}, flush_interval_s=1.0, clock=clock)
    try:
        assert read_log(path).records == []  # the header is on disk at once
        for k in range(10):
            clock.t_s = 0.1 * k
            log.write({"tick": k})
        assert len(read_log(path).records) < 10  # buffered: not yet a second since the last flush
        clock.t_s = 1.0
        log.write({"tick": 10})
        assert len(read_log(path).records) == 11
    finally:
        log.close()
        log.close()  # harmless twice


def test_a_partial_last_record_is_reported_and_skipped(tmp_path):
    path = tmp_path / "log.jsonl"
    with FlightLog(path, {"drone_id": 0}) as log:
        for k in range(3):
            log.write({"tick": k, "x": [0.5] * 8})
    whole = path.read_bytes()
    path.write_bytes(whole + b'{"tick":3,"x":[0.5,0.')
    contents = read_log(path)
    assert contents.truncated and contents.truncated_bytes == len(b'{"tick":3,"x":[0.5,0.')
    assert [r["tick"] for r in contents.ticks()] == [0, 1, 2]


def test_damage_a_crash_cannot_cause_is_refused(tmp_path):
    path = tmp_path / "log.jsonl"
    with FlightLog(path, {"drone_id": 0}) as log:
        log.write({"tick": 0})
        log.write({"tick": 1})
    lines = path.read_bytes().split(b"\n")
    lines[1] = b'{"tick": 0'
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(FlightLogError, match=":2: not a JSON record"):
        read_log(path)
    path.write_text('{"format": "something-else"}\n')
    with pytest.raises(FlightLogError, match="format"):
        read_log(path)
    path.write_text('{"format": "flightstack-')
    with pytest.raises(FlightLogError, match="no complete header"):
        read_log(path)


def test_an_existing_log_is_never_overwritten(tmp_path):
    path = tmp_path / "log.jsonl"
    FlightLog(path, {}).close()
    with pytest.raises(FileExistsError):
        FlightLog(path, {})
    with pytest.raises(ValueError, match="closed"):
        log = FlightLog(tmp_path / "other.jsonl", {})
        log.close()
        log.write({"tick": 0})


@pytest.mark.slow
def test_a_flight_killed_with_sigkill_leaves_a_readable_log(tmp_path):
    """A real `flightstack fly` (two loops, real Zenoh, the simulator in real time) killed mid-flight."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "flightstack.cli", "fly", "--scenario", "waypoints", "--realtime"]
    command += ["--drones", "2", "--duration-s", "30", "--out", str(out)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    log_path = out / "drone_1.jsonl"
    try:
        deadline = time.monotonic() + 40.0
        ticks = 0
        while ticks < 100:  # about two seconds of flight, so at least one periodic flush has happened
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "the flight did not log 100 ticks in time"
            time.sleep(0.2)
            if log_path.exists():
                ticks = len(read_log(log_path).ticks())
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)
        process.stderr.close()
    assert process.returncode == -signal.SIGKILL
    assert not (out / "metrics.json").exists()  # it never finished
    contents = read_log(log_path)
    assert contents.header["drone_id"] == 1 and contents.header["mode"] == "realtime"
    ticks = contents.ticks()
    assert len(ticks) >= 100
    assert [r["tick"] for r in ticks] == list(range(len(ticks)))  # every complete record, in order
    assert all("stop" != r.get("event") for r in contents.records)  # killed, not stopped
    assert {"position_m", "observation", "action", "safety", "lateness_s"} <= set(ticks[-1])
    assert read_log(out / "drone_0.jsonl").header["drone_id"] == 0
