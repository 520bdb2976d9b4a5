"""`flightstack bench`: what one drone's control tick costs, how old its neighbours' states are when it uses
them, and how punctually fixed-rate loops wake, at 50 Hz; `flightstack hostcheck`: whether this machine
can run such loops at all.

The bench times the loop that flies: every tick it measures is `flightstack.loop.DroneLoop`'s own, with the
real onboard parts (the own-state filter and neighbour tracks, the observation builder, the ONNX policy on
one onnxruntime thread, the safety monitor, real Zenoh sessions), so that a change to the loop shows in
the bench and nothing can drift from what flies. One module per job:

- `compute`: per-tick compute, `DroneLoop.tick` back to back with 5 and 15 neighbours, split by stage.
- `jitter`: the scheduler floor, empty loops on the same scheduler; the jitter below cannot be better.
- `swarm`: N drones over Zenoh, in one process or one process each, independent or aligned ticks:
  neighbour-state age, wake-up lateness and tick compute.
- `hostprobe` and `host`: the machine's own pauses (one real-time probe process per CPU, on unless
  `host_probe=False`), so that every timing is also given over the samples no pause overlapped
  (`outside_host_pauses`, with the share left out); the machine record; `run_hostcheck`.
- `targets`: the targets and what is judged against them (`met` on all samples, and outside the pauses).
- `report`: the progress lines, the table, the hostcheck's lines and the timeline plot (`--plot`).
- `inputs` and `common`: the simulated sensors and peers the loops read, and what every job shares.
- `run`: `run_bench`, every row in order with the probe alongside.

A row that could not measure (nothing delivered, a process that failed, a probe that got nothing) keeps
its place and shape: its figures have no samples and say why (`reason`), `error` holds a failure, and the
run goes on to the next row. Measured numbers belong in the results files that name their machine
(calibration/bench/), not in this code.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .host import run_hostcheck
    from .report import hostcheck_text, table
    from .run import run_bench

_PUBLIC = {"run_bench": "run", "table": "report", "run_hostcheck": "host", "hostcheck_text": "report"}


def __getattr__(name: str) -> Any:
    """The public names, each imported from its module on first use: the package itself stays light,
    because every host pause probe the bench spawns imports it, and a probe must start quickly and small,
    without onnxruntime, Zenoh and the filters."""
    if name in _PUBLIC:
        return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["hostcheck_text", "run_bench", "run_hostcheck", "table"]
