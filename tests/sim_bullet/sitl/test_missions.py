"""The SITL's missions, geofence and mission protocol: the navigator and the geofence rules on the commander
alone (a point-mass vehicle, no sockets), then the protocol over real UDP with a raw pymavlink client:
float and int uploads, PX4's refusals, retries, a client that vanishes mid-upload, lost replies, downloads,
clear and set-current, and a fuzz of the protocol that leaves a hovering vehicle flying."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.profile import load_profile
from sim_bullet.sitl.frames import GeoOrigin
from sim_bullet.sitl.mission import (
    FENCE,
    MISSION,
    RALLY,
    Geofence,
    MissionItem,
    check_item,
    check_plan,
    rally_points,
    resolve,
)
from sim_bullet.sitl.mission_protocol import RETRY_S, TIMEOUT_S
from sim_bullet.sitl.params import ParamStore, default_params
from sim_bullet.sitl.px4_modes import ACCEPTED, DENIED, Commander, Mode, VehicleState
from tests.mavlink_client import RawClient, running_vehicle

ORIGIN = GeoOrigin()
REST_Z = 0.015
REL_INT = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
NO_OBSTACLES = {"arena.obstacles": None, "sensors.noise": False}


def degE7(east: float, north: float) -> tuple[int, int]:
    lat, lon, _ = ORIGIN.to_global(np.array([east, north, 0.0]))
    return round(lat * 1e7), round(lon * 1e7)


def item(seq, command, east=None, north=None, z=0.0, p=(0.0, 0.0, 0.0, math.nan), frame=REL_INT, kind=MISSION):
    x, y = (0, 0) if east is None else degE7(east, north)
    if frame == mavlink2.MAV_FRAME_MISSION:
        x = y = 0
    return MissionItem(seq, frame, command, 0, 1, *p, float(x), float(y), z, kind)


class PointMass:
    """A vehicle that goes exactly where the commander's velocity says: the navigator's logic, no physics."""

    def __init__(self, commander: Commander, position=(0.0, 0.0, REST_Z)) -> None:
        self.c = commander
        self.p = np.array(position, dtype=float)
        self.v = np.zeros(3)
        self.t = 0.0
        self.trace: list[np.ndarray] = []

    def state(self) -> VehicleState:
        return VehicleState(self.p.copy(), self.v.copy(), 0.0, 0.0, self.p[2] - REST_Z, True, False)

    def run(self, seconds: float, dt: float = 0.02, until=None) -> None:
        for _ in range(int(seconds / dt)):
            guidance = self.c.update(self.t, self.state())
            self.v = guidance.velocity_m_s if guidance.motors_on else np.zeros(3)
            self.p = self.p + self.v * dt
            if self.p[2] <= REST_Z:  # the floor stops it
                self.p[2], self.v[2] = REST_Z, 0.0
            self.t += dt
            self.trace.append(self.p.copy())
            if until is not None and until():
                return


@pytest.fixture(scope="module")
def profile():
    return load_profile("cf21")


def commander(profile, **params) -> Commander:
    return Commander(ParamStore(default_params(profile, 1), params), np.array([0.0, 0.0, REST_Z]), 0.0, 3.0)


# -- the navigator ---------------------------------------------------------------------------------------
def test_a_mission_flies_takeoff_waypoints_speed_hold_jump_and_landing(profile):
    c = commander(profile, COM_DISARM_LAND=0.5)
    plan = [
        item(0, mavlink2.MAV_CMD_NAV_TAKEOFF, z=1.0),
        item(1, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, 1.0, p=(0.0, 0.1, 0.0, math.nan)),
        item(2, mavlink2.MAV_CMD_DO_CHANGE_SPEED, p=(1.0, 0.25, -1.0, 0.0), frame=mavlink2.MAV_FRAME_MISSION),
        item(3, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 1.0, 1.2, p=(1.0, 0.1, 0.0, math.nan)),  # hold 1 s
        item(4, mavlink2.MAV_CMD_DO_JUMP, p=(1.0, 1.0, 0.0, 0.0), frame=mavlink2.MAV_FRAME_MISSION),  # once more
        item(5, mavlink2.MAV_CMD_NAV_LAND, 0.0, 1.0),
    ]
    c.load_mission(resolve(plan, ORIGIN))
    vehicle = PointMass(c)
    vehicle.run(0.1)
    assert c.set_mode(Mode.AUTO_MISSION)[0] == ACCEPTED and c.arm()[0] == ACCEPTED
    vehicle.run(60.0, until=lambda: not c.armed)
    assert not c.armed and c.landed and c.mission.finished
    reached = [seq for kind, seq in c.mission.events if kind == "reached"]
    assert reached == [0, 1, 2, 3, 4, 1, 2, 3, 4, 5]  # the jump flown once, every item reached in order
    trace = np.array(vehicle.trace)
    for east, north, z in ((1.0, 0.0, 1.0), (1.0, 1.0, 1.2)):
        assert np.linalg.norm(trace - [east, north, z + REST_Z], axis=1).min() < 0.1
    assert np.hypot(*(vehicle.p[:2] - [0.0, 1.0])) < 0.15  # landed on the landing item
    # after DO_CHANGE_SPEED the legs are flown at 0.25 m/s, before it at the cruise speed
    speeds = np.linalg.norm(np.diff(trace[:, :2], axis=0), axis=1) / 0.02
    assert speeds.max() == pytest.approx(c.params.get("MPC_XY_CRUISE"), rel=0.05)
    takeoff_done = int(np.argmax(trace[:, 2] > 0.95))
    first_leg = speeds[takeoff_done : takeoff_done + 40]
    assert first_leg.max() > 0.5  # cruise before the change
    assert c.mission.speed_xy == pytest.approx(0.25)


def test_a_mission_started_on_the_ground_without_a_takeoff_climbs_first_then_pauses_and_resumes(profile):
    c = commander(profile, MIS_TAKEOFF_ALT=0.8)
    c.load_mission(resolve([item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 2.0, 0.0, 0.5)], ORIGIN))
    vehicle = PointMass(c)
    vehicle.run(0.1)
    assert c.arm()[0] == ACCEPTED and c.set_mode(Mode.AUTO_MISSION)[0] == ACCEPTED
    vehicle.run(4.0, until=lambda: vehicle.p[2] > 0.7)
    assert vehicle.p[2] > 0.7 and abs(vehicle.p[0]) < 0.02  # straight up to MIS_TAKEOFF_ALT first
    vehicle.run(1.0)
    assert c.set_mode(Mode.AUTO_LOITER)[0] == ACCEPTED  # pause
    paused = vehicle.p.copy()
    vehicle.run(2.0)
    assert np.linalg.norm(vehicle.p - paused) < 0.1 and not c.mission.finished
    assert c.mission.state(active=False) == mavlink2.MISSION_STATE_PAUSED
    assert c.set_mode(Mode.AUTO_MISSION)[0] == ACCEPTED  # resume
    vehicle.run(10.0, until=lambda: c.mission.finished)
    assert c.mission.finished and np.linalg.norm(vehicle.p - [2.0, 0.0, 0.5 + REST_Z]) < 0.16  # the radius
    vehicle.run(3.0)
    assert np.linalg.norm(vehicle.p - [2.0, 0.0, 0.5 + REST_Z]) < 0.02  # then holds on the last waypoint
    assert c.mission.state(active=True) == mavlink2.MISSION_STATE_COMPLETE


def test_mission_mode_needs_a_mission_and_a_return_item_switches_to_return(profile):
    c = commander(profile)
    c.update(0.0, PointMass(c).state())
    assert c.set_mode(Mode.AUTO_MISSION)[0] == DENIED
    assert c.start_mission(3)[0] == DENIED
    c.load_mission(
        resolve(
            [
                item(0, mavlink2.MAV_CMD_NAV_TAKEOFF, z=0.6),
                item(1, mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=mavlink2.MAV_FRAME_MISSION),
            ],
            ORIGIN,
        )
    )
    vehicle = PointMass(c)
    vehicle.run(0.1)
    assert c.arm()[0] == ACCEPTED and c.start_mission(0)[0] == ACCEPTED
    vehicle.run(10.0, until=lambda: c.mode is Mode.AUTO_RTL)
    assert c.mode is Mode.AUTO_RTL and c.mission.finished


def test_return_flies_to_the_nearest_rally_point(profile):
    c = commander(profile)
    rally = [item(0, mavlink2.MAV_CMD_NAV_RALLY_POINT, 3.0, 0.0, 0.0, kind=RALLY)]
    c.rally = rally_points(rally, ORIGIN)
    vehicle = PointMass(c)
    vehicle.run(0.1)
    c.arm()
    c.takeoff()
    vehicle.run(5.0, until=lambda: c.mode is Mode.AUTO_LOITER)
    c.hold(np.array([2.5, 0.0, 1.0]))
    vehicle.run(8.0)
    c.return_to_launch()
    vehicle.run(30.0, until=lambda: not c.armed)
    assert np.hypot(*(vehicle.p[:2] - [3.0, 0.0])) < 0.15  # the rally point, nearer than home


def test_reposition_flies_at_its_speed(profile):
    c = commander(profile)
    vehicle = PointMass(c)
    vehicle.run(0.1)
    c.arm()
    c.takeoff()
    vehicle.run(5.0, until=lambda: c.mode is Mode.AUTO_LOITER)
    c.hold(np.array([2.0, 0.0, 1.0]), speed_m_s=0.3)
    vehicle.run(1.0)
    assert np.hypot(*vehicle.v[:2]) == pytest.approx(0.3, rel=0.02)


# -- the geofence ------------------------------------------------------------------------------------------
def fence_plan() -> list[MissionItem]:
    square = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
    polygon = [
        item(k, mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, e, n, p=(4, 0, 0, 0), kind=FENCE)
        for k, (e, n) in enumerate(square)
    ]
    circle = item(4, mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 0.5, 0.5, p=(0.2, 0, 0, 0), kind=FENCE)
    return [*polygon, circle]


def test_geofence_zones():
    fence = Geofence.from_items(fence_plan(), ORIGIN)
    assert fence.violation(np.array([0.0, 0.0])) is None
    assert "exclusion" in fence.violation(np.array([0.5, 0.45]))
    assert "inclusion" in fence.violation(np.array([1.2, 0.0]))
    assert not Geofence() and Geofence().violation(np.array([100.0, 0.0])) is None
    assert check_plan(fence_plan()) is None
    broken = fence_plan()[:3] + fence_plan()[4:]  # a 4-vertex polygon with 3 vertices
    assert "consecutive" in check_plan(broken)


@pytest.mark.parametrize(
    ("action", "mode", "armed"),
    [
        (1, Mode.AUTO_LOITER, True),
        (2, Mode.AUTO_LOITER, True),
        (3, Mode.AUTO_RTL, True),
        (4, None, False),
        (5, Mode.AUTO_LAND, True),
    ],
)
def test_a_breach_takes_gf_action_once(profile, action, mode, armed):
    c = commander(profile, GF_ACTION=action)
    c.geofence = Geofence.from_items(fence_plan(), ORIGIN)
    vehicle = PointMass(c)
    vehicle.run(0.1)
    assert c.arm()[0] == ACCEPTED and c.takeoff()[0] == ACCEPTED
    vehicle.run(5.0, until=lambda: c.mode is Mode.AUTO_LOITER)
    assert c.fence_breach is None and c.fence_breaches == 0
    c.hold(np.array([1.6, -0.5, 1.0]))  # out of the square
    vehicle.run(6.0, until=lambda: c.fence_breaches > 0)
    assert c.fence_breaches == 1 and "inclusion" in c.fence_breach
    assert any("Geofence breached" in text for _, text in c.messages)
    if mode is not None:
        assert c.mode is mode
    assert c.armed == armed
    if action == 1:  # a warning only: the hold goes on to the target, outside, with no second breach
        vehicle.run(3.0)
        assert vehicle.p[0] > 1.5 and c.fence_breaches == 1


def test_distance_limits_and_arming_outside(profile):
    c = commander(profile, GF_MAX_VER_DIST=0.5, GF_ACTION=2)
    assert c.geofence_on
    vehicle = PointMass(c)
    vehicle.run(0.1)
    c.arm()
    c.takeoff()  # to 1 m, above the 0.5 m limit
    vehicle.run(5.0, until=lambda: c.fence_breaches > 0)
    assert "above 0.5 m" in c.fence_breach and c.mode is Mode.AUTO_LOITER
    c = commander(profile, GF_ACTION=2)
    c.geofence = Geofence.from_items(fence_plan(), ORIGIN)
    outside = PointMass(c, (3.0, 0.0, REST_Z))
    outside.run(0.1)
    result, reason = c.arm()
    assert result == DENIED and "geofence" in reason
    assert not commander(profile, GF_ACTION=0, GF_MAX_HOR_DIST=5.0).geofence_on  # action none: off


# -- item checks ---------------------------------------------------------------------------------------------
def test_items_refused_as_px4_refuses_them():
    assert check_item(item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, 1.0)) == mavlink2.MAV_MISSION_ACCEPTED
    local = item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, 1.0, frame=mavlink2.MAV_FRAME_LOCAL_NED)
    assert check_item(local) == mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
    assert (
        check_item(item(0, mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 1.0, 0.0)) == mavlink2.MAV_MISSION_UNSUPPORTED
    )
    assert check_item(item(0, 31337, 1.0, 0.0)) == mavlink2.MAV_MISSION_UNSUPPORTED
    nan_z = item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, math.nan)
    assert check_item(nan_z) == mavlink2.MAV_MISSION_INVALID_PARAM7
    bad_hold = item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, 1.0, p=(-1.0, 0, 0, 0))
    assert check_item(bad_hold) == mavlink2.MAV_MISSION_INVALID_PARAM1
    two_vertices = item(0, mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 0, p=(2, 0, 0, 0), kind=FENCE)
    assert check_item(two_vertices) == mavlink2.MAV_MISSION_INVALID_PARAM1
    off_globe = MissionItem(0, REL_INT, mavlink2.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 95e7, 0.0, 1.0)
    assert check_item(off_globe) == mavlink2.MAV_MISSION_INVALID_PARAM5_X
    jump_out = [item(0, mavlink2.MAV_CMD_DO_JUMP, p=(7, 1, 0, 0), frame=mavlink2.MAV_FRAME_MISSION)]
    assert "DO_JUMP" in check_plan(jump_out)


# -- the protocol over UDP ---------------------------------------------------------------------------------
class FakeClock:
    """The mission protocol's clock, advanced by hand: timeouts without waiting for them."""

    def __init__(self) -> None:
        import time

        self.now = time.monotonic
        self.offset = 0.0

    def __call__(self) -> float:
        return self.now() + self.offset


@pytest.fixture
def vehicle():
    with running_vehicle(NO_OBSTACLES) as (server, client):
        clock = FakeClock()
        server.vehicles[0].mission_protocol.clock = clock
        yield server.vehicles[0], client, clock


def is_type(*names):
    return lambda m: m.get_type() in names


def send_item(client: RawClient, it: MissionItem, as_int: bool = True) -> None:
    fields = (1, 1, it.seq, it.frame, it.command, 0, it.autocontinue, it.param1, it.param2, it.param3, it.param4)
    if as_int:
        client.send(
            client.mav.mission_item_int_encode(*fields, int(it.x), int(it.y), it.z, mission_type=it.mission_type)
        )
    else:
        x, y = it.x * 1e-7, it.y * 1e-7
        client.send(client.mav.mission_item_encode(*fields, x, y, it.z, mission_type=it.mission_type))


def upload(client: RawClient, items: list[MissionItem], kind: int = MISSION, as_int: bool = True):
    """Upload `items` as a client does, answering every request; the MISSION_ACK."""
    client.send(client.mav.mission_count_encode(1, 1, len(items), mission_type=kind))
    while True:
        m = client.wait_for(is_type("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
        if m.get_type() == "MISSION_ACK":
            return m
        send_item(client, items[m.seq], as_int)


def download(client: RawClient, kind: int = MISSION) -> list:
    client.send(client.mav.mission_request_list_encode(1, 1, kind))
    count = client.wait_for(is_type("MISSION_COUNT")).count
    got = []
    for seq in range(count):
        client.send(client.mav.mission_request_int_encode(1, 1, seq, kind))
        got.append(client.wait_for(is_type("MISSION_ITEM_INT")))
    client.send(client.mav.mission_ack_encode(1, 1, 0, kind))
    return got


def mission_plan() -> list[MissionItem]:
    return [
        item(0, mavlink2.MAV_CMD_NAV_TAKEOFF, z=1.0),
        item(1, mavlink2.MAV_CMD_NAV_WAYPOINT, 0.5, 0.0, 1.0),
        item(2, mavlink2.MAV_CMD_NAV_LAND, 0.5, 0.5),
    ]


def test_upload_download_clear_and_capabilities(vehicle):
    v, client, _ = vehicle
    version = client.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert version.result == ACCEPTED
    caps = client.wait_for(is_type("AUTOPILOT_VERSION")).capabilities
    for bit in ("MISSION_INT", "MISSION_FLOAT", "MISSION_FENCE", "MISSION_RALLY"):
        assert caps & getattr(mavlink2, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert download(client) == []
    assert upload(client, mission_plan()).type == mavlink2.MAV_MISSION_ACCEPTED
    got = download(client)
    assert [(m.seq, m.command, m.x, m.y, m.z) for m in got] == [
        (it.seq, it.command, int(it.x), int(it.y), pytest.approx(it.z)) for it in mission_plan()
    ]
    assert upload(client, fence_plan(), FENCE).type == mavlink2.MAV_MISSION_ACCEPTED
    assert v.commander.geofence and len(download(client, FENCE)) == 5
    present = v._sys_status(v.links[0]).onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_GEOFENCE
    assert present  # a fence set up shows; a fresh vehicle shows none (below)
    client.send(client.mav.mission_clear_all_encode(1, 1, mavlink2.MAV_MISSION_TYPE_ALL))
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_ACCEPTED
    assert download(client) == [] and not v.commander.geofence and not v.commander.mission.items
    status = v._sys_status(v.links[0])
    assert not status.onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_GEOFENCE


def test_a_float_client_is_answered_in_float_and_set_current_is_reported(vehicle):
    v, client, _ = vehicle
    client.send(client.mav.mission_count_encode(1, 1, 3, mission_type=MISSION))
    first = client.wait_for(is_type("MISSION_REQUEST_INT"))
    send_item(client, mission_plan()[first.seq], as_int=False)
    assert client.wait_for(is_type("MISSION_REQUEST", "MISSION_REQUEST_INT")).get_type() == "MISSION_REQUEST"
    for it in mission_plan()[1:]:
        send_item(client, it, as_int=False)
        if it.seq < 2:
            client.wait_for(is_type("MISSION_REQUEST"))
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_ACCEPTED
    stored = v.missions.plans[MISSION]
    assert [abs(a.x - b.x) <= 1 and abs(a.y - b.y) <= 1 for a, b in zip(stored, mission_plan(), strict=True)]
    client.send(client.mav.mission_set_current_encode(1, 1, 2))
    assert client.wait_for(lambda m: m.get_type() == "MISSION_CURRENT" and m.seq == 2).total == 3
    ack = client.command(mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, 9)
    assert ack.result == DENIED


def test_refusals_leave_the_stored_plan_as_it_was(vehicle):
    v, client, _ = vehicle
    assert upload(client, mission_plan()).type == mavlink2.MAV_MISSION_ACCEPTED
    before = list(v.missions.plans[MISSION])
    client.send(client.mav.mission_count_encode(1, 1, 501, mission_type=MISSION))
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_NO_SPACE
    client.send(client.mav.mission_count_encode(1, 1, 2, mission_type=7))
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_INVALID
    local = item(1, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 0.0, 1.0, frame=mavlink2.MAV_FRAME_LOCAL_NED)
    assert upload(client, [mission_plan()[0], local]).type == mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
    three_of_four = [replace(it, seq=k) for k, it in enumerate(fence_plan()[:3] + fence_plan()[4:])]
    assert upload(client, three_of_four, FENCE).type == mavlink2.MAV_MISSION_ERROR
    assert v.missions.plans[MISSION] == before and not v.commander.geofence
    assert v.mission_protocol.transfer is None


def test_out_of_order_items_are_asked_again_and_a_lost_ack_is_answered_again(vehicle):
    v, client, _ = vehicle
    plan = mission_plan()
    client.send(client.mav.mission_count_encode(1, 1, 3, mission_type=MISSION))
    client.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == 0)
    send_item(client, plan[2])  # out of order: ignored
    again = client.wait_for(lambda m: m.get_type() == "MISSION_REQUEST_INT", timeout_s=3 * RETRY_S + 1)
    assert again.seq == 0  # asked again after RETRY_S
    client.send(client.mav.mission_count_encode(1, 1, 3, mission_type=MISSION))  # our count lost? asked again
    assert client.wait_for(is_type("MISSION_REQUEST_INT")).seq == 0
    for it in plan:
        send_item(client, it)
        if it.seq < 2:
            client.wait_for(lambda m, s=it.seq + 1: m.get_type() == "MISSION_REQUEST_INT" and m.seq == s)
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_ACCEPTED
    send_item(client, plan[2])  # the client did not hear the ACK and sends the last item again
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_ACCEPTED
    assert v.mission_protocol.stats["uploads"] == 1


def test_a_client_that_vanishes_mid_upload_times_out_and_a_second_client_is_refused_meanwhile(vehicle):
    v, client, clock = vehicle
    assert upload(client, mission_plan()).type == mavlink2.MAV_MISSION_ACCEPTED
    before = list(v.missions.plans[MISSION])
    client.send(client.mav.mission_count_encode(1, 1, 5, mission_type=MISSION))
    client.wait_for(is_type("MISSION_REQUEST_INT"))
    other = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)  # MAVSDK's id, from the same address
    client.send_raw(other.mission_count_encode(1, 1, 2, mission_type=MISSION).pack(other))
    refused = client.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.target_system == 245)
    assert refused.type == mavlink2.MAV_MISSION_ERROR
    clock.offset += TIMEOUT_S + 1.0  # the first client went away
    text = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "timeout" in m.text)
    assert "mission" in text.text
    assert v.mission_protocol.transfer is None and v.missions.plans[MISSION] == before
    assert v.mission_protocol.stats["timeouts"] == 1
    assert upload(client, mission_plan()[:2]).type == mavlink2.MAV_MISSION_ACCEPTED  # the next upload works


def test_a_lost_download_reply_is_sent_again_and_an_unexpected_request_ends_the_transfer(vehicle):
    _, client, _ = vehicle
    upload(client, mission_plan())
    client.send(client.mav.mission_request_list_encode(1, 1, MISSION))
    assert client.wait_for(is_type("MISSION_COUNT")).count == 3
    for seq in (0, 0, 1):  # item 0 asked twice: the reply was lost
        client.send(client.mav.mission_request_int_encode(1, 1, seq, MISSION))
        assert client.wait_for(is_type("MISSION_ITEM_INT")).seq == seq
    client.send(client.mav.mission_request_int_encode(1, 1, 0, MISSION))  # neither the next nor the last
    assert client.wait_for(is_type("MISSION_ACK")).type == mavlink2.MAV_MISSION_ERROR
    client.send(client.mav.mission_request_int_encode(1, 1, 2, MISSION))  # no transfer: ignored, as PX4 does
    with pytest.raises(AssertionError):
        client.wait_for(is_type("MISSION_ITEM_INT"), timeout_s=0.5)


@pytest.mark.slow
def test_a_protocol_fuzz_leaves_a_hovering_vehicle_flying_and_able_to_fly_a_mission(vehicle):
    v, client, clock = vehicle
    assert client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert client.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, math.nan).result == ACCEPTED
    client.pump(4.0)
    hover = v.view.position_m.copy()
    assert hover[2] > 0.8 and v.commander.mode is Mode.AUTO_LOITER
    rng = np.random.default_rng(7)
    m = client.mav
    values = [0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 1e30, 3.0, 0.5]
    for k in range(3000):
        kind = int(rng.integers(0, 3)) if rng.random() < 0.9 else int(rng.integers(0, 256))
        seq, count = int(rng.integers(0, 8)), int(rng.integers(0, 600))
        f = [float(rng.choice(values)) for _ in range(4)]
        x, y = int(rng.integers(-(2**31), 2**31)), int(rng.integers(-(2**31), 2**31))
        frame = int(rng.choice([0, 2, 3, 5, 6, 1, 10, 255]))
        command = int(rng.choice([16, 21, 22, 19, 17, 93, 177, 178, 5001, 5003, 5004, 5100, 0, 65535]))
        choice = k % 9
        if choice == 0:
            message = m.mission_count_encode(1, 1, count, mission_type=kind)
        elif choice in (1, 2):
            message = m.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, *f, x, y, f[0], mission_type=kind)
        elif choice == 3:
            message = m.mission_item_encode(1, 1, seq, frame, command, 0, 1, *f, f[1], f[2], f[3], mission_type=kind)
        elif choice == 4:
            message = m.mission_request_int_encode(1, 1, seq, kind)
        elif choice == 5:
            message = m.mission_request_list_encode(1, 1, kind)
        elif choice == 6:
            message = m.mission_ack_encode(1, 1, int(rng.integers(0, 20)), kind)
        elif choice == 7:
            message = m.mission_set_current_encode(1, 1, seq)
        else:
            message = m.mission_clear_all_encode(1, 1, kind)
        client.send(message)
        if k % 200 == 0:
            client.drain()
    client.pump(0.5)
    assert v.commander.armed and not v.commander.landed
    assert np.linalg.norm(v.view.position_m - hover) < 0.3 or v.commander.mode is Mode.AUTO_MISSION
    clock.offset += TIMEOUT_S + 1.0
    client.pump(0.3)
    assert v.mission_protocol.transfer is None
    assert v.commander.set_mode(Mode.AUTO_LOITER)[0] in (ACCEPTED,)
    plan = [item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, hover[0] + 0.4, hover[1], 1.0)]
    client.pump(0.2)
    client.inbox.clear()  # the fuzz's answers
    assert upload(client, plan).type == mavlink2.MAV_MISSION_ACCEPTED
    assert client.command(mavlink2.MAV_CMD_MISSION_START, 0, 0).result == ACCEPTED
    client.wait_for(lambda m: m.get_type() == "MISSION_ITEM_REACHED" and m.seq == 0, timeout_s=8.0)
    assert v.commander.mission.finished and v.commander.armed
    assert all(link.stats.dropped == 0 for link in v.links)
