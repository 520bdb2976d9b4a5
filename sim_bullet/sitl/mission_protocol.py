"""The MAVLink mission protocol of one SITL vehicle, as PX4's mission manager runs it: upload, download, clear
and set-current for the mission, fence and rally plans.

- Upload: MISSION_COUNT, then the vehicle asks for each item (MISSION_REQUEST_INT, or MISSION_REQUEST to a
  client that sends float items), re-asking after `RETRY_S`, and answers MISSION_ACK once every item is in.
  A plan is stored only whole and checked (`mission.check_item`, `mission.check_plan`): an item refused,
  a transfer cancelled or silent for `TIMEOUT_S`, or a MISSION_COUNT over the plan's capacity leaves the
  stored plan as it was and is answered with PX4's MAV_MISSION_RESULT. A count of 0 clears the plan.
- Download: MISSION_REQUEST_LIST, MISSION_COUNT, then the item asked for (the one asked before again, for
  a lost reply; any other is an error that ends the transfer), until the client's MISSION_ACK.
- One transfer at a time per vehicle, with one partner (its link, system and component): another client
  or link is answered MAV_MISSION_ERROR meanwhile, as PX4 answers a second MAVLink instance.
- MISSION_CLEAR_ALL (one type or all) and MISSION_SET_CURRENT; only messages addressed to this vehicle
  (its system id and the autopilot, mission-planner or broadcast component), as PX4 checks.
The protocol keeps the plans (`MissionStore`) and tells the vehicle when one changes; what the plans mean in
flight is `mission`'s and the commander's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from .mission import (
    ACCEPTED,
    ERROR,
    MAX_ITEMS,
    MISSION,
    MISSION_TYPES,
    TYPE_NAMES,
    MissionItem,
    check_item,
    check_plan,
    plan_crc,
)

RETRY_S = 0.25  # PX4: an item asked for and not received within 250 ms is asked for again
TIMEOUT_S = 5.0  # PX4: a transfer whose partner is silent this long is abandoned
MISSION_PLANNER_COMPONENT = mavlink2.MAV_COMP_ID_MISSIONPLANNER


@dataclass
class MissionStore:
    """The plans of a vehicle by mission type, each with its opaque id (`mission.plan_crc`)."""

    plans: dict[int, list[MissionItem]] = field(default_factory=lambda: {t: [] for t in MISSION_TYPES})
    ids: dict[int, int] = field(default_factory=lambda: dict.fromkeys(MISSION_TYPES, 0))

    def replace(self, mission_type: int, items: list[MissionItem]) -> None:
        self.plans[mission_type] = list(items)
        self.ids[mission_type] = plan_crc(items)


@dataclass
class _Transfer:
    direction: str  # "upload" (client to vehicle) or "download"
    link: Any
    sysid: int
    compid: int
    mission_type: int
    count: int
    seq: int = 0  # upload: the item awaited; download: the next item to send
    items: list[MissionItem] = field(default_factory=list)
    last_heard_s: float = 0.0
    last_asked_s: float = 0.0


class MissionProtocol:
    """One vehicle's mission manager. `on_change(mission_type)` is called after a plan changed;
    `set_current(seq)` asks the navigator to make `seq` current (True if it could), `current_seq()` says
    which is; `say(severity, text)` queues a STATUSTEXT."""

    def __init__(
        self,
        sysid: int,
        store: MissionStore,
        on_change: Callable[[int], None],
        set_current: Callable[[int], bool],
        current_seq: Callable[[], int],
        say: Callable[[int, str], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.sysid = sysid
        self.store = store
        self.on_change = on_change
        self.set_current = set_current
        self.current_seq = current_seq
        self.say = say
        self.clock = clock
        self.transfer: _Transfer | None = None
        self.int_mode: dict[int, bool] = {}  # per link (by id): ask for MISSION_ITEM_INT, unless the client sends float
        self._last_upload: tuple[Any, int, int, int, int] | None = None  # link, sysid, compid, type, count
        self.stats = {"uploads": 0, "downloads": 0, "refused": 0, "timeouts": 0}
        self.handlers: dict[str, Callable[[Any, Any], None]] = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM": self._on_item,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST": self._on_request,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current,
        }

    def handle(self, link, m) -> None:
        """One mission-protocol message from `link` (already from an allowed sender)."""
        if m.target_system != self.sysid or m.target_component not in (
            0,
            mavlink2.MAV_COMP_ID_AUTOPILOT1,
            MISSION_PLANNER_COMPONENT,
        ):
            return
        self.handlers[m.get_type()](link, m)

    def tick(self) -> None:
        """Re-ask for a missing upload item, or abandon a silent transfer."""
        t = self.transfer
        if t is None:
            return
        now = self.clock()
        if now - t.last_heard_s > TIMEOUT_S:
            self.transfer = None
            self.stats["timeouts"] += 1
            self.say(mavlink2.MAV_SEVERITY_CRITICAL, f"Operation timeout: {TYPE_NAMES[t.mission_type]} transfer")
        elif t.direction == "upload" and now - t.last_asked_s > RETRY_S:
            self._ask(t)

    # -- upload ---------------------------------------------------------------------------------------
    def _on_count(self, link, m) -> None:
        t = self.transfer
        mission_type = getattr(m, "mission_type", MISSION)
        if t is not None:
            if t.direction == "upload" and self._partner(t, link, m) and t.seq == 0:
                t.last_heard_s = self.clock()
                self._ask(t)  # our first request was lost
            else:
                self._ack(link, m.get_srcSystem(), m.get_srcComponent(), ERROR, mission_type)
                self.say(mavlink2.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: Busy")
            return
        if mission_type not in MISSION_TYPES:
            self._ack(link, m.get_srcSystem(), m.get_srcComponent(), mavlink2.MAV_MISSION_INVALID, mission_type)
            return
        if m.count > MAX_ITEMS[mission_type]:
            self.stats["refused"] += 1
            self._ack(link, m.get_srcSystem(), m.get_srcComponent(), mavlink2.MAV_MISSION_NO_SPACE, mission_type)
            return
        if m.count == 0:
            self._store(mission_type, [])
            self._ack(link, m.get_srcSystem(), m.get_srcComponent(), ACCEPTED, mission_type)
            return
        now = self.clock()
        self.transfer = _Transfer("upload", link, m.get_srcSystem(), m.get_srcComponent(), mission_type, m.count)
        self.transfer.last_heard_s = now
        self._ask(self.transfer)

    def _on_item(self, link, m) -> None:
        t = self.transfer
        as_int = m.get_type() == "MISSION_ITEM_INT"
        source = (m.get_srcSystem(), m.get_srcComponent())
        if t is None or t.direction != "upload":
            last = self._last_upload
            if t is None and last is not None and (link, *source) == last[:3] and m.seq == last[4] - 1:
                self._ack(link, *source, ACCEPTED, last[3])  # the client lost our final ACK
            else:
                self._ack(link, *source, ERROR, getattr(m, "mission_type", MISSION))
            return
        if not self._partner(t, link, m):
            self._ack(link, *source, ERROR, getattr(m, "mission_type", MISSION))
            return
        t.last_heard_s = self.clock()
        self.int_mode[id(link)] = as_int
        if getattr(m, "mission_type", MISSION) != t.mission_type:
            self._refuse(t, ERROR, "item of another mission type")
            return
        if m.seq != t.seq:
            return  # PX4 ignores an item out of order; the retry asks for the right one again
        item = MissionItem.from_message(m)
        result = check_item(item)
        if result != ACCEPTED:
            self._refuse(t, result, f"item {m.seq} (command {m.command}, frame {m.frame}) refused")
            return
        t.items.append(item)
        t.seq += 1
        if t.seq < t.count:
            self._ask(t)
            return
        why = check_plan(t.items)
        if why is not None:
            self._refuse(t, ERROR, why)
            return
        self.transfer = None
        self._last_upload = (link, t.sysid, t.compid, t.mission_type, t.count)
        self._store(t.mission_type, t.items)
        self.stats["uploads"] += 1
        self._ack(link, t.sysid, t.compid, ACCEPTED, t.mission_type)

    def _ask(self, t: _Transfer) -> None:
        t.last_asked_s = self.clock()
        encoder = t.link.encoder
        if self.int_mode.get(id(t.link), True):
            message = encoder.mission_request_int_encode(t.sysid, t.compid, t.seq, mission_type=t.mission_type)
        else:
            message = encoder.mission_request_encode(t.sysid, t.compid, t.seq, mission_type=t.mission_type)
        t.link.send(message)

    def _refuse(self, t: _Transfer, result: int, why: str) -> None:
        self.transfer = None
        self.stats["refused"] += 1
        self._ack(t.link, t.sysid, t.compid, result, t.mission_type)
        self.say(mavlink2.MAV_SEVERITY_CRITICAL, f"{TYPE_NAMES[t.mission_type]} upload refused: {why}")

    def _store(self, mission_type: int, items: list[MissionItem]) -> None:
        self.store.replace(mission_type, items)
        self.on_change(mission_type)

    # -- download -------------------------------------------------------------------------------------
    def _on_request_list(self, link, m) -> None:
        mission_type = getattr(m, "mission_type", MISSION)
        t = self.transfer
        if t is not None and not (t.direction == "download" and self._partner(t, link, m)):
            self.say(mavlink2.MAV_SEVERITY_INFO, "Mission download request ignored, already active")
            return
        if mission_type not in MISSION_TYPES:
            self._ack(link, m.get_srcSystem(), m.get_srcComponent(), mavlink2.MAV_MISSION_INVALID, mission_type)
            return
        items = self.store.plans[mission_type]
        self.transfer = None
        if items:
            self.transfer = _Transfer(
                "download", link, m.get_srcSystem(), m.get_srcComponent(), mission_type, len(items)
            )
            self.transfer.last_heard_s = self.clock()
        link.send(
            link.encoder.mission_count_encode(
                m.get_srcSystem(), m.get_srcComponent(), len(items), mission_type=mission_type
            )
        )

    def _on_request(self, link, m) -> None:
        t = self.transfer
        if t is None or t.direction != "download":
            return  # PX4 ignores a request outside a transfer silently (buggy OSDs send them)
        if not self._partner(t, link, m) or getattr(m, "mission_type", MISSION) != t.mission_type:
            return
        t.last_heard_s = self.clock()
        if m.seq == t.seq and t.seq < t.count:
            t.seq += 1
        elif m.seq != t.seq - 1:
            self.transfer = None
            self._ack(link, t.sysid, t.compid, ERROR, t.mission_type)
            self.say(mavlink2.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: Req. WP was unexpected")
            return
        as_int = m.get_type() == "MISSION_REQUEST_INT"
        item = self.store.plans[t.mission_type][m.seq]
        current = self.current_seq() if t.mission_type == MISSION else -1
        link.send(item.encode(link.encoder, (t.sysid, t.compid), as_int, current))

    def _on_ack(self, link, m) -> None:
        t = self.transfer
        if t is None or not self._partner(t, link, m):
            return
        if t.direction == "download":
            self.transfer = None
            if m.type == ACCEPTED:
                self.stats["downloads"] += 1
        elif m.type == mavlink2.MAV_MISSION_OPERATION_CANCELLED:
            self.transfer = None
        elif m.type == mavlink2.MAV_MISSION_UNSUPPORTED:  # the client does not speak this item form: the other
            self.int_mode[id(link)] = not self.int_mode.get(id(link), True)
            self._ask(t)

    # -- clear and current ----------------------------------------------------------------------------
    def _on_clear_all(self, link, m) -> None:
        mission_type = getattr(m, "mission_type", MISSION)
        if self.transfer is not None:
            self.say(mavlink2.MAV_SEVERITY_CRITICAL, "WPM: IGN CLEAR CMD: Busy")
            return
        types = MISSION_TYPES if mission_type == mavlink2.MAV_MISSION_TYPE_ALL else (mission_type,)
        if not set(types) <= set(MISSION_TYPES):
            self._ack(link, m.get_srcSystem(), m.get_srcComponent(), mavlink2.MAV_MISSION_INVALID, mission_type)
            return
        for each in types:
            self._store(each, [])
        self._ack(link, m.get_srcSystem(), m.get_srcComponent(), ACCEPTED, mission_type)

    def _on_set_current(self, link, m) -> None:
        if self.transfer is not None:
            self.say(mavlink2.MAV_SEVERITY_CRITICAL, "WPM: IGN WP CURR CMD: Busy")
        elif not self.set_current(m.seq):
            self.say(mavlink2.MAV_SEVERITY_CRITICAL, "WPM: WP CURR CMD: Not in list")

    # -- helpers --------------------------------------------------------------------------------------
    @staticmethod
    def _partner(t: _Transfer, link, m) -> bool:
        return link is t.link and m.get_srcSystem() == t.sysid and m.get_srcComponent() == t.compid

    @staticmethod
    def _ack(link, sysid: int, compid: int, result: int, mission_type: int) -> None:
        link.send(link.encoder.mission_ack_encode(sysid, compid, result, mission_type=mission_type))


__all__ = ["RETRY_S", "TIMEOUT_S", "MissionProtocol", "MissionStore"]
