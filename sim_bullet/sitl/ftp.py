"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, message 110) for the SITL vehicles, and the files they serve.

`FtpServer` answers the 251-byte FTP payload of a request with the payloads of its replies, over a read-only
tree of virtual files, as PX4's mavlink_ftp.cpp does: reply seq = request seq + 1; the NAK codes and the
order of PX4's checks; ListDirectory (and ListDirectoryWithTime, opcode 16) entries "F<name>\\t<size>",
"D<name>" and "S" for "." and ".." (listed first, as readdir() gives them on a POSIX SITL, and counted by
`offset` as clients count them); EOF NAK once no entry fits; OpenFileRO answering the file size, up to three
sessions, each owned by the client that opened it; ReadFile and BurstReadFile reading `size` bytes (0: all
239), the burst ending in a NAK EOF marked burst_complete, or after 35,000 bytes; CalcFileCRC32 with PX4's
crc32 (`crc32_mavlink`); a ".." path component refused with FileProtected; sessions closed after 30 s without
a request. A retried request (the same bytes, seq included, from the same client) gets the cached replies
again, as PX4 re-sends its last reply: a retried Open so takes no second session, a retried Terminate gets no
InvalidSession. PX4 only compares the seq; comparing the whole request also serves QGroundControl's burst
retry afresh, which keeps the seq but moves the offset. A short payload is zero filled (MAVLink 2 drops
trailing zeros on the wire), a path may lack its NUL (QGroundControl sends `size` = strlen), and a malformed
request gets a NAK, never an exception.

How the clients fetch component metadata (PX4 serves the same two files, there .xz compressed): they send
MAV_CMD_REQUEST_MESSAGE(397) and read COMPONENT_METADATA's uri; "mftp://" (case-insensitive), an optional
"[;comp=N]", then the path, given to OpenFileRO without its leading "/"; MAVSDK 4 (component_metadata,
mavlink_component_metadata.cpp) and QGroundControl (RequestMetaDataTypeStateMachine) decompress only a name
ending in .xz (or .lzma), so .xz is not required and these files are plain JSON. Both use file_crc and
fileCrc as a cache key only. MAVSDK downloads by BurstReadFile and stops at the file size it was told;
QGroundControl ends a burst only on the NAK EOF. pymavlink's common dialect (2.4.50) has no
COMPONENT_METADATA message, hence `ComponentMetadata.message()`.
"""

from __future__ import annotations

import errno
import json
import math
import struct
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink2

from .params import INT32, ParamStore

PAYLOAD_LEN = 251  # FILE_TRANSFER_PROTOCOL.payload
HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, padding, offset
MAX_DATA_LEN = PAYLOAD_LEN - HEADER.size  # 239
MAX_SESSIONS = 3  # PX4's kMaxSessions
SESSION_IDLE_S = 30.0  # PX4 closes every session after this long without a request
BURST_BYTES = 35_000  # PX4 marks burst_complete once a burst has sent more than this

GENERAL_METADATA_PATH = "/etc/extras/component_general.json"
PARAMETER_METADATA_PATH = "/etc/extras/parameters.json"
GENERAL_METADATA_URI = "mftp://etc/extras/component_general.json"
PARAMETER_METADATA_URI = "mftp://etc/extras/parameters.json"
COMP_METADATA_TYPE_PARAMETER = 1  # COMP_METADATA_TYPE, missing from pymavlink's common dialect
COMPONENT_METADATA_ID = 397
COMPONENT_METADATA_CRC_EXTRA = 182

Sender = tuple[int, int]  # (sysid, compid) of the requesting client


class Opcode(IntEnum):
    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    LIST_DIRECTORY_WITH_TIME = 16
    ACK = 128
    NAK = 129


class FtpError(IntEnum):
    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


@dataclass(frozen=True)
class FtpPayload:
    """One decoded FTP payload; `data` is the whole 239-byte field."""

    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    burst_complete: int
    padding: int
    offset: int
    data: bytes

    @property
    def body(self) -> bytes:
        return self.data[: self.size]


def encode(
    seq: int,
    opcode: int,
    data: bytes = b"",
    *,
    session: int = 0,
    size: int | None = None,
    offset: int = 0,
    req_opcode: int = 0,
    burst_complete: int = 0,
    padding: int = 0,
) -> bytes:
    """A 251-byte FTP payload; `size` defaults to len(data), `data` is cut to 239 bytes."""
    data = data[:MAX_DATA_LEN]
    size = len(data) if size is None else size
    header = HEADER.pack(seq & 0xFFFF, session, opcode, size, req_opcode, burst_complete, padding, offset)
    return header + data.ljust(MAX_DATA_LEN, b"\0")


def decode(payload: bytes) -> FtpPayload:
    """The fields of a payload of at most 251 bytes, zero filled as MAVLink 2 fills a truncated one."""
    full = payload.ljust(PAYLOAD_LEN, b"\0")
    seq, session, opcode, size, req_opcode, burst_complete, padding, offset = HEADER.unpack_from(full)
    data = full[HEADER.size : PAYLOAD_LEN]
    return FtpPayload(seq, session, opcode, size, req_opcode, burst_complete, padding, offset, data)


def crc32_mavlink(data: bytes, crc: int = 0) -> int:
    """PX4's crc32part(): reflected polynomial 0xEDB88320, starting at `crc` (0), no final inversion. zlib's
    crc32 inverts on the way in and out, so undo both."""
    return zlib.crc32(data, crc ^ 0xFFFFFFFF) ^ 0xFFFFFFFF


def _components(path: str) -> list[str]:
    return [part for part in path.split("/") if part not in ("", ".")]


@dataclass
class _Session:
    owner: Sender
    content: bytes


class FtpServer:
    """PX4's FTP server over a read-only tree: `files` maps absolute POSIX paths to their bytes, directories are
    implied by the paths. `clock` (seconds) times the idle close of sessions."""

    def __init__(
        self,
        files: Mapping[str, bytes],
        *,
        max_sessions: int = MAX_SESSIONS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._files: dict[str, bytes] = {}
        self._listing: dict[str, dict[str, int | None]] = {"/": {}}  # directory -> name -> size, None: directory
        for path, content in files.items():
            parts = _components(path)
            if not path.startswith("/") or not parts or ".." in parts or len(content) >= 2**32:
                raise ValueError(f"virtual file {path!r}: need an absolute path to a file under 4 GiB, no '..'")
            for depth, name in enumerate(parts):
                parent, child = "/" + "/".join(parts[:depth]), "/" + "/".join(parts[: depth + 1])
                is_file = depth == len(parts) - 1
                if child in (self._listing if is_file else self._files):
                    raise ValueError(f"virtual file {path!r}: {child} is both a file and a directory")
                self._listing.setdefault(parent, {})[name] = len(content) if is_file else None
            self._files["/" + "/".join(parts)] = bytes(content)
        self._max_sessions = max_sessions
        self._clock = clock
        self._sessions: dict[int, _Session] = {}
        self._last_request_s = clock()
        self._last: tuple[Sender, bytes, list[bytes]] | None = None  # the last request and its replies

    def handle(self, payload: bytes, sender: Sender = (0, 0)) -> list[bytes]:
        """The reply payloads (several for a burst) to a request payload from `sender`; the caller sends each
        in a FILE_TRANSFER_PROTOCOL message with target_network 0 and target_system, target_component =
        `sender`."""
        now = self._clock()
        if now - self._last_request_s > SESSION_IDLE_S and self._sessions:
            self._sessions.clear()
            self._last = None
        self._last_request_s = now
        request = decode(payload[:PAYLOAD_LEN])
        if len(payload) > PAYLOAD_LEN or request.size > MAX_DATA_LEN:
            return [self._nak(request, FtpError.INVALID_DATA_SIZE)]
        key = payload.ljust(PAYLOAD_LEN, b"\0")
        if self._last is not None and self._last[:2] == (sender, key):
            return list(self._last[2])
        replies = self._dispatch(request, sender)
        self._last = (sender, key, replies)
        return replies

    def _dispatch(self, request: FtpPayload, sender: Sender) -> list[bytes]:
        op = request.opcode
        session = self._sessions.get(request.session)
        if session is not None and session.owner != sender:
            session = None
        if op == Opcode.NONE:
            return [self._ack(request, request.body)]
        if op == Opcode.TERMINATE_SESSION:
            if session is None:
                return [self._nak(request, FtpError.INVALID_SESSION)]
            del self._sessions[request.session]
            return [self._ack(request)]
        if op == Opcode.RESET_SESSIONS:  # every client's, as the protocol says
            self._sessions.clear()
            return [self._ack(request)]
        if op in (Opcode.LIST_DIRECTORY, Opcode.LIST_DIRECTORY_WITH_TIME):
            return [self._list(request, with_time=op == Opcode.LIST_DIRECTORY_WITH_TIME)]
        if op == Opcode.OPEN_FILE_RO:
            return [self._open(request, sender)]
        if op == Opcode.READ_FILE:
            if session is None:
                return [self._nak(request, FtpError.INVALID_SESSION)]
            chunk = session.content[request.offset : request.offset + (request.size or MAX_DATA_LEN)]
            return [self._ack(request, chunk) if chunk else self._nak(request, FtpError.EOF)]
        if op == Opcode.BURST_READ_FILE:
            if session is None:
                return [self._nak(request, FtpError.INVALID_SESSION)]
            return self._burst(request, session)
        if op == Opcode.CALC_FILE_CRC32:
            found = self._file(request)
            if isinstance(found, FtpError):
                return [self._nak(request, found, errno.EISDIR)]
            return [self._ack(request, struct.pack("<I", crc32_mavlink(found)))]
        # Everything below writes. PX4 confines writes to its storage directory and answers FileProtected
        # anywhere else (its ROMFS included) before touching the file system; this whole tree is such a place.
        if op in (Opcode.CREATE_FILE, Opcode.OPEN_FILE_WO) and self._free_session_id() is None:
            return [self._nak(request, FtpError.NO_SESSIONS_AVAILABLE)]
        if op == Opcode.WRITE_FILE and session is None:
            return [self._nak(request, FtpError.INVALID_SESSION)]
        if op in (
            Opcode.CREATE_FILE,
            Opcode.OPEN_FILE_WO,
            Opcode.WRITE_FILE,
            Opcode.REMOVE_FILE,
            Opcode.CREATE_DIRECTORY,
            Opcode.REMOVE_DIRECTORY,
            Opcode.TRUNCATE_FILE,
            Opcode.RENAME,
        ):
            return [self._nak(request, FtpError.FILE_PROTECTED)]
        return [self._nak(request, FtpError.UNKNOWN_COMMAND)]

    def _list(self, request: FtpPayload, with_time: bool) -> bytes:
        path = self._path(request)
        if isinstance(path, FtpError):
            return self._nak(request, path)
        if path not in self._listing:
            return self._nak(request, FtpError.FILE_NOT_FOUND)
        children = self._listing[path]
        entries = [(".", None), ("..", None), *((name, children[name]) for name in sorted(children))]
        out = bytearray()
        for name, size in entries[request.offset :]:
            if name in (".", ".."):
                entry = "S"
            elif with_time:  # <name>\t<size>\t<mtime>; no modification times here, so 0 ("unknown" in PX4)
                entry = f"{'D' if size is None else 'F'}{name}\t{size or 0}\t0"
            else:
                entry = f"D{name}" if size is None else f"F{name}\t{size}"
            encoded = entry.encode() + b"\0"
            if len(out) + len(encoded) > MAX_DATA_LEN:
                break
            out += encoded
        return self._ack(request, bytes(out)) if out else self._nak(request, FtpError.EOF)

    def _open(self, request: FtpPayload, sender: Sender) -> bytes:
        session_id = self._free_session_id()
        if session_id is None:
            return self._nak(request, FtpError.NO_SESSIONS_AVAILABLE)
        found = self._file(request)
        if isinstance(found, FtpError):
            return self._nak(request, found, errno.EISDIR)
        self._sessions[session_id] = _Session(sender, found)
        return self._ack(request, struct.pack("<I", len(found)), session=session_id)

    def _burst(self, request: FtpPayload, session: _Session) -> list[bytes]:
        """The packets PX4 streams after a BurstReadFile, seq counting on from the request's."""
        count = request.size or MAX_DATA_LEN
        offset, seq, sent, replies = request.offset, request.seq + 1, 0, []
        while True:
            chunk = session.content[offset : offset + count]
            sent += len(chunk)
            last = not chunk or sent > BURST_BYTES
            opcode, data = (Opcode.ACK, chunk) if chunk else (Opcode.NAK, bytes([FtpError.EOF]))
            replies.append(
                encode(
                    seq,
                    opcode,
                    data,
                    session=request.session,
                    offset=offset,
                    req_opcode=Opcode.BURST_READ_FILE,
                    burst_complete=int(last),
                )
            )
            if last:
                return replies
            offset, seq = offset + len(chunk), seq + 1

    def _free_session_id(self) -> int | None:
        """The lowest free id: MAVSDK's FTP client sends session 0 whatever the Open ACK says, so ids that count
        up (PX4's newest) would break its second download."""
        if len(self._sessions) >= self._max_sessions:
            return None
        return next(i for i in range(self._max_sessions) if i not in self._sessions)

    @staticmethod
    def _path_bytes(request: FtpPayload) -> bytes:
        """The path as PX4 reads it: NUL-terminated at data[size], or at data[238] for a full field."""
        raw = request.data[: request.size] if request.size < MAX_DATA_LEN else request.data[: MAX_DATA_LEN - 1]
        return raw.split(b"\0", 1)[0]

    def _path(self, request: FtpPayload) -> str | FtpError:
        """The tree's key for a request's path, with or without its leading "/"."""
        try:
            parts = _components(self._path_bytes(request).decode("utf-8"))
        except UnicodeDecodeError:  # names nothing here
            return FtpError.FILE_NOT_FOUND
        if ".." in parts:  # PX4's _validatePath()
            return FtpError.FILE_PROTECTED
        return "/" + "/".join(parts)

    def _file(self, request: FtpPayload) -> bytes | FtpError:
        """A file's bytes, or why not; FAIL_ERRNO stands for EISDIR."""
        path = self._path(request)
        if isinstance(path, FtpError):
            return path
        if path in self._listing:
            return FtpError.FAIL_ERRNO  # a directory, which read() refuses on PX4
        return self._files.get(path, FtpError.FILE_NOT_FOUND)

    @staticmethod
    def _ack(request: FtpPayload, data: bytes = b"", session: int | None = None) -> bytes:
        return FtpServer._reply(request, Opcode.ACK, data, session)

    @staticmethod
    def _nak(request: FtpPayload, error: FtpError, errno_value: int = 0) -> bytes:
        data = bytes([error, errno_value]) if error == FtpError.FAIL_ERRNO else bytes([error])
        return FtpServer._reply(request, Opcode.NAK, data, None)

    @staticmethod
    def _reply(request: FtpPayload, opcode: Opcode, data: bytes, session: int | None) -> bytes:
        """PX4 answers in the request's own buffer: session, offset, burst_complete and padding come back."""
        return encode(
            request.seq + 1,
            opcode,
            data,
            session=request.session if session is None else session,
            offset=request.offset,
            req_opcode=request.opcode,
            burst_complete=request.burst_complete,
            padding=request.padding,
        )


# PX4's group, short description and unit of the SITL's parameters, for the parameter metadata.
PARAMETER_DESCRIPTIONS: dict[str, tuple[str, str, str]] = {
    "MAV_SYS_ID": ("MAVLink", "MAVLink system ID", ""),
    "MAV_TYPE": ("MAVLink", "MAVLink airframe type", ""),
    "SYS_AUTOSTART": ("System", "Auto-start script index", ""),
    "MIS_TAKEOFF_ALT": ("Mission", "Default take-off altitude", "m"),
    "MPC_TKO_SPEED": ("Multicopter Position Control", "Takeoff climb rate", "m/s"),
    "MPC_LAND_SPEED": ("Multicopter Position Control", "Landing descend rate", "m/s"),
    "MPC_XY_VEL_MAX": ("Multicopter Position Control", "Maximum horizontal velocity", "m/s"),
    "MPC_XY_CRUISE": ("Multicopter Position Control", "Default horizontal velocity in autonomous modes", "m/s"),
    "MPC_Z_VEL_MAX_UP": ("Multicopter Position Control", "Maximum ascent velocity", "m/s"),
    "MPC_Z_VEL_MAX_DN": ("Multicopter Position Control", "Maximum descent velocity", "m/s"),
    "MPC_XY_P": ("Multicopter Position Control", "Proportional gain for horizontal position error", ""),
    "MPC_Z_P": ("Multicopter Position Control", "Proportional gain for vertical position error", ""),
    "MPC_YAW_P": ("Multicopter Position Control", "Proportional gain for heading error", ""),
    "COM_OF_LOSS_T": ("Commander", "Time-out for detecting offboard loss", "s"),
    "COM_OBL_RC_ACT": ("Commander", "Set offboard loss failsafe mode when RC is available", ""),
    "COM_DISARM_LAND": ("Commander", "Time-out for auto disarm after landing", "s"),
    "COM_DISARM_PRFLT": ("Commander", "Time-out for auto disarm if not taking off", "s"),
    "COM_ARM_WO_GPS": ("Commander", "Arming without GNSS configuration", ""),
    "COM_RCL_EXCEPT": ("Commander", "RC loss exceptions", ""),
    "NAV_RCL_ACT": ("Commander", "Manual control loss failsafe mode", ""),
    "NAV_DLL_ACT": ("Commander", "Set data link loss failsafe mode", ""),
    "RTL_RETURN_ALT": ("Return Mode", "Return mode return altitude", "m"),
    "RTL_DESCEND_ALT": ("Return Mode", "Return mode loiter altitude", "m"),
    "GF_ACTION": ("Geofence", "Geofence violation action", ""),
    "GF_MAX_HOR_DIST": ("Geofence", "Max horizontal distance from home", "m"),
    "GF_MAX_VER_DIST": ("Geofence", "Max vertical distance above home", "m"),
    "NAV_ACC_RAD": ("Mission", "Acceptance radius", "m"),
    "NAV_MC_ALT_RAD": ("Mission", "Acceptance radius for multicopter altitude", "m"),
    "BAT_N_CELLS": ("Battery Calibration", "Number of cells", ""),
    "BAT_CAPACITY": ("Battery Calibration", "Battery capacity", "mAh"),
}


def parameter_metadata(params: ParamStore) -> bytes:
    """The parameters' metadata as PX4's Tools/px4params/jsonout.py writes parameters.json (version 1, sorted
    keys), defaults being the values now: call it at boot, before any PARAM_SET."""
    entries = []
    for p in filter(None, (params.by_index(i) for i in range(len(params)))):
        typed: Callable[[float], float | int] = int if p.type == INT32 else float
        entry: dict[str, object] = {"name": p.name, "type": "Int32" if p.type == INT32 else "Float"}
        entry["default"] = typed(p.value)
        entry["category"] = "Standard"
        if math.isfinite(p.lo):
            entry["min"] = typed(p.lo)
        if math.isfinite(p.hi):
            entry["max"] = typed(p.hi)
        if p.name in PARAMETER_DESCRIPTIONS:
            entry["group"], entry["shortDesc"], units = PARAMETER_DESCRIPTIONS[p.name]
            if units:
                entry["units"] = units
        entries.append(entry)
    return json.dumps({"version": 1, "parameters": entries}, sort_keys=True).encode()


def vehicle_files(params: ParamStore) -> dict[str, bytes]:
    """The files a SITL vehicle serves: PX4's general component metadata, listing the parameter metadata with
    its CRC (PX4's generator takes the CRC of the uncompressed file, with `crc32_mavlink`)."""
    parameters = parameter_metadata(params)
    listing = {
        "type": COMP_METADATA_TYPE_PARAMETER,
        "uri": PARAMETER_METADATA_URI,
        "fileCrc": crc32_mavlink(parameters),
    }
    general = json.dumps({"version": 1, "metadataTypes": [listing]}, sort_keys=True).encode()
    return {GENERAL_METADATA_PATH: general, PARAMETER_METADATA_PATH: parameters}


@dataclass(frozen=True)
class ComponentMetadata:
    """The fields of COMPONENT_METADATA (397), the vehicle's answer to MAV_CMD_REQUEST_MESSAGE(397)."""

    time_boot_ms: int
    file_crc: int
    uri: str = GENERAL_METADATA_URI

    def payload(self) -> bytes:
        return struct.pack("<II100s", self.time_boot_ms & 0xFFFFFFFF, self.file_crc, self.uri.encode()[:99])

    def message(self) -> mavlink2.MAVLink_message:
        """A message that `pack(mav)`s like pymavlink's own, signing included."""
        return _ComponentMetadataMessage(self)


def component_metadata(files: Mapping[str, bytes], time_boot_ms: int) -> ComponentMetadata:
    """COMPONENT_METADATA for `files` (from `vehicle_files`): the CRC of the general metadata file as served."""
    return ComponentMetadata(time_boot_ms, crc32_mavlink(files[GENERAL_METADATA_PATH]))


class _ComponentMetadataMessage(mavlink2.MAVLink_message):
    id = COMPONENT_METADATA_ID
    msgname = "COMPONENT_METADATA"
    fieldnames: ClassVar[list[str]] = ["time_boot_ms", "file_crc", "uri"]
    ordered_fieldnames: ClassVar[list[str]] = fieldnames
    fieldtypes: ClassVar[list[str]] = ["uint32_t", "uint32_t", "char"]
    crc_extra = COMPONENT_METADATA_CRC_EXTRA

    def __init__(self, fields: ComponentMetadata) -> None:
        super().__init__(COMPONENT_METADATA_ID, self.msgname)
        self._fieldnames = self.fieldnames
        self.fields = fields
        self.time_boot_ms, self.file_crc, self.uri = fields.time_boot_ms, fields.file_crc, fields.uri

    def pack(self, mav: mavlink2.MAVLink, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.fields.payload(), force_mavlink1=force_mavlink1)


__all__ = [
    "GENERAL_METADATA_PATH",
    "GENERAL_METADATA_URI",
    "MAX_DATA_LEN",
    "PARAMETER_DESCRIPTIONS",
    "PARAMETER_METADATA_PATH",
    "PARAMETER_METADATA_URI",
    "PAYLOAD_LEN",
    "ComponentMetadata",
    "FtpError",
    "FtpPayload",
    "FtpServer",
    "Opcode",
    "Sender",
    "component_metadata",
    "crc32_mavlink",
    "decode",
    "encode",
    "parameter_metadata",
    "vehicle_files",
]
