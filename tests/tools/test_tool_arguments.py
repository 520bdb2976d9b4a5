"""The tools refuse a bad number in one line naming the argument, exit 2, before doing any work."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.support import REPO

pytestmark = pytest.mark.slow  # each run imports the simulator (and torch) in a fresh interpreter


@pytest.mark.parametrize(
    ("tool", "argv", "argument"),
    [
        ("measure_integration.py", ["--seconds", "-1"], "--seconds"),
        ("measure_integration.py", ["--seconds", "nan"], "--seconds"),
        ("experiments.py", ["encoders", "--epochs", "0"], "--epochs"),
        ("experiments.py", ["encoders", "--decisions", "-5"], "--decisions"),
        ("experiments.py", ["rebound", "--minutes", "0"], "--minutes"),
        ("robustness.py", ["--seeds", "0"], "--seeds"),
        ("robustness.py", ["--episodes", "-3"], "--episodes"),
    ],
)
def test_a_bad_number_exits_2_naming_the_argument(tool: str, argv: list[str], argument: str) -> None:
    done = subprocess.run(
        [sys.executable, str(REPO / "tools" / tool), *argv], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert done.returncode == 2
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and argument in errors[0] and "Traceback" not in done.stderr
