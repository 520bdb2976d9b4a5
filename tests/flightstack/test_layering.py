"""The drone side's rule: flightstack never imports the simulator (sim_bullet, pybullet) or the trainer (torch,
stable-baselines3), neither when its modules are imported nor when its commands run.

A drone (or a ground station) installs flightstack alone (`pip install .`); a module that pulled in
sim_bullet would drag pybullet and torch onto it. Import time is checked for every module; run time for the
two commands that matter, each recording `sys.modules` as its process exits (`RECORD_MODULES`):
`flightstack onboard` of this full install flying a SITL vehicle (what a drone runs), at the same time as the
drone-side venv's own flight (tests/integration/test_drone_side_install.py), and the ground-station process
of `flightstack demo --short` (its SITL and onboard processes are children, started on purpose with the
simulator), in the short demo's own test (tests/integration/test_demo.py), which flies it anyway. The ground
station finds its simulator by entry point, which loads the registered backend object and nothing else of the
simulator: that module (and its package) is the one allowed.
"""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import flightstack
from flightstack.ground.backends import installed_backends

FORBIDDEN = ("sim_bullet", "torch", "pybullet", "stable_baselines3")
DEMO_TIMEOUT_S = 240

RECORD_MODULES = (
    "import atexit, json, sys\n"
    "from flightstack.cli import main\n"
    "def record():\n"
    "    with open({path!r}, 'w') as f:\n"
    "        json.dump(sorted(sys.modules), f)\n"
    "atexit.register(record)\n"
    "sys.exit(main(sys.argv[1:]))\n"
)
"""`python -c RECORD_MODULES.format(path=...) <flightstack arguments>`: the command, then its modules at exit."""


def forbidden_in(modules: list[str], allowed: frozenset[str] = frozenset()) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in FORBIDDEN and m not in allowed)


def test_importing_every_flightstack_module_loads_no_simulator_or_trainer() -> None:
    modules = sorted(m.name for m in pkgutil.walk_packages(flightstack.__path__, "flightstack."))
    assert {"flightstack.loop", "flightstack.baseline", "flightstack.mavsdk_link", "flightstack.cli",
            "flightstack.ground.demo", "flightstack.ground.backends"} <= set(modules)  # fmt: skip
    probe = (
        f"import importlib, sys\nfor name in {modules!r}:\n    importlib.import_module(name)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(bad)\nsys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def backend_modules() -> frozenset[str]:
    """The registered backends' own modules and their packages: what loading an entry point imports."""
    allowed = set()
    for entry in installed_backends().values():
        parts = entry.module.split(".")
        allowed |= {".".join(parts[: i + 1]) for i in range(len(parts))}
    return frozenset(allowed)
