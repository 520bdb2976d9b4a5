"""Shared fixtures (the shipped profile, small scenario files built for one exact test situation) and the
lanes: every test under tests/integration/ (processes, SITL vehicles, MAVSDK, Zenoh meshes, training runs,
fresh venvs) is `slow`, as is any other test marked so; `pytest -m "not slow"` is the quick lane.

In parallel (`pytest -n 2 --dist loadgroup`, what CI runs): the modules that fly swarms on the wall clock
(several onboard processes, timing benchmarks) form one group, run one after another on one worker, so that
no two swarms share the CPUs; the modules that fly one SITL vehicle form a second group, light enough to fly
beside a swarm; every other module is a group of its own (its fixtures set up once) and runs at a lower CPU
priority (nice 10), so the flights keep the CPU they need while the rest computes beside them.
"""

from __future__ import annotations

import contextlib
import copy
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from flightstack.profile import VehicleProfile, load_profile

# One drone spawned exactly at the centre of a 3 x 2 m walled arena (spawn region of size zero), flying on
# after any contact, sensors noise-free. Tests change what they need with dotted keys.
BASE_SCENARIO: dict[str, Any] = {
    "name": "test_one_drone",
    "description": "written by a test",
    "seed": 0,
    "profile": "cf21",
    "areas": 1,
    "episode_s": 10.0,
    "physics": {
        "rate_hz": 240,
        "policy_rate_hz": 48,
        "ground_effect": True,
        "drag": True,
        "downwash": True,
        "crash_on": [],
    },
    "sensors": {"noise": False, "rays": True, "range_down": True, "uwb": False},
    "arena": {"size_m": [3.0, 2.0], "height_m": 2.5, "boundary": True, "wall_thickness_m": 0.05},
    "swarm": {
        "drones": 1,
        "spawn": {"center_m": [0.0, 0.0], "size_m": [0.0, 0.0], "altitude_m": 1.0, "min_separation_m": 0.3},
    },
}


def scenario_data(base: dict[str, Any] | None = None, remove: tuple[str, ...] = (), **dotted: Any) -> dict[str, Any]:
    """A copy of `base` (BASE_SCENARIO by default) with dotted-key changes, e.g. **{"swarm.drones": 2},
    and without the dotted keys in `remove`."""
    data = copy.deepcopy(BASE_SCENARIO if base is None else base)
    for key, value in dotted.items():
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    for key in remove:
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        del node[leaf]
    return data


TESTS = Path(__file__).parent
INTEGRATION = TESTS / "integration"
WALL_CLOCK_MODULES = {  # swarms: several onboard processes, or timing measured
    "integration/test_closed_loop.py",
    "integration/test_demo.py",
    "integration/test_fleet_failsafes.py",
    "integration/test_fleet_fly.py",
    "integration/test_fleet_rehearsal.py",
    "integration/test_sitl_swarm.py",
    "flightstack/bench/test_flightstack_bench.py",
    "flightstack/bench/test_hostprobe.py",
    "flightstack/ground/test_fleet_ops.py",
    "flightstack/ground/test_preflight.py",
    "flightstack/test_timesync.py",
    "sim_bullet/test_bench.py",
}
ONE_VEHICLE_MODULES = {  # one SITL vehicle, on the wall clock: light enough to fly beside a swarm
    "integration/test_drone_side_install.py",
    "integration/test_mavproxy.py",
    "integration/test_mavsdk_link.py",
    "integration/test_sitl_mavsdk.py",
    "integration/test_sitl_missions.py",
    "flightstack/test_flightlog.py",
    "sim_bullet/sitl/test_sitl_hygiene.py",
    "sim_bullet/sitl/test_sitl_robustness.py",
}
WALL_CLOCK_GROUP, ONE_VEHICLE_GROUP = "wall-clock", "one-vehicle"
BACKGROUND_NICE = 10


def _module(item: pytest.Item) -> str:
    return item.path.relative_to(TESTS).as_posix()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if INTEGRATION in item.path.parents:
            item.add_marker(pytest.mark.slow)
        module = _module(item)
        group = {
            **dict.fromkeys(WALL_CLOCK_MODULES, WALL_CLOCK_GROUP),
            **dict.fromkeys(ONE_VEHICLE_MODULES, ONE_VEHICLE_GROUP),
        }
        item.add_marker(pytest.mark.xdist_group(group.get(module, module)))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under xdist: what flies on the wall clock at normal priority, everything else at BACKGROUND_NICE
    (lowering a raised niceness needs privileges; without them the flights run at the same priority, only
    slower)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    wanted = 0 if _module(item) in WALL_CLOCK_MODULES | ONE_VEHICLE_MODULES else BACKGROUND_NICE
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, wanted)


@pytest.fixture(scope="session")
def profile() -> VehicleProfile:
    return load_profile()


@pytest.fixture
def write_scenario(tmp_path: Path) -> Callable[..., str]:
    """Write a scenario file into tmp_path and return its path as a string (what SwarmSim accepts).

    `data` is a whole scenario mapping (default BASE_SCENARIO); dotted keyword arguments change it and
    `remove` deletes dotted keys."""

    def write(
        data: dict[str, Any] | None = None,
        file_name: str = "scenario.yaml",
        remove: tuple[str, ...] = (),
        **dotted: Any,
    ) -> str:
        path = tmp_path / file_name
        path.write_text(yaml.safe_dump(scenario_data(data, remove, **dotted), sort_keys=False))
        return str(path)

    return write
