"""SITL vehicles against a raw pymavlink client: garbage and malformed MAVLink never crash a vehicle, every
command is acknowledged (UNSUPPORTED when unknown), a lost offboard stream triggers the failsafe, lockstep
steps only when told, and the `sim-bullet sitl` command has a headless short form."""

from __future__ import annotations

import json
import math
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from sim_bullet.cli import main
from sim_bullet.sitl import SitlConfig, SitlServer
from sim_bullet.sitl.params import encode_value
from sim_bullet.sitl.px4_modes import Mode
from sim_bullet.sitl.server import JOURNAL_SCHEMA, read_journal
from tests.mavlink_client import RawClient, running_vehicle
from tests.support import REPO

NO_OBSTACLES = {"arena.obstacles": None}


@pytest.fixture
def vehicle():
    with running_vehicle(NO_OBSTACLES) as running:
        yield running


@pytest.fixture
def vehicle_near_the_east_wall():
    """The formation arena's only drone spawned 1.2 m west of the east wall (6 m arena), within ray range."""
    spawn = {"swarm.drones": 1, "swarm.spawn.center_m": [1.8, 0.0], "swarm.spawn.size_m": [0.0, 0.0]}
    with running_vehicle({**NO_OBSTACLES, **spawn}) as running:
        yield running


def _frame_v2(msg_id: int, payload: bytes, crc_extra: int | None = None, seq: int = 0) -> bytes:
    """A MAVLink 2 frame built by hand, with a right or a wrong checksum."""
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, 255, 190, msg_id & 0xFFFF, msg_id >> 16)
    crc = x25crc(header[1:] + payload)
    if crc_extra is not None:
        crc.accumulate(struct.pack("<B", crc_extra))
    return header + payload + struct.pack("<H", crc.crc)


def test_garbage_and_malformed_mavlink_never_crash_a_vehicle(vehicle):
    server, client = vehicle
    rng = np.random.default_rng(1)
    m = client.mav
    good_command = m.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0).pack(m)
    garbage = [rng.bytes(int(n)) for n in rng.integers(0, 300, 200)]
    garbage += [b"", b"\xfd", b"\xfe" * 5000, bytes(65000), b"\xfd" + rng.bytes(400)]
    garbage += [good_command[: len(good_command) // 2]]  # truncated frame
    broken_crc = bytearray(good_command)
    broken_crc[-1] ^= 0xFF
    garbage.append(bytes(broken_crc))
    garbage.append(_frame_v2(60001, rng.bytes(40)))  # unknown message id
    garbage.append(_frame_v2(mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, rng.bytes(3), 152))  # short payload, right CRC
    nan, inf = float("nan"), float("inf")
    nonsense = [
        m.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, nan, nan, nan, nan, nan, nan),
        m.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, inf, -inf, nan, 0, 0, 0, 0),
        m.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, nan, nan, 0, 0, 0, 0, 0),
        m.command_int_encode(1, 1, 0, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, nan, nan, nan, nan, 2**31 - 1, 0, nan),
        m.set_position_target_local_ned_encode(0, 1, 1, 1, 0x9C7, 0, 0, 0, nan, inf, 0, 0, 0, 0, 0, 0),
        m.set_position_target_local_ned_encode(0, 1, 1, 77, 0x9F8, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0),
        m.param_set_encode(1, 1, b"\xff\xfe\x00garbage", nan, 9),
        m.param_request_read_encode(1, 1, b"NOPE", -1),
        m.param_request_read_encode(1, 1, b"", 30000),
        m.timesync_encode(0, -5),
    ]
    for message in nonsense:
        client.send(message)
    client.pump(0.3)
    for k, data in enumerate(garbage):  # paced, so that the kernel's receive buffer does not drop any
        client.send_raw(data)
        if k % 20 == 0:
            client.pump(0.01)
    client.pump(0.5)
    assert server._thread is not None and server._thread.is_alive()
    links = server.vehicles[0].links
    assert sum(link.stats.dropped for link in links) >= 50
    # still flying software: answers, streams and obeys
    ack = client.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    version = client.wait_for(lambda msg: msg.get_type() == "AUTOPILOT_VERSION")
    assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert client.command(31337).result == mavlink2.MAV_RESULT_UNSUPPORTED  # unknown command: answered
    assert client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink2.MAV_RESULT_ACCEPTED
    heartbeat = client.wait_for(lambda msg: msg.get_type() == "HEARTBEAT" and msg.base_mode & 128)
    assert heartbeat.autopilot == mavlink2.MAV_AUTOPILOT_PX4 and heartbeat.type == mavlink2.MAV_TYPE_QUADROTOR
    acks = [msg for msg in client.received if msg.get_type() == "COMMAND_ACK"]
    assert {a.command for a in acks} >= {mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE}


@pytest.mark.slow
def test_lost_offboard_stream_triggers_the_failsafe(vehicle):
    server, client = vehicle
    m = client.mav
    client.send(m.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink2.MAV_PARAM_TYPE_REAL32))
    echo = client.wait_for(lambda msg: msg.get_type() == "PARAM_VALUE" and msg.param_id == "COM_OF_LOSS_T")
    assert echo.param_value == pytest.approx(0.5)
    client.send(m.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    action = client.wait_for(lambda msg: msg.get_type() == "PARAM_VALUE" and msg.param_id == "COM_OBL_RC_ACT")
    assert action.param_value == encode_value(0, mavlink2.MAV_PARAM_TYPE_INT32)  # bytewise int: hold here
    denied = client.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    assert denied.result == mavlink2.MAV_RESULT_DENIED  # no setpoint stream yet
    assert client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink2.MAV_RESULT_ACCEPTED

    climb = m.set_position_target_local_ned_encode(0, 1, 1, 1, 0x9C7, 0, 0, 0, 0, 0, -0.4, 0, 0, 0, 0, 0)
    entered = None
    for k in range(40):  # 2 s of setpoints at 20 Hz; offboard entered after the first few
        client.send(climb)
        if k == 5:
            client.send(m.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
        for msg in client.pump(0.05):
            if msg.get_type() == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_DO_SET_MODE:
                entered = msg.result
    assert entered == mavlink2.MAV_RESULT_ACCEPTED
    commander = server.vehicles[0].commander
    assert commander.mode is Mode.OFFBOARD and not commander.landed  # climbing on the setpoints
    t_lost = time.monotonic()
    failsafe = client.wait_for(lambda msg: msg.get_type() == "STATUSTEXT" and "Failsafe" in msg.text, 3.0)
    detected_s = time.monotonic() - t_lost
    heartbeat = client.wait_for(lambda msg: msg.get_type() == "HEARTBEAT" and msg.custom_mode != 6 << 16)
    assert heartbeat.custom_mode == Mode.AUTO_LOITER.custom_mode  # COM_OBL_RC_ACT 0 without RC: hold
    assert heartbeat.system_status == mavlink2.MAV_STATE_CRITICAL and heartbeat.base_mode & 128
    assert 0.4 < detected_s < 1.5, failsafe.text
    assert commander.failsafe == "offboard lost"


def test_lockstep_steps_only_when_told(vehicle):
    realtime, _ = vehicle  # for contrast: a realtime server steps itself and refuses to be stepped
    with pytest.raises(RuntimeError, match="lockstep"):
        realtime.step_world(1)
    client = RawClient()
    config = SitlConfig(offboard_ports=(client.port,), gcs_port=None, lockstep=True, scenario_overrides=NO_OBSTACLES)
    with SitlServer(config) as server:
        server.start()
        heartbeats = [msg for msg in client.pump(1.2) if msg.get_type() == "HEARTBEAT"]
        assert heartbeats, "no heartbeat while the world waits"  # wall-clock streams go on
        assert server.sim_time_s == 0.0 and server.ticks == 0
        server.step_world(48)
        assert server.ticks == 48 and server.sim_time_s == pytest.approx(1.0)
        time.sleep(0.3)
        assert server.ticks == 48  # and nothing more until told
    client.close()


def test_cli_sitl_headless(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["sitl", "--vehicles", "2", "--duration", "1.0", "--json", "--gcs-port", "0", "--offboard-port", str(port)]
    assert main([*argv, "--param", "MIS_TAKEOFF_ALT=1.5"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert [v["sysid"] for v in summary["vehicles"]] == [1, 2]
    assert summary["vehicles"][1]["links"]["offboard"]["remote"][1] == port + 1
    assert 0.7 < summary["sim_time_s"] < 1.3
    assert all(v["landed"] and not v["armed"] for v in summary["vehicles"])


def test_message_intervals_and_obstacle_distance_frame(vehicle_near_the_east_wall):
    server, client = vehicle_near_the_east_wall
    ack = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE, 20_000)  # 50 Hz
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    off = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR, -1)
    assert off.result == mavlink2.MAV_RESULT_ACCEPTED
    unknown = client.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 60000, 1000)
    assert unknown.result == mavlink2.MAV_RESULT_UNSUPPORTED
    client.pump(0.2)
    got = client.pump(1.0)
    kinds = [m.get_type() for m in got]
    assert 40 <= kinds.count("ATTITUDE") <= 60
    assert kinds.count("DISTANCE_SENSOR") == 0
    # OBSTACLE_DISTANCE is clockwise from forward (FRD): the ray towards the nearer east wall reads its distance
    obstacle = next(m for m in reversed(got) if m.get_type() == "OBSTACLE_DISTANCE")
    heading = next(m for m in reversed(got) if m.get_type() == "GLOBAL_POSITION_INT").hdg / 100.0
    v = server.vehicles[0]
    count = len(v.view.rays_m)
    assert obstacle.frame == mavlink2.MAV_FRAME_BODY_FRD and obstacle.increment_f == pytest.approx(360 / count)
    assert all(d == 65535 for d in obstacle.distances[count:])
    wall_east = server.scenario.arena.size_m[0] / 2 - server.scenario.arena.wall_thickness_m / 2
    to_east = wall_east - v.view.position_m[0]
    assert to_east < v.ray_max_range_m - 0.3, "test layout: the east wall must be in ray range"
    bearing = (90.0 - heading) % 360.0  # east, clockwise from the nose
    j = round(bearing / obstacle.increment_f) % count
    off_axis = math.radians(abs((bearing - j * obstacle.increment_f + 180) % 360 - 180))
    assert obstacle.distances[j] / 100 == pytest.approx(to_east / math.cos(off_axis), abs=0.1)
    behind = (j + count // 2) % count  # west: the far wall, out of range
    assert obstacle.distances[behind] == obstacle.max_distance + 1


def test_prearm_checks_deny_arming_on_a_critical_battery(vehicle):
    server, client = vehicle
    status = client.wait_for(lambda m: m.get_type() == "SYS_STATUS")
    assert status.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK
    server.battery.soc[0] = 0.05
    client.wait_for(lambda m: m.get_type() == "SYS_STATUS")  # one sent before the change, maybe
    status = client.wait_for(lambda m: m.get_type() == "SYS_STATUS")
    assert not status.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK
    assert not status.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    ack = client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink2.MAV_RESULT_DENIED
    text = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "Arming denied" in m.text)
    assert "battery" in text.text
    battery = client.wait_for(lambda m: m.get_type() == "BATTERY_STATUS", 2.5)
    assert battery.charge_state == mavlink2.MAV_BATTERY_CHARGE_STATE_CRITICAL and battery.battery_remaining == 5
    forced = client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)
    assert forced.result == mavlink2.MAV_RESULT_ACCEPTED  # force skips the checks, as PX4's does


@pytest.mark.slow
def test_a_sitl_killed_with_sigkill_leaves_its_ground_truth_up_to_the_kill(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "sitl"
    argv = ["sitl", "--vehicles", "2", "--gcs-port", "0", "--offboard-port", str(port), "--out", str(out)]
    process = subprocess.Popen([sys.executable, "-m", "sim_bullet.cli", *argv], cwd=REPO, stderr=subprocess.PIPE)
    journal = out / "flight.jsonl"
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and (not journal.exists() or journal.read_text().count("\n") < 60):
            assert process.poll() is None, process.stderr.read().decode() if process.stderr else ""
            time.sleep(0.1)
        killed_at = journal.read_text().count("\n")
    finally:
        process.kill()
        process.wait(timeout=10)
    record = read_journal(journal)
    assert record["drones"] == 2 and len(record["t_s"]) >= min(killed_at - 1, 60)
    assert np.all(np.diff(record["t_s"]) > 0) and record["t_s"][-1] >= 1.0  # a second of flight, in order
    assert record["pos_m"].shape == (len(record["t_s"]), 2, 3) and np.isfinite(record["pos_m"]).all()
    assert record["alive"].all()
    assert not (out / "flight.npz").exists()  # the clean exit's record was never written: the journal is it


def test_a_journal_cut_off_mid_line_reads_up_to_its_last_whole_line(tmp_path):
    path = tmp_path / "flight.jsonl"
    header = {"schema": JOURNAL_SCHEMA, "drones": 1, "tick_s": 0.02}
    rows = [{"t_s": 0.02 * k, "pos_m": [[0, 0, k]], "vel_m_s": [[0, 0, 1]], "alive": [True]} for k in range(3)]
    text = "\n".join(json.dumps(x) for x in [header, *rows]) + "\n"
    path.write_text(text + '{"t_s": 0.06, "pos_m": [[0, ')
    record = read_journal(path)
    assert not record["complete"] and record["pos_m"][:, 0, 2].tolist() == [0, 1, 2]
    path.write_text(text)
    assert read_journal(path)["complete"]
    path.write_text('{"schema": "swarm.state.v1"}\n')
    with pytest.raises(ValueError, match="not a SITL journal"):
        read_journal(path)
    path.write_text(text.replace('"t_s": 0.02,', "garbage", 1))
    with pytest.raises(ValueError, match="line 3 is not JSON"):
        read_journal(path)
