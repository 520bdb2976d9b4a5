"""PX4 parameters of a SITL vehicle and their MAVLink encoding (the parameter protocol's data side).

Only the parameters this SITL acts on, plus the few MAVSDK and ground stations ask for, under PX4's names and
types. Defaults follow PX4 except where a Crazyflie in a 2.5 m high arena needs smaller numbers (takeoff and
return altitudes, speeds); those take the vehicle profile's limits. Integer parameters travel bytewise in the
float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), as PX4 sends them and MAVSDK expects.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from flightstack.config import ConfigError
from flightstack.profile import VehicleProfile

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32


@dataclass
class Param:
    name: str
    value: float
    type: int  # REAL32 or INT32
    lo: float = -math.inf
    hi: float = math.inf


def encode_value(value: float, param_type: int) -> float:
    """The float that carries `value` in PARAM_VALUE / PARAM_SET."""
    if param_type == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(wire: float, param_type: int) -> float:
    """The value a PARAM_SET float carries, for a parameter of `param_type`."""
    if param_type == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def default_params(profile: VehicleProfile, sysid: int) -> list[Param]:
    c = profile.controller
    return [
        Param("MAV_SYS_ID", sysid, INT32, 1, 254),
        Param("MAV_TYPE", mavlink2.MAV_TYPE_QUADROTOR, INT32),
        Param("SYS_AUTOSTART", 0, INT32),
        Param("MIS_TAKEOFF_ALT", 1.0, REAL32, 0.1, 100.0),  # PX4: 2.5 m
        Param("MPC_TKO_SPEED", min(0.5, c.max_velocity_z_m_s), REAL32, 0.1, c.max_velocity_z_m_s),
        Param("MPC_LAND_SPEED", min(0.4, c.max_velocity_z_m_s), REAL32, 0.1, c.max_velocity_z_m_s),
        Param("MPC_XY_VEL_MAX", c.max_velocity_xy_m_s, REAL32, 0.1, c.max_velocity_xy_m_s),
        Param("MPC_XY_CRUISE", min(1.0, c.max_velocity_xy_m_s), REAL32, 0.1, c.max_velocity_xy_m_s),
        Param("MPC_Z_VEL_MAX_UP", c.max_velocity_z_m_s, REAL32, 0.1, c.max_velocity_z_m_s),
        Param("MPC_Z_VEL_MAX_DN", c.max_velocity_z_m_s, REAL32, 0.1, c.max_velocity_z_m_s),
        Param("MPC_XY_P", 0.95, REAL32, 0.0, 2.0),
        Param("MPC_Z_P", 1.0, REAL32, 0.0, 2.0),
        Param("MPC_YAW_P", 2.8, REAL32, 0.0, 5.0),  # MC_YAW_P in PX4; the heading loop gain here
        Param("COM_OF_LOSS_T", 1.0, REAL32, 0.0, 60.0),
        # 0 position, 1 altitude, 2 manual (all three: hold here, no RC), 3 return, 4 land, 5 hold,
        # 6 terminate, 7 disarm
        Param("COM_OBL_RC_ACT", 0, INT32, 0, 7),
        Param("COM_DISARM_LAND", 2.0, REAL32, -1.0, 20.0),
        Param("COM_DISARM_PRFLT", 10.0, REAL32, -1.0, 60.0),
        Param("COM_ARM_WO_GPS", 1, INT32, 0, 2),
        Param("COM_RCL_EXCEPT", 4, INT32, 0, 31),  # bit 2: offboard ignores RC loss (no RC in SITL)
        Param("NAV_RCL_ACT", 2, INT32, 0, 6),
        Param("NAV_DLL_ACT", 0, INT32, 0, 6),
        Param("RTL_RETURN_ALT", 1.0, REAL32, 0.0, 150.0),  # PX4: 60 m
        Param("RTL_DESCEND_ALT", 0.5, REAL32, 0.0, 100.0),
        # 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land (PX4's default: hold)
        Param("GF_ACTION", 2, INT32, 0, 5),
        Param("GF_MAX_HOR_DIST", 0.0, REAL32, 0.0, 10000.0),  # from home, m; 0: no limit
        Param("GF_MAX_VER_DIST", 0.0, REAL32, 0.0, 1000.0),  # above home, m; 0: no limit
        Param("NAV_ACC_RAD", 0.15, REAL32, 0.05, 200.0),  # PX4: 10 m
        Param("NAV_MC_ALT_RAD", 0.1, REAL32, 0.05, 10.0),  # PX4: 0.8 m
        Param("BAT_N_CELLS", profile.battery.cells, INT32, 1, 14),
        Param("BAT_CAPACITY", profile.battery.capacity_mah, REAL32, 0.0, 1e5),
    ]


def check_overrides(params: list[Param], overrides: dict[str, object], source: str = "params") -> dict[str, float]:
    """Parameter defaults asked for (`sim-bullet sitl --param NAME=VALUE`), checked against `params`: every
    name known, every value a finite number in the parameter's range, a whole number for an integer one.
    A value out of range is refused, never clamped as a PARAM_SET from a ground station is: a default is
    what the user typed. Errors name `source` and the parameter."""
    known = {p.name: p for p in params}
    checked: dict[str, float] = {}
    for name, value in overrides.items():
        p = known.get(name)
        if p is None:
            raise ConfigError(source, name, f"unknown SITL parameter; known: {sorted(known)}")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(source, name, f"must be a finite number, got {value!r}")
        if p.type == INT32 and value != int(value):
            raise ConfigError(source, name, f"must be an integer, got {value!r}")
        if not p.lo <= value <= p.hi:
            raise ConfigError(source, name, f"must be in [{p.lo:g}, {p.hi:g}], got {value!r}")
        checked[name] = float(value)
    return checked


class ParamStore:
    """The parameters of one vehicle, by name and by index (the order of PARAM_REQUEST_LIST)."""

    def __init__(self, params: list[Param], overrides: dict[str, float] | None = None) -> None:
        self._params = list(params)
        self._index = {p.name: i for i, p in enumerate(self._params)}
        for name, value in check_overrides(self._params, overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._params)

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def get(self, name: str) -> float:
        return self._params[self._index[name]].value

    def set(self, name: str, value: float) -> bool:
        """Set a parameter, clamped to its range; False if the value is not a finite number."""
        p = self._params[self._index[name]]
        if not math.isfinite(value):
            return False
        value = min(max(value, p.lo), p.hi)
        p.value = float(round(value)) if p.type == INT32 else float(value)
        return True

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def by_index(self, index: int) -> Param | None:
        return self._params[index] if 0 <= index < len(self._params) else None

    def by_name(self, name: str) -> Param | None:
        i = self._index.get(name)
        return None if i is None else self._params[i]


def param_name(raw: bytes | str) -> str:
    """A param_id field as text: up to 16 characters, NUL-terminated only when shorter."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


__all__ = ["INT32", "REAL32", "Param", "ParamStore", "decode_value", "default_params", "encode_value", "param_name"]
