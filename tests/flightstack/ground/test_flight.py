"""`flightstack fleet fly`'s decisions that need no vehicle: the onboard configs it gives each drone, the
loopback mesh of an all-local fleet, and who is kept from the launch by its clock or by the mesh."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from flightstack.control import Progress
from flightstack.ground.fleet import load_fleet, parse_fleet
from flightstack.ground.flight import FleetFlight, FlyOptions, Member, mesh_endpoints, onboard_configs

EXAMPLE = Path(__file__).resolve().parents[3] / "docs" / "fleet-example.yaml"


def _standby(drone: int, peers, bound_ms: float = 0.5) -> Progress:
    return Progress(drone_id=drone, phase="standby", t_s=1.0, airborne=False, leader=0, waypoints_reached=0,
                    waypoints_total=4, mission_finished=False, safety="nominal", clock_bound_ms=bound_ms,
                    peers=tuple(sorted(peers)))  # fmt: skip


def test_every_enabled_vehicle_gets_its_config_as_drone_k_of_the_swarm(tmp_path):
    fleet = load_fleet(EXAMPLE)
    configs = onboard_configs(fleet, control="tcp/10.0.0.1:7446", mesh=mesh_endpoints(fleet), log_dir=tmp_path)
    assert [c.loop.drone_id for c in configs] == [0, 1, 2, 3, 4, 5]
    assert {c.loop.swarm_size for c in configs} == {6}
    remote = configs[5]
    assert remote.address == "serial:///dev/ttyAMA0:921600"  # the companion's own link, not the ground's
    assert remote.listen == ("tcp/0.0.0.0:7447",) and remote.control == "tcp/10.0.0.1:7446"
    assert all(c.await_launch and c.ground_lost_action == "land" and c.ground_lost_timeout_s == 5.0 for c in configs)
    assert configs[0].header["vehicle_id"] == 0 and configs[0].header["fleet_sha256"] == fleet.sha256
    assert configs[4].log_path == str(tmp_path / "drone_4.jsonl")


def test_an_all_local_fleet_meshes_on_loopback_ports_chosen_now():
    data = yaml.safe_load(EXAMPLE.read_text())
    for vehicle in data["vehicles"]:
        vehicle.pop("zenoh", None)
        vehicle["onboard"] = "local"
    del data["ground_station"]
    data["types"]["all"]["policy"] = "baseline"
    mesh = mesh_endpoints(parse_fleet(data, EXAMPLE))
    listens = [listen[0] for listen, _ in mesh]
    assert all(e.startswith("tcp/127.0.0.1:") for e in listens) and len(set(listens)) == 6
    assert [connect for _, connect in mesh] == [tuple(listens[:k]) for k in range(6)]


def _flight(tmp_path, members=(0, 1, 2, 3)) -> FleetFlight:
    fleet = load_fleet(EXAMPLE)
    flight = FleetFlight(fleet, FlyOptions(out=tmp_path))
    flight.members = {k: Member(k, fleet.enabled[k]) for k in members}
    return flight


def test_a_drone_is_launched_only_in_standby_with_its_clock_known_and_hearing_every_other_member(tmp_path):
    flight = _flight(tmp_path)
    progress = {0: _standby(0, {1, 2, 3}), 1: _standby(1, {0, 2, 3}, bound_ms=25.0), 2: _standby(2, {0, 1}),
                3: dataclasses.replace(_standby(3, {0, 1, 2}), phase="connecting")}  # fmt: skip
    checks = flight._standby_checks(progress)
    assert checks[0] == ""
    assert "25.00 ms" in checks[1] and "<= 20 ms" in checks[1]  # the file's clock_offset_max_ms
    assert checks[2] == "does not hear drones [3] on the mesh"
    assert checks[3] == "not in standby (connecting)"


def test_an_incomplete_mesh_excludes_the_drone_nobody_hears_not_everyone_who_misses_it(tmp_path):
    flight = _flight(tmp_path)
    progress = {0: _standby(0, {1, 2}), 1: _standby(1, {0, 2}), 2: _standby(2, {0, 1}), 3: _standby(3, {0, 1, 2})}
    assert flight._mesh_culprits(progress) == {3: "heard by 0 of the 3 other drones on the mesh"}
    complete = {k: _standby(k, {0, 1, 2, 3} - {k}) for k in range(4)}
    assert flight._mesh_culprits(complete) == {}


def test_with_a_router_every_drone_is_a_client_of_the_ground_station_and_names_no_mesh_endpoint(tmp_path):
    data = yaml.safe_load(EXAMPLE.read_text())
    for vehicle in data["vehicles"]:
        vehicle.pop("zenoh", None)
    data["ground_station"]["router"] = True
    fleet = parse_fleet(data, EXAMPLE)
    configs = onboard_configs(fleet, control="tcp/10.0.0.1:7446", mesh=mesh_endpoints(fleet), log_dir=tmp_path)
    assert {(c.zenoh_mode, c.listen, c.connect) for c in configs} == {("client", (), ("tcp/10.0.0.1:7446",))}
