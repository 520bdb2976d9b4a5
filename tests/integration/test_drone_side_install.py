"""The drone side installs and flies alone: `pip install .` (no extras) into a fresh venv, with the lock's
versions, gives a companion computer everything `flightstack onboard` needs and nothing of the simulator or
the trainer. In that venv: the commands run, every drone-side module imports, the simulator's and trainer's
packages are absent, the shipped policy loads and acts as it does with the full install, and one onboard
process flies a SITL vehicle served from the full install (this venv): takeoff, a few seconds of the
mission with the shipped policy, landing. At the same time (`flights`: each flight mostly waits on the wall
clock) the full install's own onboard process flies another SITL vehicle and records its modules at exit:
though the simulator and the trainer are installed there, flying loads none of them (the layering rule of
tests/flightstack/test_layering.py, at run time).

Why copy the sources before installing: a build in the working tree writes build/ and *.egg-info there,
which would race with another run and leave files behind; a copy also proves that the installed wheel, not
the repository on sys.path, is what runs (every command runs outside the repository).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mavsdk.asyncio")

from flightstack.policy_runtime import SHIPPED_POLICY
from tests.flightstack.test_layering import RECORD_MODULES, forbidden_in
from tests.one_drone_flight import Flight, fly_one_drone
from tests.support import REPO

pytestmark = pytest.mark.slow

NOT_ON_A_DRONE = ("pybullet", "torch", "stable_baselines3", "pymavlink", "numba", "gymnasium", "pettingzoo",
                  "tensorboard", "onnx")  # fmt: skip
"""The extras' packages (sim, train): none of them is installed by `pip install .`."""
BUILD_INPUTS = ("pyproject.toml", "README.md", "flightstack", "sim_bullet", "calibration")
INSTALL_TIMEOUT_S = 600
FLIGHT_S = 3.0


class DroneVenv:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.bin = root / "venv" / "bin"
        self.work = root / "work"
        """Every command's working folder: outside the repository, so nothing of it is importable."""
        self.env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}

    def run(self, *command: str, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, cwd=self.work,
                              env=self.env)  # fmt: skip

    def python(self, code: str) -> subprocess.CompletedProcess[str]:
        return self.run(str(self.bin / "python"), "-c", code)


@pytest.fixture(scope="module")
def drone_venv(tmp_path_factory: pytest.TempPathFactory) -> DroneVenv:
    root = tmp_path_factory.mktemp("drone-side")
    source = root / "source"
    for name in BUILD_INPUTS:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            source.mkdir(exist_ok=True)
            shutil.copy2(REPO / name, source / name)
    venv = DroneVenv(root)
    venv.work.mkdir()
    # The venv without a pip of its own (bootstrapping one is a quarter of the fixture's time): this
    # interpreter's pip installs into it (`pip --python`), so the venv holds only what `pip install .` brings.
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root / "venv")], check=True, timeout=120)
    # --no-compile: no bytecode for the whole of every dependency (half the install's time here); what the
    # tests import is compiled when first imported, as on a drone whose installer skips it
    install = venv.run(sys.executable, "-m", "pip", "--python", str(venv.bin / "python"), "install", "-q",
                       "--disable-pip-version-check", "--no-compile", "-c", str(REPO / "requirements.lock"),
                       str(source), timeout_s=INSTALL_TIMEOUT_S)  # fmt: skip
    assert install.returncode == 0, install.stdout[-3000:] + install.stderr[-3000:]
    return venv


@pytest.fixture(scope="module")
def flights(drone_venv: DroneVenv, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Flight]:
    """Two onboard processes flying one SITL vehicle each, at the same time: "drone side", the drone venv's
    `flightstack onboard`, and "full install", this interpreter's, through the layering test's recorder
    (modules.json beside its drone_0.json)."""
    drone_side, full = tmp_path_factory.mktemp("drone-side-flight"), tmp_path_factory.mktemp("full-install-flight")
    recorder = [sys.executable, "-c", RECORD_MODULES.format(path=str(full / "modules.json")), "onboard"]
    with ThreadPoolExecutor(2) as pool:
        started = {
            "drone side": pool.submit(fly_one_drone, [str(drone_venv.bin / "flightstack"), "onboard"], drone_side,
                                      FLIGHT_S, cwd=drone_venv.work, env=drone_venv.env),
            "full install": pool.submit(fly_one_drone, recorder, full, FLIGHT_S),
        }  # fmt: skip
        return {name: future.result() for name, future in started.items()}


def test_the_drone_side_installs_without_the_simulator_or_the_trainer(drone_venv: DroneVenv) -> None:
    probe = (
        "import importlib, importlib.util, json, pkgutil, flightstack\n"
        "drone = [m.name for m in pkgutil.walk_packages(flightstack.__path__, 'flightstack.')\n"
        "         if not m.name.startswith('flightstack.ground')]\n"
        "for name in drone:\n"
        "    importlib.import_module(name)\n"
        f"absent = [n for n in {NOT_ON_A_DRONE!r} if importlib.util.find_spec(n) is None]\n"
        "try:\n"
        "    import sim_bullet.world\n"
        "    simulator = 'imported'\n"
        "except ModuleNotFoundError as exc:\n"
        "    simulator = exc.name\n"
        "print(json.dumps({'file': flightstack.__file__, 'modules': drone, 'absent': absent, 'sim': simulator}))"
    )
    done = drone_venv.python(probe)
    assert done.returncode == 0, done.stdout + done.stderr
    found = json.loads(done.stdout.splitlines()[-1])
    assert Path(found["file"]).is_relative_to(drone_venv.root / "venv"), found["file"]  # the wheel, not the repo
    assert {"flightstack.onboard", "flightstack.mavsdk_link", "flightstack.peer", "flightstack.policy_runtime",
            "flightstack.estimation", "flightstack.scenario", "flightstack.cli"} <= set(found["modules"])  # fmt: skip
    assert found["absent"] == list(NOT_ON_A_DRONE)
    assert found["sim"] == "pybullet"  # the simulator's code is in the wheel, its dependencies are not


def test_the_drone_side_commands_run(drone_venv: DroneVenv) -> None:
    flightstack = str(drone_venv.bin / "flightstack")
    help_text = drone_venv.run(flightstack, "onboard", "--help")
    assert help_text.returncode == 0 and "--config" in help_text.stdout, help_text.stdout + help_text.stderr
    profile = drone_venv.run(flightstack, "profile", "--json")
    assert profile.returncode == 0, profile.stdout + profile.stderr
    shown = json.loads(profile.stdout)
    assert shown["name"] == "cf21" and Path(shown["source"]).is_relative_to(drone_venv.root / "venv")
    missing = drone_venv.run(flightstack, "onboard", "--config", "nope.json")
    assert missing.returncode == 2 and "nope.json" in missing.stderr


def test_the_shipped_policy_loads_and_acts_as_in_the_full_install(drone_venv: DroneVenv) -> None:
    # the policy's own specs, read from its metadata, are what the runtime checks the file against
    probe = (
        "import json, sys, numpy as np\n"
        "from flightstack.action import ActionSpec\n"
        "from flightstack.observation import ObservationSpec\n"
        "from flightstack.policy_runtime import OnnxPolicy\n"
        f"path = {str(SHIPPED_POLICY)!r}\n"
        "meta = OnnxPolicy(path).metadata\n"
        "policy = OnnxPolicy(path, ObservationSpec.from_metadata(meta), ActionSpec.from_metadata(meta))\n"
        "obs = np.random.default_rng(7).uniform(-1, 1, (16, policy.obs_spec.size)).astype(np.float32)\n"
        "print(json.dumps({'spec': policy.obs_spec.spec_id, 'actions': policy(obs).tolist()}))"
    )
    done = drone_venv.python(probe)
    assert done.returncode == 0, done.stdout + done.stderr
    found = json.loads(done.stdout.splitlines()[-1])
    here = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert here.returncode == 0, here.stdout + here.stderr
    expected = json.loads(here.stdout.splitlines()[-1])
    assert found["spec"] == expected["spec"]
    actions = np.array(found["actions"])
    assert actions.shape == (16, 2) and np.all(np.abs(actions) <= 1.0)
    np.testing.assert_array_equal(actions, np.array(expected["actions"]))  # the lock's onnxruntime in both


def test_an_onboard_process_of_the_drone_side_flies_a_sitl_vehicle(flights: dict[str, Flight]) -> None:
    flight = flights["drone side"]
    assert flight.returncode == 0, flight.output[-4000:]
    summary = flight.summary
    assert summary["phase"] == "landed" and summary["landed"] and summary["exit_code"] == 0, summary
    assert summary["error"] == "" and summary["killed_at_s"] is None
    stats = summary["stats"]
    assert stats["stop_reason"] == "duration reached"
    config = json.loads(flight.config_path.read_text())
    assert stats["ticks"] >= 0.8 * FLIGHT_S * config["loop"]["rate_hz"], stats
    lines = [json.loads(line) for line in Path(config["log_path"]).read_text().splitlines()]
    assert lines[0]["policy"] == str(SHIPPED_POLICY) and lines[0]["swarm_size"] == 1
    ticks = [line for line in lines if "tick" in line]
    acted = [tick for tick in ticks if tick["role"] == "follower" and tick["action"] is not None]
    assert len(acted) >= 0.9 * len(ticks), f"the policy acted in {len(acted)} of {len(ticks)} ticks"
    first, last = np.array(ticks[0]["position_m"]), np.array(ticks[-1]["position_m"])
    assert first[2] > 0.5, first  # airborne when the mission began
    assert np.linalg.norm(last[:2] - first[:2]) > 0.3, (first, last)  # and the policy moved it


def test_the_full_installs_onboard_process_flying_loads_no_simulator_or_trainer(flights: dict[str, Flight]) -> None:
    flight = flights["full install"]
    assert flight.returncode == 0 and flight.summary["landed"], flight.output[-4000:]
    modules = json.loads((flight.config_path.parent / "modules.json").read_text())
    assert {"flightstack.onboard", "flightstack.mavsdk_link", "onnxruntime", "zenoh", "mavsdk"} <= set(modules)
    assert forbidden_in(modules) == []
