"""A fleet file rehearsed in SITL (`flightstack fleet rehearse`): the same fleet flown as `flightstack demo`
flies its swarm, one onboard process per vehicle, on SITL vehicles spawned at the file's declared starts
with its PX4 parameters, its mission (the scenario's arena and zones, the file's waypoints) and its policy,
without a scripted failure. The result is recorded against the file's SHA-256 in `rehearsals.json` beside
the fleet file, so that flying a file can require a passed rehearsal of exactly that file.

Drone i of the rehearsal is the i-th enabled vehicle of the file (the record keeps the mapping). Every
enabled vehicle must fly the same policy: the rehearsal, like the demo, gives one policy to the swarm.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ..config import ConfigError
from .demo import DemoOptions, run_demo
from .fleet import Fleet

RECORD_NAME = "rehearsals.json"


def rehearsal_options(fleet: Fleet, out: Path, limit_s: float, realtime_priority: int | None = None) -> DemoOptions:
    vehicles = fleet.enabled
    policies = {v.type.policy for v in vehicles}
    if len(policies) != 1:
        raise ConfigError(
            fleet.source, "types", f"a rehearsal flies one policy for the swarm, the file has {sorted(policies)}"
        )
    overrides: dict[str, Any] = {
        "swarm.drones": len(vehicles),
        "mission.waypoints_m": [list(w) for w in fleet.waypoints_m],
        "events.leader_failure_s": None,
    }
    params = dict(vehicles[0].type.px4_params)
    params["GF_ACTION"] = float(fleet.geofence.gf_action)
    return DemoOptions(
        out=out,
        scenario=fleet.scenario.source,
        policy=policies.pop(),
        overrides=overrides,
        limit_s=limit_s,
        realtime_priority=realtime_priority,
        spawn_m=tuple((v.start_m[0], v.start_m[1]) for v in vehicles),
        sitl_params=params,
    )


def record_path(fleet: Fleet) -> Path:
    return Path(fleet.source).parent / RECORD_NAME


def read_records(fleet: Fleet) -> dict[str, Any]:
    path = record_path(fleet)
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(path, "", f"not a rehearsal record ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(path, "", "not a rehearsal record (a mapping of file hashes)")
    return data


def passed_rehearsal(fleet: Fleet) -> dict[str, Any] | None:
    """The passed rehearsal of exactly this file (its bytes' hash), or None."""
    record = read_records(fleet).get(fleet.sha256)
    return record if isinstance(record, dict) and record.get("passed") is True else None


def rehearse(
    fleet: Fleet, out: Path, *, limit_s: float = 170.0, realtime_priority: int | None = None, say=print
) -> int:
    """Fly the rehearsal; record it; the demo's exit code (0: the mission was flown)."""
    options = rehearsal_options(fleet, out, limit_s, realtime_priority)
    started = time.time()
    code = run_demo(options, say=say)
    records = read_records(fleet)
    records[fleet.sha256] = {
        "passed": code == 0,
        "exit_code": code,
        "run": str(out.resolve()),
        "started_unix_s": round(started, 3),
        "duration_s": round(time.time() - started, 1),
        "drones": {str(i): v.id for i, v in enumerate(fleet.enabled)},  # rehearsal drone -> fleet vehicle id
    }
    path = record_path(fleet)
    temporary = path.with_suffix(".tmp")
    temporary.write_text(json.dumps(records, indent=2))
    temporary.replace(path)  # a crash mid-write leaves the old record, never half of one
    verdict = "PASSED" if code == 0 else "FAILED"
    say(f"rehearsal of {fleet.source} (sha256 {fleet.sha256[:16]}): {verdict}, recorded in {path}")
    return code


__all__ = ["RECORD_NAME", "passed_rehearsal", "read_records", "rehearsal_options", "rehearse"]
