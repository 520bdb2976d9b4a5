"""The fleet file: the documented example loads as documented, and every malformed file is refused with an
error naming the file and the key."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import yaml

from flightstack.config import ConfigError
from flightstack.ground.fleet import load_fleet, parse_link

EXAMPLE = Path(__file__).resolve().parents[3] / "docs" / "fleet-example.yaml"


def test_the_documented_example_loads_as_documented():
    fleet = load_fleet(EXAMPLE)
    assert fleet.swarm == "lab" and fleet.credentials is None
    assert [v.id for v in fleet.vehicles] == [0, 1, 2, 3, 4, 5] and len(fleet.enabled) == 6
    assert fleet.vehicles[4].type.name == "spare"
    spare, base = fleet.types["spare"], fleet.types["all"]
    assert spare.battery.min_cell_v == 3.9 and spare.battery.min_remaining == base.battery.min_remaining
    assert spare.policy == base.policy and Path(base.policy).is_file()  # inherited, resolved from the file
    assert base.px4_params == {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4.0}
    remote = fleet.vehicles[5]
    assert remote.onboard == "remote" and remote.link.scheme == "serial" and remote.link.port == 57600
    assert remote.onboard_link is not None and remote.onboard_link.port == 921600  # the companion's own UART
    assert remote.zenoh.listen == ("tcp/0.0.0.0:7447",)
    assert fleet.ground_station.address == "tcp/10.0.0.1:7446" and fleet.takeoff.stage_size == 2
    assert fleet.waypoints_m == fleet.scenario.mission.waypoints_m  # the scenario's, by default
    fence = fleet.geofence
    assert fence.polygon_m[0] == (-4.9, -2.4) and fence.max_altitude_m == 2.5 and fence.gf_action == 5
    assert fleet.on_vehicle_failure == "exclude" and fleet.min_vehicles == 4
    assert len(fleet.sha256) == 64


def test_the_hash_follows_the_bytes(tmp_path):
    copy_path = tmp_path / "fleet.yaml"
    text = EXAMPLE.read_text().replace("../policies", str(EXAMPLE.parent.parent / "policies"))
    copy_path.write_text(text)
    first = load_fleet(copy_path).sha256
    copy_path.write_text(text + "\n# a comment\n")
    assert load_fleet(copy_path).sha256 != first


def test_links():
    assert parse_link("udp://:14540", "f", "k").mavsdk_url == "udpin://0.0.0.0:14540"  # MAVSDK's older spelling
    assert parse_link("udpout://10.0.0.7:14550", "f", "k").host == "10.0.0.7"
    assert parse_link("tcp://192.168.1.2:5760", "f", "k").port == 5760
    for bad, why in [
        ("udpin://0.0.0.0:70000", "port"),
        ("tcp://:5760", "address"),
        ("serial:///dev/ttyUSB0:12345", "baud"),
        ("http://x:1", "must be"),
        (14540, "string"),
    ]:
        with pytest.raises(ConfigError, match=why):
            parse_link(bad, "f", "k")


def _example() -> dict:
    data = yaml.safe_load(EXAMPLE.read_text())
    data["types"]["all"]["policy"] = "baseline"  # the copy does not sit beside the policies folder
    return data


def _vehicle(k: int, **fields):
    def edit(d):
        d["vehicles"][k].update(fields)

    return edit


def _set(*keys, value):
    def edit(d):
        node = d
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value

    return edit


def _drop(*keys):
    def edit(d):
        node = d
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]

    return edit


MALFORMED = [
    (_set("fleet", value=2), "fleet", "version"),
    (_set("swarm", value="Lab Swarm"), "swarm", "Zenoh key"),
    (_set("colour", value="red"), "colour", "unknown key"),
    (_drop("origin"), "origin", "required"),
    (_set("origin", "latitude_deg", value=123.0), "origin.latitude_deg", "<= 90"),
    (_set("mission", "scenario", value="no-such-scenario"), "mission.scenario", "does not load"),
    (_set("mission", "waypoints_m", value=[[9.0, 0.0, 1.0]]), "mission.waypoints_m[0]", "outside the geofence"),
    (_set("mission", "waypoints_m", value=[[0.0, 0.0, 3.0]]), "mission.waypoints_m[0]", "above the geofence"),
    (_set("mission", "geofence", "action", value="explode"), "mission.geofence.action", "must be one of"),
    (_set("mission", "geofence", "polygon_m", value=[[0, 0], [1, 1]]), "mission.geofence.polygon_m", "at least 3"),
    (_drop("types", "all"), "types.all", "required"),
    (_set("types", "all", "profile", value="cf99"), "types.all.profile", "does not load"),
    (_set("types", "all", "policy", value="missing.onnx"), "types.all.policy", "not a file"),
    (_set("types", "all", "px4_params", value={"bad-name": 1}), "types.all.px4_params.bad-name", "PX4 parameter"),
    (
        _set("types", "all", "px4_params", value={"COM_OF_LOSS_T": "one"}),
        "types.all.px4_params.COM_OF_LOSS_T",
        "number",
    ),
    (_set("types", "all", "battery", "min_cell_v", value=5.0), "types.all.battery.min_cell_v", "<= 4.5"),
    (_vehicle(2, type="heavy"), "vehicles[2].type", "unknown vehicle type"),
    (_vehicle(3, sysid=1), "vehicles[3].sysid", "vehicles[0]"),
    (_vehicle(3, id=0), "vehicles[3].id", "vehicles[0]"),
    (_vehicle(1, link="udpin://0.0.0.0:14550"), "vehicles[1].link", "vehicles[0]"),
    (_vehicle(1, link="udp://0.0.0.0:14550"), "vehicles[1].link", "vehicles[0]"),  # the same port, spelt udp://
    (_vehicle(1, onboard_link="udpin://0.0.0.0:14551"), "vehicles[1].onboard_link", "must differ from link"),
    (_vehicle(1, onboard_link="radio://0/80"), "vehicles[1].onboard_link", "must be"),
    (_vehicle(1, zenoh={}), "vehicles[1].zenoh", "every vehicle names its mesh endpoints"),
    (_drop("ground_station"), "ground_station", "runs its onboard process remotely"),
    (_drop("ground_station", "address"), "ground_station.address", "give both"),
    (_set("ground_station", "address", value="10.0.0.1"), "ground_station.address", "Zenoh endpoint"),
    (_set("takeoff", "stage_size", value=0), "takeoff.stage_size", ">= 1"),
    (_set("ground_station", "router", value=True), "vehicles[0].zenoh", "through the router"),
    (
        lambda d: (
            _set("ground_station", "router", value=True)(d),
            _set("ground_station_lost", "action", value="finish")(d),
        ),
        "ground_station_lost.action",
        "loses the mesh",
    ),
    (_vehicle(0, link="bluetooth://cf"), "vehicles[0].link", "must be"),
    (_vehicle(0, start_m=[20.0, 0.0, 0.0]), "vehicles[0].start_m", "outside the geofence"),
    (_vehicle(1, start_m=[-4.2, -0.8, 0.0]), "vehicles[1].start_m", "spawn separation"),
    (_vehicle(0, start_m=[0.0, 0.0]), "vehicles[0].start_m", "list of 3"),
    (_vehicle(0, onboard="cloud"), "vehicles[0].onboard", "must be one of"),
    (_vehicle(0, zenoh={"listen": ["7447"]}), "vehicles[0].zenoh.listen[0]", "Zenoh endpoint"),
    (_vehicle(0, armed=True), "vehicles[0].armed", "unknown key"),
    (_set("min_vehicles", value=7), "min_vehicles", "only 6"),
    (_set("on_vehicle_failure", value="pray"), "on_vehicle_failure", "must be one of"),
    (_set("ground_station_lost", "action", value="panic"), "ground_station_lost.action", "must be one of"),
    (_set("credentials", value="no-such-keys"), "credentials", "keys init"),
]


@pytest.mark.parametrize(("edit", "key", "why"), MALFORMED, ids=[key for _, key, _ in MALFORMED])
def test_a_malformed_fleet_file_names_the_file_and_the_key(tmp_path, edit, key, why):
    data = copy.deepcopy(_example())
    edit(data)
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as raised:
        load_fleet(path)
    assert raised.value.source == str(path)
    assert raised.value.key == key, raised.value
    assert why in raised.value.reason, raised.value


def test_not_yaml_or_not_a_mapping(tmp_path):
    path = tmp_path / "fleet.yaml"
    path.write_text("fleet: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_fleet(path)
    path.write_text("- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_fleet(path)


def test_the_command_line_shows_the_resolved_fleet_and_refuses_a_bad_file(tmp_path, capsys):
    from flightstack.cli import main

    assert main(["fleet", "validate", str(EXAMPLE), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [v["link"] for v in shown["vehicles"]][:2] == ["udpin://0.0.0.0:14550", "udpin://0.0.0.0:14551"]
    assert shown["vehicles"][5]["onboard_link"] == "serial:///dev/ttyAMA0:921600"
    assert shown["sha256"] == load_fleet(EXAMPLE).sha256
    data = _example()
    data["vehicles"][3]["sysid"] = 1
    bad = tmp_path / "fleet.yaml"
    bad.write_text(yaml.safe_dump(data))
    assert main(["fleet", "validate", str(bad)]) == 2
    assert "vehicles[3].sysid" in capsys.readouterr().err


def test_a_minimal_file_takes_the_documented_defaults(tmp_path):
    minimal = {
        "fleet": 1,
        "swarm": "lab",
        "origin": {"latitude_deg": 47.0, "longitude_deg": 8.0, "altitude_m": 400.0},
        "mission": {"scenario": "demo"},
        "types": {"all": {}},
        "vehicles": [{"id": 0, "link": "udp://:14540", "sysid": 1, "start_m": [-4.0, 0.0, 0.0]}],
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(minimal))
    fleet = load_fleet(path)
    arena = fleet.scenario.arena
    assert fleet.geofence.max_altitude_m == arena.height_m and fleet.geofence.action == "land"
    assert fleet.geofence.polygon_m[2] == (arena.size_m[0] / 2 - 0.1, arena.size_m[1] / 2 - 0.1)
    assert fleet.types["all"].policy == "baseline" and fleet.types["all"].profile == "cf21"
    assert fleet.preflight.timeout_s == 5.0 and fleet.on_vehicle_failure == "exclude" and fleet.min_vehicles == 1
    assert fleet.ground_station_lost.action == "land" and fleet.vehicles[0].onboard == "local"
