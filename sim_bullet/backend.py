"""sim_bullet as flightstack's simulator backend (`BACKEND`, registered in pyproject.toml under the
`flightstack.backends` entry points): what `flightstack fly` and `flightstack demo` need from a simulator,
without flightstack importing sim_bullet.

Loading this module is cheap (the world, PyBullet and the SITL are imported when flown), but it refuses to
load when the simulator's own dependencies are missing, so that the registry reports the install to make
instead of a command failing halfway.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

from flightstack.ground.backends import INSTALL_HINT, Backend

if importlib.util.find_spec("pybullet") is None:
    raise ImportError(f"sim_bullet needs pybullet, which is not installed: {INSTALL_HINT}")


async def fly(
    scenario: str | Path,
    *,
    seed: int | None = None,
    realtime: bool = False,
    policy: str = "baseline",
    out_dir: Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One episode in process: the SimWorld and one DroneLoop with its own Zenoh session per drone
    (`sim_bullet.sim_vehicles.fly_swarm`), on the wall clock or in lockstep."""
    from .sim_vehicles import LOCKSTEP, REALTIME, fly_swarm

    return await fly_swarm(
        scenario,
        seed=seed,
        mode=REALTIME if realtime else LOCKSTEP,
        policy=policy,
        out_dir=out_dir,
        overrides=overrides,
    )


def sitl_command(
    *,
    vehicles: int,
    scenario_path: Path,
    seed: int,
    offboard_port: int,
    out_dir: Path,
    signing_keys: Path | None = None,
    spawn_m: tuple[tuple[float, float], ...] | None = None,
    params: dict[str, float] | None = None,
    gcs_port: int | None = None,
) -> list[str]:
    """`sim-bullet sitl` serving the scenario's vehicles on the wall clock; on SIGTERM it writes its ground
    truth into out_dir.
    signing_keys: a swarm's credentials folder: MAVLink 2 signing on, vehicle i with drone_<i>/mavlink.key.
    spawn_m: vehicle i starts at spawn_m[i] (east, north) instead of the scenario's spawn point; params: PX4
    parameter defaults of every vehicle (a fleet's rehearsal); gcs_port: every vehicle's ground-station link
    sends there (the ground station's supervisor), None: no such link."""
    extra = [] if signing_keys is None else ["--signing-keys", str(signing_keys)]
    extra += [f"--spawn={east!r},{north!r}" for east, north in spawn_m or ()]
    for name, value in (params or {}).items():
        extra += ["--param", f"{name}={value!r}"]
    return [
        sys.executable, "-m", "sim_bullet.cli", "sitl",
        "--vehicles", str(vehicles),
        "--scenario", str(scenario_path),
        "--seed", str(seed),
        "--offboard-port", str(offboard_port),
        "--gcs-port", str(gcs_port or 0),
        "--out", str(out_dir),
        *extra,
    ]  # fmt: skip


BACKEND = Backend(
    name="bullet",
    description="PyBullet quadrotors of the scenario's arena; SITL vehicles speaking MAVLink 2 (sim_bullet)",
    fly=fly,
    sitl_command=sitl_command,
)
