"""MAVLink FTP server of the SITL vehicles and the component metadata it serves, without sockets."""

from __future__ import annotations

import errno
import json
import random
import struct

import pytest
from pymavlink.generator.mavcrc import x25crc

from flightstack.profile import load_profile
from sim_bullet.sitl.ftp import (
    GENERAL_METADATA_PATH,
    GENERAL_METADATA_URI,
    MAX_DATA_LEN,
    PARAMETER_DESCRIPTIONS,
    PARAMETER_METADATA_PATH,
    PAYLOAD_LEN,
    FtpError,
    FtpPayload,
    FtpServer,
    Opcode,
    component_metadata,
    crc32_mavlink,
    decode,
    encode,
    vehicle_files,
)
from sim_bullet.sitl.params import INT32, ParamStore, default_params

CLIENT = (245, 190)
BLOB = random.Random(7).randbytes(1000)  # 1000 = 4 x 239 + 44: a short last chunk


class FakeClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


@pytest.fixture(scope="module")
def profile():
    return load_profile("cf21")


@pytest.fixture
def files(profile):
    return vehicle_files(ParamStore(default_params(profile, 1)))


def ask(server: FtpServer, seq: int, opcode: int, data: bytes = b"", sender=CLIENT, **fields) -> FtpPayload:
    """The one reply to a request."""
    replies = server.handle(encode(seq, opcode, data, **fields), sender)
    assert len(replies) == 1
    return decode(replies[0])


def error_of(reply: FtpPayload) -> FtpError:
    assert reply.opcode == Opcode.NAK
    assert reply.size == (2 if reply.data[0] == FtpError.FAIL_ERRNO else 1)
    return FtpError(reply.data[0])


def open_ro(server: FtpServer, path: str, seq: int = 1, sender=CLIENT) -> tuple[int, int]:
    reply = ask(server, seq, Opcode.OPEN_FILE_RO, path.encode() + b"\0", sender)
    assert reply.opcode == Opcode.ACK, error_of(reply)
    assert reply.size == 4
    return reply.session, struct.unpack("<I", reply.body)[0]


def list_all(server: FtpServer, path: str) -> list[str]:
    """Every entry, as MAVSDK and QGroundControl page through a directory: offset counts every entry, "S" too."""
    entries: list[str] = []
    for seq in range(100):
        reply = ask(server, seq, Opcode.LIST_DIRECTORY, path.encode(), offset=len(entries))
        if reply.opcode == Opcode.NAK:
            assert error_of(reply) == FtpError.EOF
            return entries
        entries += reply.body.rstrip(b"\0").decode().split("\0")
    raise AssertionError("the listing never ended")


def burst(server: FtpServer, session: int, offset: int, seq: int = 2) -> list[FtpPayload]:
    return [
        decode(p) for p in server.handle(encode(seq, Opcode.BURST_READ_FILE, session=session, offset=offset), CLIENT)
    ]


def bitwise_crc32(data: bytes) -> int:
    """PX4's crc32part() spelt out bit by bit: reflected polynomial 0xEDB88320, start 0, no final inversion."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc


def test_root_and_extras_list_as_px4_lists_them(files):
    server = FtpServer(files)
    # "." and ".." come back as skip entries, counted by offset, as a POSIX PX4 SITL's readdir() gives them.
    assert list_all(server, "/") == ["S", "S", "Detc"]
    sizes = {name: len(content) for name, content in files.items()}
    expected = [
        "S",
        "S",
        f"Fcomponent_general.json\t{sizes[GENERAL_METADATA_PATH]}",
        f"Fparameters.json\t{sizes[PARAMETER_METADATA_PATH]}",
    ]
    assert list_all(server, "/etc/extras") == expected
    assert list_all(server, "etc/extras/") == expected  # the path of an mftp:// uri has no leading "/"
    past_end = ask(server, 50, Opcode.LIST_DIRECTORY, b"/etc/extras", offset=4)
    assert error_of(past_end) == FtpError.EOF
    assert error_of(ask(server, 51, Opcode.LIST_DIRECTORY, b"/nowhere")) == FtpError.FILE_NOT_FOUND
    assert error_of(ask(server, 52, Opcode.LIST_DIRECTORY, GENERAL_METADATA_PATH.encode())) == FtpError.FILE_NOT_FOUND


def test_a_long_listing_pages_without_losing_or_repeating_entries():
    names = [f"log_{i:03d}_{'x' * 20}.ulg" for i in range(40)]
    server = FtpServer({f"/fs/microsd/log/{name}": bytes(i) for i, name in enumerate(names)})
    first = ask(server, 0, Opcode.LIST_DIRECTORY, b"/fs/microsd/log")
    assert first.size <= MAX_DATA_LEN and first.body.endswith(b"\0")
    assert list_all(server, "/fs/microsd/log") == ["S", "S"] + [f"F{name}\t{i}" for i, name in enumerate(names)]


def test_list_with_time_gives_size_and_an_unknown_mtime(files):
    reply = ask(FtpServer(files), 0, Opcode.LIST_DIRECTORY_WITH_TIME, b"/etc")
    assert reply.body == b"S\0S\0Dextras\t0\t0\0"


def test_open_and_read_in_chunks_gives_the_file(files):
    tree = {**files, "/fs/blob.bin": BLOB}
    server = FtpServer(tree)
    for path, content in tree.items():
        session, size = open_ro(server, path)
        assert size == len(content)
        received, seq = b"", 10
        while True:
            reply = ask(server, seq, Opcode.READ_FILE, session=session, size=MAX_DATA_LEN, offset=len(received))
            assert reply.seq == seq + 1 and reply.req_opcode == Opcode.READ_FILE
            if reply.opcode == Opcode.NAK:
                assert error_of(reply) == FtpError.EOF
                break
            assert reply.offset == len(received)
            received += reply.body
            seq += 1
        assert received == content
        assert ask(server, seq + 1, Opcode.TERMINATE_SESSION, session=session).opcode == Opcode.ACK


def test_read_takes_the_size_asked_for_and_a_zero_size_as_a_full_chunk():
    server = FtpServer({"/fs/blob.bin": BLOB})
    session, _ = open_ro(server, "/fs/blob.bin")
    assert ask(server, 2, Opcode.READ_FILE, session=session, size=10, offset=500).body == BLOB[500:510]
    assert ask(server, 3, Opcode.READ_FILE, session=session, size=100, offset=990).body == BLOB[990:]
    assert ask(server, 4, Opcode.READ_FILE, session=session, size=0, offset=5).body == BLOB[5 : 5 + MAX_DATA_LEN]
    assert error_of(ask(server, 5, Opcode.READ_FILE, session=session, offset=2**32 - 1)) == FtpError.EOF


def test_burst_read_gives_the_file_and_ends_with_a_complete_eof(files):
    server = FtpServer({**files, "/fs/blob.bin": BLOB})
    session, _ = open_ro(server, "/fs/blob.bin")
    packets = burst(server, session, 0, seq=40)
    assert [p.seq for p in packets] == list(range(41, 41 + len(packets)))
    *data, end = packets
    assert all(p.opcode == Opcode.ACK and p.req_opcode == Opcode.BURST_READ_FILE and not p.burst_complete for p in data)
    assert b"".join(p.body for p in data) == BLOB
    assert [p.offset for p in data] == list(range(0, len(BLOB), MAX_DATA_LEN))
    # QGroundControl ends a burst on this NAK only; MAVSDK stops at the file size it was told.
    assert error_of(end) == FtpError.EOF and end.burst_complete == 1 and end.offset == len(BLOB)
    resumed = burst(server, session, 700)
    assert b"".join(p.body for p in resumed[:-1]) == BLOB[700:]
    assert [error_of(p) for p in burst(server, session, len(BLOB))] == [FtpError.EOF]


def test_a_long_burst_stops_after_35_kb_marked_complete_and_resumes():
    content = random.Random(3).randbytes(100_000)
    server = FtpServer({"/fs/big.bin": content})
    session, _ = open_ro(server, "/fs/big.bin")
    received, seq = b"", 2
    bursts: list[list[FtpPayload]] = []
    while len(bursts) < 10 and (not bursts or bursts[-1][-1].opcode == Opcode.ACK):
        packets = burst(server, session, len(received), seq)
        received += b"".join(p.body for p in packets if p.opcode == Opcode.ACK)
        seq = packets[-1].seq + 1
        bursts.append(packets)
    assert received == content
    assert [len(packets) for packets in bursts] == [147, 147, 125 + 1]  # 147 x 239 B: over 35,000; 1: the EOF
    for packets in bursts:
        assert packets[-1].burst_complete == 1 and not any(p.burst_complete for p in packets[:-1])


def test_crc32_is_px4s_and_matches_the_metadata_crcs(files):
    assert crc32_mavlink(b"") == 0
    for data in (b"123456789", BLOB, files[PARAMETER_METADATA_PATH]):
        assert crc32_mavlink(data) == bitwise_crc32(data)
    assert crc32_mavlink(BLOB[500:], crc32_mavlink(BLOB[:500])) == crc32_mavlink(BLOB)  # crc32part() chains
    server = FtpServer(files)
    reply = ask(server, 0, Opcode.CALC_FILE_CRC32, b"etc/extras/parameters.json")
    served_crc = struct.unpack("<I", reply.body)[0]
    general = json.loads(files[GENERAL_METADATA_PATH])
    assert general["metadataTypes"][0]["fileCrc"] == served_crc == bitwise_crc32(files[PARAMETER_METADATA_PATH])
    assert error_of(ask(server, 1, Opcode.CALC_FILE_CRC32, b"/etc/missing")) == FtpError.FILE_NOT_FOUND


def test_missing_files_directories_and_traversal_are_refused(files):
    server = FtpServer({**files, "/@ROMFS/present.txt": b"x"})
    for seq, path in enumerate([b"/etc/extras/missing.json", b"@ROMFS/etc/init.d/rcS", b"@PARAM/param.pck", b""]):
        reply = ask(server, 2 * seq, Opcode.OPEN_FILE_RO, path)
        if path:
            assert error_of(reply) == FtpError.FILE_NOT_FOUND
        else:  # the root, a directory: PX4's read() fails with EISDIR
            assert error_of(reply) == FtpError.FAIL_ERRNO and reply.data[1] == errno.EISDIR
    assert open_ro(server, "@ROMFS/present.txt", seq=20)[1] == 1
    assert (
        error_of(ask(server, 21, Opcode.OPEN_FILE_RO, b"/etc/../etc/extras/parameters.json")) == FtpError.FILE_PROTECTED
    )
    assert error_of(ask(server, 22, Opcode.LIST_DIRECTORY, b"/etc/..")) == FtpError.FILE_PROTECTED
    assert error_of(ask(server, 23, Opcode.OPEN_FILE_RO, b"/etc/\xff\xfe")) == FtpError.FILE_NOT_FOUND


def test_every_write_is_refused_as_on_a_read_only_mount(files):
    server = FtpServer(files)
    path = PARAMETER_METADATA_PATH.encode() + b"\0"
    writes = [
        Opcode.CREATE_FILE,
        Opcode.OPEN_FILE_WO,
        Opcode.REMOVE_FILE,
        Opcode.CREATE_DIRECTORY,
        Opcode.REMOVE_DIRECTORY,
        Opcode.TRUNCATE_FILE,
    ]
    for seq, opcode in enumerate(writes):
        reply = ask(server, 2 * seq, opcode, path)
        assert reply.req_opcode == opcode and error_of(reply) == FtpError.FILE_PROTECTED
    assert error_of(ask(server, 20, Opcode.RENAME, path + b"/fs/x.json\0")) == FtpError.FILE_PROTECTED
    assert error_of(ask(server, 21, Opcode.WRITE_FILE, b"abc", session=0)) == FtpError.INVALID_SESSION
    session, _ = open_ro(server, PARAMETER_METADATA_PATH, seq=22)
    assert error_of(ask(server, 23, Opcode.WRITE_FILE, b"abc", session=session)) == FtpError.FILE_PROTECTED
    assert server.handle(encode(24, Opcode.READ_FILE, session=session), CLIENT)  # the session still reads
    assert files == vehicle_files(ParamStore(default_params(load_profile("cf21"), 1)))  # nothing changed


def test_sessions_run_out_free_again_and_belong_to_their_client():
    server = FtpServer({"/fs/blob.bin": BLOB})
    assert [open_ro(server, "/fs/blob.bin", seq)[0] for seq in (1, 3, 5)] == [0, 1, 2]
    assert error_of(ask(server, 7, Opcode.OPEN_FILE_RO, b"/fs/blob.bin")) == FtpError.NO_SESSIONS_AVAILABLE
    assert error_of(ask(server, 9, Opcode.CREATE_FILE, b"/fs/new.bin")) == FtpError.NO_SESSIONS_AVAILABLE
    assert ask(server, 11, Opcode.TERMINATE_SESSION, session=1).opcode == Opcode.ACK
    assert error_of(ask(server, 13, Opcode.TERMINATE_SESSION, session=1)) == FtpError.INVALID_SESSION
    # The lowest free id: MAVSDK's client asks with session 0 whatever the Open ACK said.
    assert open_ro(server, "/fs/blob.bin", seq=15)[0] == 1
    other = (1, 1)
    assert error_of(ask(server, 17, Opcode.READ_FILE, session=0, sender=other)) == FtpError.INVALID_SESSION
    assert error_of(ask(server, 19, Opcode.TERMINATE_SESSION, session=0, sender=other)) == FtpError.INVALID_SESSION
    assert ask(server, 21, Opcode.RESET_SESSIONS, sender=other).opcode == Opcode.ACK  # every client's
    assert [open_ro(server, "/fs/blob.bin", seq)[0] for seq in (23, 25, 27)] == [0, 1, 2]


def test_idle_sessions_close_after_30_s():
    clock = FakeClock()
    server = FtpServer({"/fs/blob.bin": BLOB}, clock=clock)
    session, _ = open_ro(server, "/fs/blob.bin")
    clock.now_s = 29.0
    assert ask(server, 3, Opcode.READ_FILE, session=session).opcode == Opcode.ACK
    clock.now_s = 58.0  # 29 s after the last request
    assert ask(server, 5, Opcode.READ_FILE, session=session).opcode == Opcode.ACK
    clock.now_s = 89.0
    assert error_of(ask(server, 7, Opcode.READ_FILE, session=session)) == FtpError.INVALID_SESSION


def test_a_retried_request_gets_the_same_reply_again():
    server = FtpServer({"/fs/blob.bin": BLOB})
    open_request = encode(7, Opcode.OPEN_FILE_RO, b"/fs/blob.bin")
    first = server.handle(open_request, CLIENT)
    assert server.handle(open_request, CLIENT) == first  # the ACK was lost: no second session is taken
    assert server.handle(open_request.rstrip(b"\0"), CLIENT) == first  # the same request, trailing zeros dropped
    assert [open_ro(server, "/fs/blob.bin", seq)[0] for seq in (9, 11)] == [1, 2]
    terminate = encode(13, Opcode.TERMINATE_SESSION, session=2)
    assert server.handle(terminate, CLIENT) == server.handle(terminate, CLIENT)  # not InvalidSession
    assert decode(server.handle(terminate, CLIENT)[0]).opcode == Opcode.ACK
    burst_request = encode(15, Opcode.BURST_READ_FILE, session=0)
    assert server.handle(burst_request, CLIENT) == server.handle(burst_request, CLIENT)
    # QGroundControl retries a stalled burst with its seq but from where it got to: served afresh.
    assert decode(server.handle(encode(15, Opcode.BURST_READ_FILE, session=0, offset=500), CLIENT)[0]).offset == 500
    # Another client's request with the same bytes is no retry.
    assert error_of(decode(server.handle(terminate, (1, 1))[0])) == FtpError.INVALID_SESSION


def test_replies_follow_the_px4_header(files):
    server = FtpServer(files)
    ping = ask(server, 0xFFFF, Opcode.NONE, b"ping", offset=42)
    assert (ping.seq, ping.opcode, ping.req_opcode, ping.body, ping.offset) == (0, Opcode.ACK, Opcode.NONE, b"ping", 42)
    unknown = ask(server, 3, 200)
    assert (unknown.seq, unknown.req_opcode, error_of(unknown)) == (4, 200, FtpError.UNKNOWN_COMMAND)
    assert unknown.data[1:] == bytes(MAX_DATA_LEN - 1)  # the rest zeroed, so MAVLink 2 trims it


def test_malformed_requests_get_a_nak(files):
    server = FtpServer(files)
    too_big = decode(server.handle(encode(1, Opcode.OPEN_FILE_RO, b"/etc", size=240), CLIENT)[0])
    assert error_of(too_big) == FtpError.INVALID_DATA_SIZE
    too_long = server.handle(encode(2, Opcode.NONE) + b"\0", CLIENT)
    assert error_of(decode(too_long[0])) == FtpError.INVALID_DATA_SIZE
    # A short payload is the same request with its trailing zeros dropped: seq 5, ListDirectory of "".
    assert decode(server.handle(b"\x05\x00\x00\x03", CLIENT)[0]).body == b"S\0S\0Detc\0"
    # QGroundControl sends size = strlen(path), no NUL; a full field is cut at data[238], as PX4 does.
    assert open_ro(server, PARAMETER_METADATA_PATH, seq=6)[1] == len(files[PARAMETER_METADATA_PATH])
    no_nul = encode(8, Opcode.OPEN_FILE_RO, PARAMETER_METADATA_PATH.encode(), size=len(PARAMETER_METADATA_PATH))
    assert decode(server.handle(no_nul, CLIENT)[0]).opcode == Opcode.ACK
    full = ask(server, 10, Opcode.OPEN_FILE_RO, b"/" + b"a" * (MAX_DATA_LEN - 1))
    assert error_of(full) == FtpError.FILE_NOT_FOUND


def test_random_payloads_never_raise_and_always_get_251_byte_replies(files):
    rng = random.Random(2024)
    server = FtpServer({**files, "/fs/blob.bin": BLOB})
    paths = [b"/etc/extras/parameters.json", b"fs/blob.bin", b"/", b"/etc/..", b"\xff\x00", b"@ROMFS/x"]
    for _ in range(2000):
        if rng.random() < 0.5:
            payload = rng.randbytes(rng.randrange(0, PAYLOAD_LEN + 2))
        else:  # plausible requests, so the sessions and bursts are reached too
            opcode = rng.choice([*range(18), 128, 129, 255])
            data = rng.choice([*paths, rng.randbytes(rng.randrange(0, 240))])
            payload = encode(
                rng.randrange(2**16),
                opcode,
                data,
                session=rng.choice([0, 1, 2, rng.randrange(256)]),
                size=rng.choice([None, rng.randrange(256)]),
                offset=rng.choice([0, rng.randrange(2000), rng.randrange(2**32)]),
            )
        request = decode(payload[:PAYLOAD_LEN])
        replies = server.handle(payload, rng.choice([CLIENT, (1, 1)]))
        assert replies and all(len(reply) == PAYLOAD_LEN for reply in replies)
        first = decode(replies[0])
        assert first.opcode in (Opcode.ACK, Opcode.NAK) and first.size <= MAX_DATA_LEN
        assert first.seq == (request.seq + 1) & 0xFFFF
        assert first.req_opcode == request.opcode
        assert first.opcode == Opcode.ACK or first.size == (2 if first.data[0] == FtpError.FAIL_ERRNO else 1)


def test_vehicle_files_carry_the_parameters_in_px4s_metadata_format(profile):
    params = ParamStore(default_params(profile, 3), {"MIS_TAKEOFF_ALT": 1.5})
    files = vehicle_files(params)
    general = json.loads(files[GENERAL_METADATA_PATH])
    assert general == {
        "version": 1,
        "metadataTypes": [
            {
                "type": 1,
                "uri": "mftp://etc/extras/parameters.json",
                "fileCrc": crc32_mavlink(files[PARAMETER_METADATA_PATH]),
            }
        ],
    }
    metadata = json.loads(files[PARAMETER_METADATA_PATH])
    assert metadata["version"] == 1
    by_name = {entry["name"]: entry for entry in metadata["parameters"]}
    assert len(by_name) == len(params)
    for index in range(len(params)):
        p = params.by_index(index)
        assert p is not None
        entry = by_name[p.name]
        assert entry["type"] == ("Int32" if p.type == INT32 else "Float")
        assert entry["default"] == p.value and isinstance(entry["default"], int if p.type == INT32 else float)
        if p.name in PARAMETER_DESCRIPTIONS:
            assert entry["shortDesc"] == PARAMETER_DESCRIPTIONS[p.name][1]
    assert by_name["MIS_TAKEOFF_ALT"]["default"] == 1.5  # an override is the vehicle's default
    assert by_name["MAV_SYS_ID"]["default"] == 3 and by_name["MAV_SYS_ID"]["max"] == 254
    assert "min" not in by_name["MAV_TYPE"]  # no range: none stated


def test_every_described_parameter_exists(profile):
    assert set(PARAMETER_DESCRIPTIONS) <= {p.name for p in default_params(profile, 1)}


def test_component_metadata_names_the_general_file_and_packs_as_message_397(files):
    fields = component_metadata(files, time_boot_ms=12_345)
    assert fields.uri == GENERAL_METADATA_URI == "mftp://etc/extras/component_general.json"
    assert fields.file_crc == bitwise_crc32(files[GENERAL_METADATA_PATH])
    from pymavlink.dialects.v20 import common as mavlink2

    encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = fields.message().pack(encoder)
    assert frame[0] == 0xFD
    length = frame[1]
    assert int.from_bytes(frame[7:10], "little") == 397
    payload = frame[10 : 10 + length].ljust(108, b"\0")
    assert struct.unpack("<II", payload[:8]) == (12_345, fields.file_crc)
    assert payload[8:].rstrip(b"\0").decode() == fields.uri
    crc = x25crc(frame[1 : 10 + length])
    crc.accumulate(bytes([182]))  # COMPONENT_METADATA's crc_extra
    assert int.from_bytes(frame[10 + length : 12 + length], "little") == crc.crc
