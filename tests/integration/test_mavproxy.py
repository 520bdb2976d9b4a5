"""MAVProxy 1.8, a second real ground station, on the GCS link of `sim-bullet sitl --vehicles 1`: it connects,
names the PX4 mode, downloads every parameter (its MAVLink FTP attempt refused at once, as PX4 refuses
ArduPilot's @PARAM file) and reports no fence breach; and it uploads a QGC WPL 110 mission with `wp load`,
arms and starts it, and the simulated vehicle flies through every waypoint and lands.

MAVProxy is a test-only dependency (`pip install --no-deps -r requirements-gcs-test.txt`); without it these
tests are skipped. The SITL runs as the command-line user runs it, on free UDP ports chosen at run time."""

from __future__ import annotations

import contextlib
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.mavutil import px4_map

from flightstack.profile import load_profile
from sim_bullet.sitl import GeoOrigin
from sim_bullet.sitl.params import default_params
from sim_bullet.sitl.server import read_journal
from tests.mavproxy_client import MavProxy, mavproxy_available
from tests.support import free_udp_ports

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not mavproxy_available(),
        reason="MAVProxy not installed (test-only: pip install --no-deps -r requirements-gcs-test.txt)",
    ),
]

ORIGIN = GeoOrigin()
PROFILE = "cf21"  # the profile of the test scenario (tests/conftest.py BASE_SCENARIO)
TAKEOFF_ALT_M = 2.0
# East and north of the spawn point, at TAKEOFF_ALT_M: 3 m apart, their leg 1 m from the takeoff point
WAYPOINTS_EN_M = ((1.5, 1.0), (-1.5, 1.0))
REACHED_M = 0.25  # NAV_ACC_RAD (0.15 m) plus the track's overshoot at a corner


@contextlib.contextmanager
def sitl(tmp_path: Path, scenario: str, *extra: str) -> Iterator[tuple[int, Path]]:
    """`sim-bullet sitl --vehicles 1` on free ports, writing its journal under tmp_path: yields (GCS port, out
    folder). Stopped with SIGINT (its Ctrl-C), killed if it does not end within 30 s; a failing test prints the
    end of its log."""
    gcs_port, offboard_port = free_udp_ports(2)
    out = tmp_path / "sitl"
    home = [format(v, ".7f") for v in (ORIGIN.latitude_deg, ORIGIN.longitude_deg, ORIGIN.altitude_m)]
    command = [sys.executable, "-m", "sim_bullet.cli", "sitl", "--vehicles", "1", "--scenario", scenario,
               "--gcs-port", str(gcs_port), "--offboard-port", str(offboard_port), "--home", *home,
               "--out", str(out), *extra]  # fmt: skip
    with open(tmp_path / "sitl.log", "w") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, text=True)
        try:
            yield gcs_port, out
        except BaseException:
            print(f"--- sitl.log (end)\n{(tmp_path / 'sitl.log').read_text()[-3000:]}")
            raise
        finally:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def read_parm(path: Path) -> dict[str, float]:
    """MAVProxy's saved parameter file: one `NAME value` a line."""
    rows = (line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#"))
    return {name: float(value) for name, value, *_ in rows}


def test_mavproxy_connects_names_the_mode_and_downloads_every_parameter(tmp_path, write_scenario):
    with sitl(tmp_path, write_scenario()) as (gcs_port, _), MavProxy(gcs_port, tmp_path / "mavproxy") as gcs:
        gcs.expect(r"Detected vehicle 1:1", 15.0)
        connected = time.monotonic()
        mode = gcs.expect(r"^Mode (\S+)$", 5.0).group(1)
        count = int(gcs.expect(r"^Received (\d+) parameters", 30.0).group(1))
        time.sleep(max(0.0, connected + 3.0 - time.monotonic()))  # SYS_STATUS streams for at least 3 s
        breaches = gcs.seen(r"fence breach")
        ftp_timeouts = gcs.seen(r"FTP: request timed out")
        log = "\n".join(gcs.lines)
    assert mode in px4_map, log  # a PX4 mode by its name (AUTO_LOITER is LOITER), not UNKNOWN
    expected = {p.name: p.value for p in default_params(load_profile(PROFILE), sysid=1)}
    assert count == len(expected), log
    saved = read_parm(tmp_path / "mavproxy" / "mav.parm")
    assert set(saved) == set(expected)
    # INT32 values arrive bit-cast in PARAM_VALUE's float, as PX4 sends them; MAVProxy decodes them so
    assert saved == pytest.approx(expected, rel=1e-6, abs=1e-6)
    assert not breaches, f"MAVProxy reports a fence breach: SYS_STATUS says the geofence is unhealthy\n{log}"
    # MAVProxy first asks for ArduPilot's @PARAM/param.pck over MAVLink FTP; PX4 answers with a NAK at once
    assert not ftp_timeouts, f"the vehicle left MAVProxy's FTP request unanswered\n{log}"


def mission_file(path: Path, spawn_enu: np.ndarray) -> list[np.ndarray]:
    """A QGC WPL 110 mission for PX4 (no home item at seq 0): take off above the spawn point, two waypoints,
    land on the second. Returns the points it must pass, world ENU (z above the spawn point's home)."""
    passes = [spawn_enu + (0.0, 0.0, TAKEOFF_ALT_M)]
    passes += [spawn_enu + (east, north, TAKEOFF_ALT_M) for east, north in WAYPOINTS_EN_M]
    frame = 3  # MAV_FRAME_GLOBAL_RELATIVE_ALT
    items = [(22, passes[0], TAKEOFF_ALT_M), (16, passes[1], TAKEOFF_ALT_M), (16, passes[2], TAKEOFF_ALT_M),
             (21, passes[2], 0.0)]  # fmt: skip  # NAV_TAKEOFF, NAV_WAYPOINT, NAV_WAYPOINT, NAV_LAND
    lines = ["QGC WPL 110"]
    for seq, (command, point, alt) in enumerate(items):
        lat, lon, _ = ORIGIN.to_global(point)
        fields = [seq, int(seq == 0), frame, command, 0, 0, 0, 0, f"{lat:.8f}", f"{lon:.8f}", alt, 1]
        lines.append("\t".join(str(f) for f in fields))
    path.write_text("\n".join(lines) + "\n")
    return passes


def test_mavproxy_uploads_a_mission_that_the_vehicle_flies(tmp_path, write_scenario):
    scenario = write_scenario(**{"arena.size_m": [8.0, 6.0], "arena.height_m": 3.0})
    started = time.monotonic()
    with sitl(tmp_path, scenario, "--lockstep", "--speed", "3") as (gcs_port, out):
        with MavProxy(gcs_port, tmp_path / "mavproxy") as gcs:
            gcs.expect(r"Detected vehicle 1:1", 15.0)
            spawn = read_journal(out / "flight.jsonl")["pos_m"][0, 0]
            passes = mission_file(tmp_path / "mission.txt", spawn)
            gcs.send(f"wp load {tmp_path / 'mission.txt'}")
            gcs.expect(r"^Loaded 4 waypoints from", 5.0)
            gcs.expect(r"^Sent all 4 waypoints", 10.0)
            assert gcs.expect(r"^Got MISSION_ACK: TYPE_MISSION: (\w+)", 5.0).group(1) == "ACCEPTED"
            gcs.send("arm throttle")
            gcs.expect(r"^ARMED$", 5.0)
            # `mode MISSION` fails in MAVProxy 1.8.75 on PX4 (it passes pymavlink's mode tuple as a float), so
            # the mode change is typed as the command it means: DO_SET_MODE, custom mode AUTO (4) / MISSION (4)
            gcs.send("long DO_SET_MODE 1 4 4")
            assert gcs.expect(r"^Got COMMAND_ACK: DO_SET_MODE: (\w+)", 5.0).group(1) == "ACCEPTED"
            gcs.expect(r"^DISARMED$", 60.0)  # landed, then disarmed by the land detector
            log = "\n".join(gcs.lines)
    flight_s = time.monotonic() - started
    journal = read_journal(out / "flight.jsonl")
    track = journal["pos_m"][:, 0]
    distances = [np.linalg.norm(track - point, axis=1) for point in passes]
    misses = [float(d.min()) for d in distances]
    assert max(misses) < REACHED_M, f"closest approach to takeoff point and waypoints {misses} m\n{log}"
    reached = [int(np.argmax(d < REACHED_M)) for d in distances]  # the first tick within REACHED_M of each
    assert reached == sorted(reached), f"takeoff point and waypoints reached out of order, at ticks {reached}"
    end, speed = track[-1], float(np.linalg.norm(journal["vel_m_s"][-1, 0]))
    assert end[2] - spawn[2] < 0.05 and speed < 0.05, f"not landed at the end: at {end}, {speed:.2f} m/s"
    assert math.dist(end[:2], passes[-1][:2]) < REACHED_M, f"landed at {end}, not at {passes[-1]}"
    print(f"\nMAVProxy mission: upload, flight and landing in {flight_s:.1f} s wall, misses {np.round(misses, 3)} m")
