"""The simulator backend registry (flightstack.ground.backends): the installed sim_bullet backend is found by
its entry point and flies; with nothing registered, `flightstack fly` and `flightstack demo` stop with one
line naming the extra to install; a broken registration is named, not crashed on."""

from __future__ import annotations

import asyncio
import inspect
import sys
from pathlib import Path

import pytest

from flightstack import cli
from flightstack.ground import backends
from flightstack.ground.backends import (
    INSTALL_HINT,
    Backend,
    BackendError,
    installed_backends,
    load_backend,
)
from flightstack.ground.demo import DemoOptions, run_demo

EMPTY_GROUP = "flightstack.backends-none-registered"


def test_the_installed_backend_is_found_by_its_entry_point():
    found = installed_backends()
    assert found["bullet"].value == "sim_bullet.backend:BACKEND"
    backend = load_backend()
    assert isinstance(backend, Backend) and backend.name == "bullet"
    assert load_backend("bullet") is backend
    assert inspect.iscoroutinefunction(backend.fly)


def test_the_sitl_command_line_is_one_the_simulator_accepts(tmp_path):
    from sim_bullet.cli import build_parser

    argv = load_backend().sitl_command(
        vehicles=3, scenario_path=tmp_path / "scenario.yaml", seed=7, offboard_port=15000, out_dir=tmp_path / "sitl"
    )
    assert argv[:3] == [sys.executable, "-m", "sim_bullet.cli"]
    args = build_parser().parse_args(argv[3:])
    assert (args.command, args.vehicles, args.seed, args.offboard_port) == ("sitl", 3, 7, 15000)
    assert Path(args.scenario) == tmp_path / "scenario.yaml" and Path(args.out) == tmp_path / "sitl"
    assert args.gcs_port == 0


@pytest.mark.slow
def test_the_backend_flies_an_episode(tmp_path):
    report = asyncio.run(
        load_backend().fly("waypoints", seed=3, overrides={"swarm.drones": 2, "episode_s": 1.0}, out_dir=tmp_path)
    )
    assert report["drones"] == 2 and report["mode"] == "lockstep" and report["metrics"]["episode_s"] == 1.0
    assert (tmp_path / "drone_1.jsonl").is_file()


def test_no_backend_installed_names_the_extra_to_install():
    assert installed_backends(EMPTY_GROUP) == {}
    with pytest.raises(BackendError) as caught:
        load_backend(group=EMPTY_GROUP)
    message = str(caught.value)
    assert "no simulator backend is installed" in message and INSTALL_HINT in message and EMPTY_GROUP in message


def test_an_unknown_backend_name_lists_the_installed_ones():
    with pytest.raises(BackendError, match=r"no simulator backend 'gazebo' is installed \(installed: \['bullet'\]\)"):
        load_backend("gazebo")


@pytest.fixture
def registered(tmp_path, monkeypatch):
    """A real distribution on sys.path registering two broken backends under a group of the test's own."""
    group = "flightstack.backends-test"
    dist = tmp_path / "broken_backends-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-backends\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[{group}]\nmissing = no_such_module_for_flightstack_tests:BACKEND\nwrong = json:dumps\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    return group


def test_a_backend_that_cannot_be_imported_is_named_with_the_install(registered):
    assert set(installed_backends(registered)) == {"missing", "wrong"}
    with pytest.raises(BackendError) as caught:
        load_backend("missing", group=registered)
    message = str(caught.value)
    assert "'missing' (no_such_module_for_flightstack_tests:BACKEND) cannot be loaded" in message
    assert INSTALL_HINT in message


def test_a_registration_that_is_no_backend_is_refused(registered):
    with pytest.raises(BackendError, match=r"'wrong' \(json:dumps\) is a function, not a Backend"):
        load_backend("wrong", group=registered)


def test_several_backends_without_the_default_need_a_name(registered):
    with pytest.raises(BackendError, match=r"several simulator backends are installed \(\['missing', 'wrong'\]\)"):
        load_backend(group=registered)


@pytest.fixture
def nothing_registered(monkeypatch):
    """The drone side alone: the entry-point lookup finds no backend."""
    real = backends.entry_points
    monkeypatch.setattr(backends, "entry_points", lambda group: real(group=EMPTY_GROUP))


def test_fly_without_a_backend_exits_2_naming_the_extra(nothing_registered, capsys):
    assert cli.main(["fly", "--scenario", "waypoints", "--duration-s", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flightstack fly: no simulator backend is installed") and err.endswith(INSTALL_HINT)
    assert "\n" not in err


def test_the_demo_without_a_backend_is_a_setup_error(nothing_registered, tmp_path):
    said: list[str] = []
    assert run_demo(DemoOptions(out=tmp_path / "demo", short=True), say=said.append) == 2
    assert len(said) == 1 and said[0].startswith("flightstack demo: setup error: no simulator backend")
    assert INSTALL_HINT in said[0] and not (tmp_path / "demo").exists()
