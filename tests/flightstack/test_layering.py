"""DESIGN.md's rule for the drone side: no flightstack module imports the simulator, torch or pybullet.

A drone (or a ground station) installs flightstack alone; a module that pulled in sim_bullet would drag
pybullet and torch onto it. Commands that drive the simulator on purpose (`flightstack fly --backend sim`,
`flightstack demo`) import it inside the command, when they run, never at module import time.
"""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import flightstack

FORBIDDEN = ("sim_bullet", "torch", "pybullet", "stable_baselines3")


def test_importing_every_flightstack_module_loads_no_simulator_or_trainer() -> None:
    modules = sorted(f"flightstack.{m.name}" for m in pkgutil.iter_modules(flightstack.__path__))
    assert {"flightstack.loop", "flightstack.baseline", "flightstack.mavsdk_link", "flightstack.cli"} <= set(modules)
    probe = (
        f"import importlib, sys\nfor name in {modules!r}:\n    importlib.import_module(name)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(bad)\nsys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
