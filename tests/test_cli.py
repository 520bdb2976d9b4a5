"""Both command lines, headless: listings, configuration errors (exit 2, file and key on stderr), profile
JSON and every subcommand's help. Flying is in test_fly.py, benchmarking in test_bench.py."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from flightstack import cli as flightstack_cli
from flightstack.scenario import load_scenario, shipped_scenarios
from sim_bullet import cli as sim_cli


def test_scenarios_lists_every_shipped_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert sim_cli.main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [line.split()[0] for line in lines]
    assert {"formation", "obstacles", "narrow_alley"} <= set(names)
    assert names == shipped_scenarios()
    alley = lines[names.index("narrow_alley")]
    scenario = load_scenario("narrow_alley")
    assert f"{scenario.swarm.drones} drones" in alley and "10 x 5 m" in alley


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"swarm.drones": 0}, "swarm.drones"),
        ({"arena.size_mm": [3.0, 2.0]}, "arena.size_mm"),
        ({"physics.policy_rate_hz": 50}, "physics.policy_rate_hz"),
        ({"mission.waypoints_m": [[0.0, 0.0]]}, "mission.waypoints_m[0]"),
    ],
)
def test_a_malformed_scenario_file_exits_2_naming_the_file_and_key(
    write_scenario: Callable[..., str],
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    change: dict,
    key: str,
) -> None:
    path = write_scenario(**change, file_name="broken.yaml")
    code = sim_cli.main(["fly", "--scenario", path, "--out", str(tmp_path / "run"), "--no-gif"])
    err = capsys.readouterr().err
    assert code == 2
    assert path in err and key in err
    assert err.startswith("sim-bullet: configuration error:")
    assert "Traceback" not in err
    assert not (tmp_path / "run" / "flight.npz").exists()


def test_a_scenario_file_that_is_not_yaml_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "garbled.yaml"
    path.write_text("name: x\narena: [1, 2\n")
    assert sim_cli.main(["fly", "--scenario", str(path), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "not valid YAML" in err


def test_a_missing_scenario_file_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.yaml"
    assert sim_cli.main(["fly", "--scenario", str(missing), "--out", str(tmp_path / "run")]) == 2
    assert str(missing) in capsys.readouterr().err


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("swarm.dornes=3", "swarm.dornes"),
        ("arena.size_m=[3.0]", "arena.size_m"),
        ("sensors.noise=maybe", "sensors.noise"),
        ("arena.size_m.x=3", "arena.size_m.x"),
    ],
)
def test_a_bad_set_override_exits_2_naming_the_key(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, override: str, key: str
) -> None:
    code = sim_cli.main(["fly", "--scenario", "narrow_alley", "--set", override, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2
    assert key in err and "narrow_alley.yaml" in err


def test_a_set_override_without_equals_sign_exits_2_naming_it(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code = sim_cli.main(["fly", "--set", "swarm.drones", "--out", str(tmp_path / "run")])
    assert code == 2
    err = capsys.readouterr().err
    assert "--set: swarm.drones: expected key=value" in err
    assert not (tmp_path / "run").exists()


def test_a_set_override_whose_value_is_not_yaml_exits_2_naming_the_key(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """`--set swarm.drones=[1,` is a typo on the command line: a message naming the override, not a traceback."""
    code = sim_cli.main(["fly", "--set", "swarm.drones=[1,", "--out", str(tmp_path / "run")])
    assert code == 2
    assert "swarm.drones" in capsys.readouterr().err


def test_profile_json_has_the_derived_values_and_every_parameter(capsys: pytest.CaptureFixture[str]) -> None:
    assert flightstack_cli.main(["profile", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["name"] == "cf21"
    assert Path(shown["source"]).name == "cf21.yaml"
    derived = shown["derived"]
    assert derived["hover_rpm"] == pytest.approx(14_476, abs=1.0)
    assert derived["weight_n"] == pytest.approx(0.027 * 9.81)
    assert derived["max_rpm"] > derived["hover_rpm"]
    assert shown["parameters"]["airframe"]["mass_kg"] == 0.027
    assert shown["parameters"]["sensors"]["rays"]["count"] == 12


def test_profile_by_path_and_in_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert flightstack_cli.main(["profile", "--json"]) == 0
    source = json.loads(capsys.readouterr().out)["source"]
    assert flightstack_cli.main(["profile", source]) == 0
    text = capsys.readouterr().out
    assert text.startswith("cf21: ")
    assert "27.0 g" in text and "14,476 rpm" in text


@pytest.mark.parametrize("name", ["/missing.yaml", "no_such_profile"])
def test_profile_that_cannot_be_found_exits_2(capsys: pytest.CaptureFixture[str], name: str) -> None:
    assert flightstack_cli.main(["profile", name]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flightstack: configuration error:") and name in err


def test_a_malformed_profile_exits_2_naming_the_key(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    import yaml

    assert flightstack_cli.main(["profile", "--json"]) == 0
    source = Path(json.loads(capsys.readouterr().out)["source"])
    data = yaml.safe_load(source.read_text())
    data["airframe"]["mass"]["value"] = -1.0
    broken = tmp_path / "broken.yaml"
    broken.write_text(yaml.safe_dump(data))
    assert flightstack_cli.main(["profile", str(broken)]) == 2
    err = capsys.readouterr().err
    assert str(broken) in err and "airframe.mass" in err


@pytest.mark.parametrize(
    ("main", "argv"),
    [
        (sim_cli.main, ["--help"]),
        (sim_cli.main, ["fly", "--help"]),
        (sim_cli.main, ["bench", "--help"]),
        (sim_cli.main, ["render", "--help"]),
        (sim_cli.main, ["scenarios", "--help"]),
        (flightstack_cli.main, ["--help"]),
        (flightstack_cli.main, ["profile", "--help"]),
    ],
)
def test_help_of_every_command(capsys: pytest.CaptureFixture[str], main, argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:")
    assert (argv[0] if argv[0] != "--help" else "") in out


def test_flightstack_version(capsys: pytest.CaptureFixture[str]) -> None:
    from flightstack import __version__

    with pytest.raises(SystemExit) as exit_info:
        flightstack_cli.main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"flightstack {__version__}"


def test_no_subcommand_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    for main, prog in ((sim_cli.main, "sim-bullet"), (flightstack_cli.main, "flightstack")):
        with pytest.raises(SystemExit) as exit_info:
            main([])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err == f"{prog}: error: the following arguments are required: command (see {prog} --help)\n"
