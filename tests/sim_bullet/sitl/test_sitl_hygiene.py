"""SITL link hygiene against an intruder on the same network (raw pymavlink, real UDP on loopback): a foreign
sender and a datagram flood cannot take a vehicle's telemetry from the client that owns its link, only the
ground-station system ids may command a vehicle, HEARTBEAT cannot be switched off, out-of-range fields are
refused instead of crashing the server, and a field fuzz of every handled message leaves every vehicle
alive, streaming and able to fly."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_bullet.sitl import SitlConfig, SitlServer
from sim_bullet.sitl.px4_modes import FORCE_MAGIC
from sim_bullet.sitl.vehicle import GEO_LIMIT_M, enable_signing
from tests.mavlink_client import RawClient, running_vehicle

NO_OBSTACLES = {"arena.obstacles": None, "sensors.noise": False}
HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
ACCEPTED, DENIED = mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED


@pytest.fixture
def vehicle():
    with running_vehicle(NO_OBSTACLES) as running:
        yield running


def heartbeat_times(client: RawClient, seconds: float, sysid: int | None = None) -> list[float]:
    """When each HEARTBEAT (of `sysid`, or any) arrived over the next `seconds`."""
    times = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for message in client.pump(0.01):
            if message.get_type() == "HEARTBEAT" and sysid in (None, message.get_srcSystem()):
                times.append(time.monotonic())
    return times


def test_a_foreign_sender_and_a_flood_do_not_take_the_telemetry_from_its_owner(vehicle):
    server, owner = vehicle
    link = server.vehicles[0].links[0]
    assert owner.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, HEARTBEAT, 100_000).result == ACCEPTED  # 10 Hz
    intruder = RawClient()
    intruder.vehicle = owner.vehicle
    rng = np.random.default_rng(3)
    m = intruder.mav
    try:
        started, beats, sent = time.monotonic(), [], 0
        while time.monotonic() - started < 2.0:
            for _ in range(20):  # valid MAVLink from a ground-station id, garbage, and a bid to mute the link
                intruder.send(m.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0))
                intruder.send_raw(rng.bytes(60))
                intruder.send(
                    m.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, HEARTBEAT, -1, 0, 0, 0, 0, 0)
                )
                sent += 3
            beats += [t for t in heartbeat_times(owner, 0.02)]
        ended = time.monotonic()
        heard_by_intruder = intruder.pump(0.3)
    finally:
        intruder.close()
    gaps = np.diff([started, *beats, ended])
    assert len(beats) >= 12 and gaps.max() < 0.4, gaps.max()  # the owner kept its 10 Hz heartbeat throughout
    assert heard_by_intruder == []  # the vehicle never answered the intruder
    assert link.remote == ("127.0.0.1", owner.port)
    assert link.interval_s[HEARTBEAT] == pytest.approx(0.1)  # the intruder's interval was never applied
    assert link.stats.foreign >= 0.9 * sent  # counted (a few may be lost in the kernel's buffer)


def test_only_the_ground_station_system_ids_may_command_a_vehicle(vehicle):
    server, owner = vehicle
    v = server.vehicles[0]
    m = owner.mav
    for sysid in (1, 77, 0):  # the vehicle's own id (spoofed), a stranger's, the broadcast id
        m.srcSystem = sysid
        owner.send(m.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, FORCE_MAGIC, 0, 0, 0, 0, 0))
    m.srcSystem = 255
    owner.pump(0.5)
    assert not v.commander.armed
    assert mavlink2.MAV_CMD_COMPONENT_ARM_DISARM not in v.commands_seen
    assert not [a for a in owner.received if a.get_type() == "COMMAND_ACK"]  # no answer either
    assert v.links[0].stats.refused == 3
    for sysid in (245, 255):  # MAVSDK's ground-station id and QGroundControl's are obeyed
        m.srcSystem = sysid
        ack = owner.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == ACCEPTED and ack.target_system == sysid


def test_heartbeat_cannot_be_switched_off_or_slowed(vehicle):
    server, owner = vehicle
    for interval_us in (-1, 5e6, math.nan):
        ack = owner.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, HEARTBEAT, interval_us)
        assert ack.result == DENIED, interval_us
    assert server.vehicles[0].links[0].interval_s[HEARTBEAT] == pytest.approx(1.0)
    assert len(heartbeat_times(owner, 2.2)) >= 2
    # other streams may still be switched off
    ack = owner.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert ack.result == ACCEPTED


def test_out_of_range_positions_are_denied_and_the_vehicle_keeps_streaming(vehicle):
    server, owner = vehicle
    lat, lon = 47.397742, 8.545594
    cases = {
        "home in degE7 given as degrees": (mavlink2.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, lat * 1e7, lon * 1e7, 488),
        "home 1,100 km away": (mavlink2.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, lat + 10, lon, 488),
        "reposition off the globe": (mavlink2.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, 95.0, lon, 500),
        "takeoff to 1,000 km": (mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e6),
        "a negative speed": (mavlink2.MAV_CMD_DO_CHANGE_SPEED, 1, -3.0),
        "a speed that is not a number": (mavlink2.MAV_CMD_DO_CHANGE_SPEED, 1, math.nan),
    }
    for what, (command, *params) in cases.items():
        assert owner.command(command, *params).result == DENIED, what
    texts = [m.text for m in owner.received if m.get_type() == "STATUSTEXT"]
    assert any("not on Earth" in t for t in texts), texts
    # the home it keeps is still streamed, and the server still runs
    assert owner.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_HOME_POSITION).result == ACCEPTED
    home = owner.wait_for(lambda m: m.get_type() == "HOME_POSITION")
    assert abs(home.latitude * 1e-7 - lat) < 1e-3
    assert server._thread is not None and server._thread.is_alive()
    v = server.vehicles[0]
    assert v.links[0].stats.send_errors == 0 and server.vehicle_errors == [0]


# ---------------------------------------------------------------- the field fuzz

FUZZED = (
    (mavlink2.MAVLink_command_long_message, 0.40),
    (mavlink2.MAVLink_command_int_message, 0.25),
    (mavlink2.MAVLink_set_position_target_local_ned_message, 0.20),
    (mavlink2.MAVLink_param_set_message, 0.08),
    (mavlink2.MAVLink_param_request_read_message, 0.04),
    (mavlink2.MAVLink_param_request_list_message, 0.01),
    (mavlink2.MAVLink_timesync_message, 0.02),
    (mavlink2.MAVLink_set_mode_message, 0.02),
    (mavlink2.MAVLink_file_transfer_protocol_message, 0.03),
    (mavlink2.MAVLink_mission_count_message, 0.02),
    (mavlink2.MAVLink_mission_item_int_message, 0.03),
    (mavlink2.MAVLink_mission_item_message, 0.01),
    (mavlink2.MAVLink_mission_request_int_message, 0.01),
    (mavlink2.MAVLink_mission_request_list_message, 0.01),
    (mavlink2.MAVLink_mission_ack_message, 0.01),
    (mavlink2.MAVLink_mission_set_current_message, 0.01),
    (mavlink2.MAVLink_mission_clear_all_message, 0.005),
)
HANDLED_COMMANDS = (
    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink2.MAV_CMD_NAV_TAKEOFF,
    mavlink2.MAV_CMD_NAV_LAND,
    mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    mavlink2.MAV_CMD_NAV_LOITER_UNLIM,
    mavlink2.MAV_CMD_DO_SET_MODE,
    mavlink2.MAV_CMD_DO_REPOSITION,
    mavlink2.MAV_CMD_DO_CHANGE_SPEED,
    mavlink2.MAV_CMD_DO_SET_HOME,
    mavlink2.MAV_CMD_DO_FLIGHTTERMINATION,
    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink2.MAV_CMD_REQUEST_MESSAGE,
    mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink2.MAV_CMD_GET_HOME_POSITION,
    mavlink2.MAV_CMD_MISSION_START,
    mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT,
)
INT_RANGES = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}
SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45, 1.0, -1.0, 0.5)


def random_float(rng: np.random.Generator) -> float:
    kind = rng.integers(4)
    if kind == 0:
        return float(rng.choice(SPECIAL_FLOATS))
    if kind == 1:
        return float(rng.normal(0.0, 10.0))
    if kind == 2:
        return float(rng.uniform(-1e9, 1e9))
    return float(rng.integers(-3, 600))  # ids, modes, flags, message ids


def random_message(rng: np.random.Generator, sysid: int):
    """One handled message with every field drawn at random (within its wire type), addressed to `sysid`
    most of the time, with a handled command most of the time."""
    kinds, weights = zip(*FUZZED, strict=True)
    cls = kinds[rng.choice(len(kinds), p=np.array(weights) / sum(weights))]
    values = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        if lengths[name] and ftype != "char":  # FILE_TRANSFER_PROTOCOL's payload: a request made of random bytes
            values.append(list(rng.bytes(lengths[name])))
        elif name == "target_system" and rng.random() < 0.9:
            values.append(int(rng.choice([sysid, 0])))
        elif name == "command" and rng.random() < 0.85:
            values.append(int(rng.choice(HANDLED_COMMANDS)))
        elif ftype in ("float", "double"):
            values.append(random_float(rng))
        elif ftype == "char":
            names = [b"MPC_XY_CRUISE", b"MIS_TAKEOFF_ALT", b"COM_OF_LOSS_T", b"BAT_N_CELLS", b"NAV_RCL_ACT"]
            values.append(names[rng.integers(len(names))] if rng.random() < 0.7 else rng.bytes(int(rng.integers(17))))
        else:
            lo, hi = INT_RANGES[ftype]
            values.append(int(rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if lo == 0 else np.int64)))
    return cls(*values)


@contextlib.contextmanager
def two_vehicles() -> Iterator[tuple[SitlServer, list[RawClient]]]:
    clients = [RawClient(), RawClient()]
    config = SitlConfig(
        vehicles=2,
        offboard_ports=tuple(c.port for c in clients),
        gcs_port=None,
        scenario_overrides=NO_OBSTACLES,
    )
    server = SitlServer(config)
    server.start()
    try:
        for c in clients:
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        yield server, clients
    finally:
        for c in clients:
            c.close()
        server.close()


def command(client: RawClient, sysid: int, command_id: int, *params: float):
    p = [*params, *[0.0] * (7 - len(params))]
    client.send(client.mav.command_long_encode(sysid, 1, command_id, 0, *p))
    return client.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command_id)


@pytest.mark.slow
def test_a_field_fuzz_of_every_handled_message_leaves_every_vehicle_alive_and_flying():
    rng = np.random.default_rng(11)
    count = 10_000
    with two_vehicles() as (server, clients):
        handled_before = [v.links[0].stats.messages for v in server.vehicles]
        beats: list[list[float]] = [[], []]

        def listen() -> None:  # both vehicles at once, without waiting
            for j, client in enumerate(clients):
                beats[j] += [t for t, m in client.drain() if m.get_type() == "HEARTBEAT"]

        started = time.monotonic()
        for k in range(count):
            i = k % 2
            clients[i].send(random_message(rng, server.vehicles[i].sysid))
            if k % 50 == 49:  # paced, so that the kernel's receive buffers drop nothing
                time.sleep(0.002)
                listen()
        settled = time.monotonic() + 1.2  # and a little after it
        while time.monotonic() < settled:
            listen()
            time.sleep(0.01)
        ended = time.monotonic()
        assert server._thread is not None and server._thread.is_alive() and server._error is None
        assert server.vehicle_errors == [0, 0]
        for v, before, heard in zip(server.vehicles, handled_before, beats, strict=True):
            assert v.links[0].stats.messages - before >= 0.99 * count / 2  # the fuzz reached the handlers
            assert np.isfinite(v.view.position_m).all() and np.isfinite(v.view.velocity_m_s).all()
            assert np.diff([started, *heard, ended]).max() < 1.6  # its 1 Hz heartbeat throughout

        # and flies: from a known state, every vehicle arms and climbs
        for v, client in zip(server.vehicles, clients, strict=True):
            client.mav.srcSystem = 255
            real32 = mavlink2.MAV_PARAM_TYPE_REAL32
            client.send(client.mav.param_set_encode(v.sysid, 1, b"MIS_TAKEOFF_ALT", 1.0, real32))
            assert command(client, v.sysid, mavlink2.MAV_CMD_DO_SET_HOME, 1).result == ACCEPTED
            command(client, v.sysid, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_MAGIC)
            assert command(client, v.sysid, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_MAGIC).result == ACCEPTED
        ground = [float(v.view.position_m[2]) for v in server.vehicles]
        for v, client in zip(server.vehicles, clients, strict=True):
            assert command(client, v.sysid, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, math.nan).result == (
                ACCEPTED
            )
        deadline = time.monotonic() + 15.0
        while (
            time.monotonic() < deadline
            and min(v.view.position_m[2] - z for v, z in zip(server.vehicles, ground, strict=True)) < 0.5
        ):
            time.sleep(0.1)
        climbed = [float(v.view.position_m[2] - z) for v, z in zip(server.vehicles, ground, strict=True)]
        assert min(climbed) >= 0.5, climbed
        assert max(float(np.abs(v.view.position_m[:2]).max()) for v in server.vehicles) < GEO_LIMIT_M


# ---------------------------------------------------------------- MAVLink 2 signing

KEY = bytes(range(32))


@pytest.fixture
def signed_vehicle():
    client = RawClient()
    config = SitlConfig(
        offboard_ports=(client.port,), gcs_port=None, scenario_overrides=NO_OBSTACLES, signing_keys={0: KEY}
    )
    server = SitlServer(config)
    server.start()
    try:
        enable_signing(client.parser, KEY, 0)  # the vehicle's frames verify with it
        client.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        yield server, client
    finally:
        client.close()
        server.close()


def signed_with(key: bytes, message, sysid: int = 255) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=190)
    enable_signing(mav, key, 3)
    return message.pack(mav)


def test_with_signing_on_only_frames_signed_with_the_vehicles_key_are_obeyed(signed_vehicle):
    server, client = signed_vehicle
    v = server.vehicles[0]
    link = v.links[0]
    assert client.parser.signing.goodsig_count > 0  # the vehicle signs what it sends
    arm = mavlink2.MAVLink(None).command_long_encode(
        1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
    )
    unsigned = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    client.send_raw(arm.pack(unsigned))
    client.send_raw(signed_with(bytes(32), arm))  # another key
    client.pump(0.5)
    assert not v.commander.armed and link.stats.bad_signature == 2
    assert not [m for m in client.received if m.get_type() == "COMMAND_ACK"]
    signed = signed_with(KEY, arm)
    client.send_raw(signed)
    ack = client.wait_for(
        lambda m: m.get_type() == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
    )
    assert ack.result == ACCEPTED and v.commander.armed
    disarm = mavlink2.MAVLink(None).command_long_encode(
        1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0
    )
    client.send_raw(signed_with(KEY, disarm))
    client.wait_for(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128)
    client.send_raw(signed)  # the arm again, replayed byte for byte: its timestamp is not new
    client.pump(0.5)
    assert not v.commander.armed and link.stats.bad_signature == 3


def test_the_sitl_command_takes_a_swarms_keys_and_refuses_a_folder_without_them(tmp_path, capsys):
    from flightstack.ground.keys import init_swarm
    from sim_bullet.cli import main

    init_swarm(tmp_path / "keys", "demo", 2)
    argv = ["sitl", "--vehicles", "2", "--duration", "0.5", "--gcs-port", "0", "--json"]
    assert main([*argv, "--signing-keys", str(tmp_path / "keys")]) == 0
    assert main([*argv, "--vehicles", "3", "--signing-keys", str(tmp_path / "keys")]) == 2
    assert "no usable key for vehicle 2" in capsys.readouterr().err
