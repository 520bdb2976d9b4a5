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


# -- bad command lines: exit 2, one line naming the argument, no traceback ------------------------------------
@pytest.fixture
def paths(tmp_path: Path) -> dict[str, str]:
    """Files and folders the bad command lines below name, by placeholder: the name with '_' for '.'."""
    import zipfile

    import numpy as np

    noise = np.random.default_rng(0).bytes(4096)
    (tmp_path / "garbage.onnx").write_bytes(noise)
    (tmp_path / "random.yaml").write_bytes(noise)
    (tmp_path / "a_file").write_text("not a directory\n")
    (tmp_path / "empty").mkdir()
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "config.yaml", "checkpoints/state.json"):
        (run / name).write_text("{}\n")
    (tmp_path / "evaluation.json").write_text("{}\n")
    (tmp_path / "not_a_zip.zip").write_text("not a zip\n")
    (tmp_path / "loose").mkdir()
    with zipfile.ZipFile(tmp_path / "loose" / "final.zip", "w") as archive:
        archive.writestr("data", "{}")
    from flightstack.policy_runtime import SHIPPED_POLICY

    found = {p.name.replace(".", "_"): str(p) for p in tmp_path.rglob("*")}
    return {**found, "tmp": str(tmp_path), "shipped_policy": str(SHIPPED_POLICY)}


def run_command(command: str, argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """The command line in process: argparse's refusals exit, the commands' own return the code."""
    main = {"sim-bullet": sim_cli.main, "flightstack": flightstack_cli.main}[command]
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


SITL = ["sitl", "--duration", "0.5"]
CARD = ["card", "{run}", "--policy", "{shipped_policy}", "--out", "{tmp}/card"]
BAD_COMMAND_LINES = [
    # sim-bullet sitl
    ("sim-bullet", [*SITL, "--vehicles", "0"], "--vehicles", "[1, 254]"),
    ("sim-bullet", [*SITL, "--vehicles", "-1"], "--vehicles", "[1, 254]"),
    ("sim-bullet", [*SITL, "--vehicles", "255"], "--vehicles", "[1, 254]"),
    ("sim-bullet", [*SITL, "--vehicles", "two"], "--vehicles", "'two'"),
    ("sim-bullet", [*SITL, "--offboard-port", "70000"], "--offboard-port", "[1, 65535]"),
    ("sim-bullet", [*SITL, "--offboard-port", "0"], "--offboard-port", "[1, 65535]"),
    ("sim-bullet", [*SITL, "--offboard-port", "65535", "--vehicles", "2"], "--offboard-port", "65536 > 65535"),
    ("sim-bullet", [*SITL, "--gcs-port", "-5"], "--gcs-port", "[0, 65535]"),
    ("sim-bullet", [*SITL, "--param", "NOPE=1"], "--param", "unknown SITL parameter"),
    ("sim-bullet", [*SITL, "--param", "MPC_XY_P=abc"], "--param", "must be a finite number"),
    ("sim-bullet", [*SITL, "--param", "MPC_XY_P=50"], "--param", "must be in [0, 2]"),
    ("sim-bullet", [*SITL, "--param", "MPC_XY_P"], "--param", "expected key=value"),
    ("sim-bullet", [*SITL, "--set", "swarm.drones=3"], "--set", "--vehicles sets the swarm's size"),
    ("sim-bullet", [*SITL, "--set", "areas=2"], "--set", "one area"),
    ("sim-bullet", [*SITL, "--scenario", "/bin/ls"], "/bin/ls", "not a text file"),
    ("sim-bullet", [*SITL, "--scenario", "{random_yaml}"], "{random_yaml}", "not a text file"),
    ("sim-bullet", ["sitl", "--duration", "-1"], "--duration", "> 0"),
    ("sim-bullet", ["sitl", "--duration", "0"], "--duration", "> 0"),
    ("sim-bullet", [*SITL, "--lockstep", "--speed", "0"], "--speed", "> 0"),
    ("sim-bullet", [*SITL, "--lockstep", "--speed", "inf"], "--speed", "> 0"),
    ("sim-bullet", [*SITL, "--speed", "2"], "--speed", "only with --lockstep"),
    ("sim-bullet", [*SITL, "--home", "100", "8", "488"], "--home", "[-90, 90]"),
    ("sim-bullet", [*SITL, "--home", "47", "200", "488"], "--home", "[-180, 180]"),
    ("sim-bullet", [*SITL, "--home", "47", "8", "nan"], "--home", "finite"),
    ("sim-bullet", [*SITL, "--seed", "-1"], "--seed", "[0, 4294967295]"),
    ("sim-bullet", [*SITL, "--host", "nowhere.invalid"], "--host", "nowhere.invalid"),
    ("sim-bullet", [*SITL, "--out", "{a_file}"], "--out", "not a directory"),
    ("sim-bullet", [*SITL, "--px4-sim", "--px4-port", "70000"], "--px4-port", "[0, 65535]"),
    ("sim-bullet", [*SITL, "--px4-sim", "--px4-port", "65535", "--vehicles", "3"], "--px4-port", "> 65535"),
    ("sim-bullet", [*SITL, "--px4-sim", "--param", "MPC_XY_P=1"], "--param", "not with --px4-sim"),
    ("sim-bullet", [*SITL, "--px4-sim", "--out", "{tmp}"], "--out", "not with --px4-sim"),
    ("sim-bullet", [*SITL, "--px4-sim", "--lockstep"], "--lockstep", "not with --px4-sim"),
    # sim-bullet eval
    ("sim-bullet", ["eval", "--episodes", "0"], "--episodes", ">= 1"),
    ("sim-bullet", ["eval", "--episodes", "-1"], "--episodes", ">= 1"),
    ("sim-bullet", ["eval", "--seed", "-5"], "--seed", "[0, 4294967295]"),
    ("sim-bullet", ["eval", "--policy", "ppo-latest"], "--policy", "'baseline', 'chain'"),
    ("sim-bullet", ["eval", "--policy", "{garbage_onnx}"], "--policy", "not a loadable ONNX model"),
    ("sim-bullet", ["eval", "--policy", "{empty}"], "--policy", "a directory"),
    ("sim-bullet", ["eval", "--set", "swarm.drones"], "--set", "expected key=value"),
    ("sim-bullet", ["eval", "--set", "=3"], "--set", "empty key"),
    ("sim-bullet", ["eval", "--set", "swarm..drones=3"], "--set", "empty part"),
    ("sim-bullet", ["eval", "--out", "{a_file}"], "--out", "not a directory"),
    ("sim-bullet", ["eval", "--out", "{a_file}/eval"], "--out", "is a file"),
    # sim-bullet fly, bench, render, scenarios
    ("sim-bullet", ["fly", "--duration", "0"], "--duration", "> 0"),
    ("sim-bullet", ["fly", "--duration", "-1"], "--duration", "> 0"),
    ("sim-bullet", ["fly", "--seed", "-1"], "--seed", "[0, 4294967295]"),
    ("sim-bullet", ["fly", "--scenario", "{random_yaml}"], "{random_yaml}", "not a text file"),
    ("sim-bullet", ["bench", "--out", "{tmp}/missing/bench.json"], "--out", "no such directory"),
    ("sim-bullet", ["bench", "--out", "{tmp}"], "--out", "is a directory"),
    ("sim-bullet", ["render", "{tmp}/missing"], "run", "no such directory"),
    ("sim-bullet", ["render", "{empty}"], "run", "no flight.npz"),
    ("sim-bullet", ["render", "{empty}", "--area", "-1"], "--area", ">= 0"),
    ("sim-bullet", ["scenarios", "--all"], "--all", "unrecognized arguments"),
    # sim-bullet train, export, card
    ("sim-bullet", ["train"], "--config", "required unless --resume"),
    ("sim-bullet", ["train", "--config", "{tmp}/missing.yaml"], "--config", "no such file"),
    ("sim-bullet", ["train", "--config", "{random_yaml}"], "{random_yaml}", "not a text file"),
    ("sim-bullet", ["train", "--resume", "{tmp}/missing"], "--resume", "no such directory"),
    ("sim-bullet", ["train", "--resume", "{empty}"], "--resume", "no config.yaml"),
    ("sim-bullet", ["train", "--resume", "{run}", "--out", "{tmp}/other"], "--out", "not with --resume"),
    ("sim-bullet", ["export", "{tmp}/missing.zip", "--out", "{tmp}/p.onnx"], "model", "no such file"),
    ("sim-bullet", ["export", "{not_a_zip_zip}", "--out", "{tmp}/p.onnx"], "model", "not a Stable-Baselines3"),
    ("sim-bullet", ["export", "{final_zip}", "--out", "{tmp}/p.onnx"], "model", "not in a training run"),
    ("sim-bullet", ["export", "{final_zip}", "--out", "{tmp}"], "--out", "is a directory"),
    ("sim-bullet", ["card", "{tmp}/missing", "--policy", "{shipped_policy}", "--out", "{tmp}/c"], "run", "no such"),
    ("sim-bullet", ["card", "{empty}", "--policy", "{shipped_policy}", "--out", "{tmp}/c"], "run", "config.json"),
    ("sim-bullet", ["card", "{run}", "--policy", "{garbage_onnx}", "--out", "{tmp}/c"], "--policy", "refused"),
    ("sim-bullet", ["card", "{run}", "--policy", "baseline", "--out", "{tmp}/c"], "--policy", "no such file"),
    ("sim-bullet", ["card", "{run}", "--policy", "{shipped_policy}", "--out", "{a_file}"], "--out", "not a dir"),
    ("sim-bullet", [*CARD, "--episodes", "0"], "--episodes", ">= 1"),
    ("sim-bullet", [*CARD, "--workers", "0"], "--workers", ">= 1"),
    ("sim-bullet", [*CARD, "--teacher", "ppo"], "--teacher", "invalid choice"),
    ("sim-bullet", [*CARD, "--from-evaluation", "{tmp}/missing.json"], "--from-evaluation", "no such file"),
    ("sim-bullet", [*CARD, "--from-evaluation", "{evaluation_json}"], "{evaluation_json}: policy", "key is missing"),
    # flightstack fly
    ("flightstack", ["fly", "--policy", "{garbage_onnx}"], "--policy", "not a loadable ONNX model"),
    ("flightstack", ["fly", "--policy", "ppo-latest"], "--policy", "'baseline', 'chain'"),
    ("flightstack", ["fly", "--backend", "px4"], "--backend", "invalid choice"),
    ("flightstack", ["fly", "--drones", "0"], "--drones", ">= 1"),
    ("flightstack", ["fly", "--seed", "-1"], "--seed", "[0, 4294967295]"),
    ("flightstack", ["fly", "--duration-s", "0"], "--duration-s", "> 0"),
    ("flightstack", ["fly", "--set", "episode_s"], "--set", "expected key=value"),
    ("flightstack", ["fly", "--out", "{a_file}"], "--out", "not a directory"),
    ("flightstack", ["fly", "--lockstep", "--realtime"], "--realtime", "not allowed with argument --lockstep"),
    # flightstack demo, onboard, bench, hostcheck, profile
    ("flightstack", ["demo", "--policy", "{garbage_onnx}"], "--policy", "not a loadable ONNX model"),
    ("flightstack", ["demo", "--policy", "ppo-latest"], "--policy", "'baseline', 'chain'"),
    ("flightstack", ["demo", "--limit-s", "0"], "--limit-s", "> 0"),
    ("flightstack", ["demo", "--seed", "-1"], "--seed", "[0, 4294967295]"),
    ("flightstack", ["demo", "--set", "=1"], "--set", "empty key"),
    ("flightstack", ["demo", "--out", "{a_file}"], "--out", "not a directory"),
    ("flightstack", ["demo", "--realtime-priority", "99"], "--realtime-priority", "99"),
    ("flightstack", ["onboard", "--config", "{tmp}/missing.json"], "--config", "no such file"),
    ("flightstack", ["onboard"], "--config", "required"),
    ("flightstack", ["bench", "--duration", "0"], "--duration", "> 0"),
    ("flightstack", ["bench", "--out", "{tmp}/missing/bench.json"], "--out", "no such directory"),
    ("flightstack", ["bench", "--realtime-priority", "0"], "--realtime-priority", "0"),
    ("flightstack", ["bench", "--plot", "{tmp}/missing/plot.png"], "--plot", "no such directory"),
    ("flightstack", ["hostcheck", "--seconds", "0"], "--seconds", "> 0"),
    ("flightstack", ["hostcheck", "--seconds", "nan"], "--seconds", "finite"),
    ("flightstack", ["profile", "{random_yaml}"], "{random_yaml}", "not a text file"),
]


@pytest.mark.parametrize(
    ("command", "argv", "argument", "reason"), BAD_COMMAND_LINES, ids=[" ".join(c[1]) for c in BAD_COMMAND_LINES]
)
def test_a_bad_command_line_exits_2_with_one_line_naming_the_argument(
    paths: dict[str, str],
    capsys: pytest.CaptureFixture[str],
    command: str,
    argv: list[str],
    argument: str,
    reason: str,
) -> None:
    argv = [word.format(**paths) for word in argv]
    argument, reason = argument.format(**paths), reason.format(**paths)
    code, err = run_command(command, argv, capsys)
    assert code == 2, err
    assert "Traceback" not in err
    assert err.count("\n") == 1 and err.startswith(f"{command}"), err
    assert argument in err and reason in err, err


@pytest.mark.parametrize(
    ("module", "argv", "argument"),
    [
        ("sim_bullet.cli", ["sitl", "--vehicles", "0"], "--vehicles"),
        ("sim_bullet.cli", ["sitl", "--scenario", "/bin/ls", "--duration", "1"], "/bin/ls"),
        ("sim_bullet.cli", ["eval", "--episodes", "0"], "--episodes"),
        ("flightstack.cli", ["fly", "--policy", "{garbage_onnx}"], "--policy"),
    ],
)
def test_the_installed_command_lines_refuse_in_one_line(
    paths: dict[str, str], module: str, argv: list[str], argument: str
) -> None:
    """The same refusals from a fresh interpreter, where nothing of the test process is imported yet."""
    import subprocess
    import sys

    argv = [word.format(**paths) for word in argv]
    done = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stdout == "" and "Traceback" not in done.stderr
    assert len(done.stderr.splitlines()) == 1 and argument in done.stderr, done.stderr


def test_set_pairs_are_read_as_yaml_values_under_dotted_keys() -> None:
    from flightstack.config import parse_overrides

    pairs = ["swarm.drones=8", "sensors.noise=false", "arena.size_m=[3, 2.5]", "name=a=b", " episode_s =4", "x="]
    assert parse_overrides(pairs) == {
        "swarm.drones": 8,
        "sensors.noise": False,
        "arena.size_m": [3, 2.5],
        "name": "a=b",
        "episode_s": 4,
        "x": None,
    }
    assert parse_overrides(["seed=1", "seed=2"]) == {"seed": 2}  # the later pair wins


@pytest.mark.parametrize(
    ("pair", "reason"),
    [("swarm.drones", "expected key=value"), ("=3", "empty key"), (".drones=3", "empty part"), ("a=[1,", "YAML")],
)
def test_a_bad_pair_names_the_argument_and_the_pair(pair: str, reason: str) -> None:
    from flightstack.config import ConfigError, parse_overrides

    with pytest.raises(ConfigError, match=reason) as caught:
        parse_overrides([pair], "--param")
    assert caught.value.source == "--param" and caught.value.key in (pair, pair.partition("=")[0])


def test_the_argument_types_accept_their_whole_range() -> None:
    from flightstack import arguments

    assert arguments.vehicles("1") == 1 and arguments.vehicles("254") == 254
    assert arguments.port("65535") == 65535 and arguments.port_or_zero("0") == 0
    assert arguments.seed("0") == 0 and arguments.seed(str(2**32 - 1)) == 2**32 - 1
    assert arguments.positive_seconds("1e-9") == 1e-9
    assert arguments.number(-90, 90)("-90") == -90.0
    assert arguments.policy("baseline") == "baseline" and arguments.policy("chain") == "chain"


def test_an_onboard_config_naming_a_policy_it_cannot_fly_exits_2_before_connecting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A valid onboard config (the demo's plan writes one) whose policy file is garbage: one line naming the
    config's policy key and the file, exit 2, and no summary written, because nothing was flown."""
    from flightstack.ground.demo import DemoOptions, make_plan

    plan = make_plan(DemoOptions(out=tmp_path / "plan", short=True))
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"\x00not a model\xff" * 8)
    config = json.loads(plan.config_paths[0].read_text())
    config["policy"] = str(garbage)
    plan.config_paths[0].write_text(json.dumps(config))
    assert flightstack_cli.main(["onboard", "--config", str(plan.config_paths[0])]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "policy" in err and "garbage.onnx" in err and "Traceback" not in err
    assert not Path(config["summary_path"]).exists()
