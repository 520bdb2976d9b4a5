"""Simulator backends, found by registration: the ground station never imports a simulator by name.

A package that provides a simulator declares a `Backend` object under the Python entry-point group
`flightstack.backends` (in its pyproject.toml: `[project.entry-points."flightstack.backends"]`, e.g.
`bullet = "sim_bullet.backend:BACKEND"`). `flightstack fly` and `flightstack demo` ask this registry for one.
Why a registry: the drone side installs and runs without any simulator, a simulator can be swapped without
touching flightstack, and the rule that flightstack never imports the simulator holds by construction.
Without a backend installed, the commands that need one stop with a `BackendError` naming what to install.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

ENTRY_POINT_GROUP = "flightstack.backends"
DEFAULT_BACKEND = "bullet"
"""The backend chosen when several are installed and none is named."""
INSTALL_HINT = "pip install '.[sim]'"
"""How to install the project's own simulator backend (sim_bullet with its extras)."""


@dataclass(frozen=True)
class Backend:
    """What a simulator provides to flightstack's commands."""

    name: str
    description: str
    fly: Callable[..., Coroutine[Any, Any, dict[str, Any]]]
    """`flightstack fly`, in process: `await fly(scenario, *, seed, realtime, policy, out_dir, overrides)`
    flies one episode of the scenario (a name or YAML path; seed None: the scenario's) on the wall clock
    (realtime) or in lockstep, with one onboard loop and Zenoh session per drone, and returns the report
    (the episode's metrics and every loop's timing)."""
    sitl_command: Callable[..., Sequence[str]]
    """The SITL that `flightstack demo` starts: `sitl_command(vehicles=, scenario_path=, seed=,
    offboard_port=, out_dir=)` is the command line of a process that serves that many MAVLink vehicles of the
    scenario (vehicle i sends its offboard link to UDP offboard_port + i), ends cleanly on SIGTERM and then
    writes its ground truth into out_dir (flight.npz, metrics.json, trajectories.png, flight.gif). With
    `signing_keys=` (a swarm's credentials folder, `flightstack demo --secure`) its vehicles sign MAVLink 2
    with drone_<i>/mavlink.key and refuse unsigned frames. With `spawn_m=` (one (east, north) per vehicle) and
    `params=` (PX4 parameter defaults), a fleet's rehearsal places its vehicles where the fleet file declares
    them and sets what it names. With `gcs_port=`, every vehicle's ground-station link sends to that UDP port
    (the ground station's own link, `flightstack.ground.supervisor`)."""


class BackendError(RuntimeError):
    """No usable simulator backend: the message says what is missing and what to install."""


def installed_backends(group: str = ENTRY_POINT_GROUP) -> dict[str, EntryPoint]:
    """The registered backends by name (not loaded)."""
    return {entry.name: entry for entry in entry_points(group=group)}


def load_backend(name: str | None = None, group: str = ENTRY_POINT_GROUP) -> Backend:
    """The backend registered as `name` (None: DEFAULT_BACKEND, or the only one installed), loaded."""
    found = installed_backends(group)
    if not found:
        raise BackendError(
            f"no simulator backend is installed (nothing registered under the entry-point group {group!r}; "
            f"the drone side alone flies real vehicles only): {INSTALL_HINT}"
        )
    if name is None and DEFAULT_BACKEND not in found and len(found) > 1:
        raise BackendError(
            f"several simulator backends are installed ({sorted(found)}) and none is {DEFAULT_BACKEND!r}: name one"
        )
    if name is None:
        name = DEFAULT_BACKEND if DEFAULT_BACKEND in found else next(iter(found))
    if name not in found:
        raise BackendError(f"no simulator backend {name!r} is installed (installed: {sorted(found)})")
    entry = found[name]
    try:
        backend = entry.load()
    except ImportError as exc:
        what = f"simulator backend {name!r} ({entry.value})"
        raise BackendError(f"{what} cannot be loaded: {exc}; {INSTALL_HINT}") from exc
    if not isinstance(backend, Backend):
        raise BackendError(f"simulator backend {name!r} ({entry.value}) is a {type(backend).__name__}, not a Backend")
    return backend


__all__ = [
    "DEFAULT_BACKEND",
    "ENTRY_POINT_GROUP",
    "INSTALL_HINT",
    "Backend",
    "BackendError",
    "installed_backends",
    "load_backend",
]
