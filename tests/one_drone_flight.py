"""One drone's onboard process flying one SITL vehicle, set up as `flightstack demo` sets up its drones.

The SITL vehicle (`sim-bullet sitl`) and the ground station (`flightstack.ground.station.GroundStation`) run
from this interpreter, with the simulator installed; the onboard process runs whatever command the test
gives it (this venv's, or a drone-side venv's `flightstack onboard`), so a test can fly the drone side of an
install that has no simulator at all. The drone is a swarm of one: the demo scenario's short form with one
drone and no leader's mission, so that the shipped policy flies it (its five neighbour slots zero-filled;
a leader would fly its waypoints instead), no scripted failure, a few seconds long, after which the drone
lands by itself.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from flightstack.ground.demo import DemoOptions, make_plan
from flightstack.ground.station import GroundStation
from flightstack.policy_runtime import SHIPPED_POLICY

READY_TIMEOUT_S = 60.0
"""From the start of the onboard process: its imports, MAVSDK connect, arm, take off."""
GO_DELAY_S = 1.0
ONE_DRONE = {"swarm.drones": 1, "observation.neighbour_slots": 5, "events.leader_failure_s": None}


@dataclasses.dataclass
class Flight:
    returncode: int
    summary: dict[str, Any]
    output: str
    config_path: Path


def one_drone_config(out: Path, duration_s: float) -> tuple[Path, Any]:
    """drone_0.json in `out` (the demo's plan with one drone, the policy flying, no failure) and the plan."""
    plan = make_plan(DemoOptions(out=out, short=True, policy=str(SHIPPED_POLICY), overrides=ONE_DRONE))
    first = plan.configs[0]
    loop = dataclasses.replace(first.loop, mission=None)
    config = dataclasses.replace(first, loop=loop, duration_s=duration_s, fail_at_s=None)
    config.write(plan.config_paths[0])
    return plan.config_paths[0], plan


def fly_one_drone(onboard_command: list[str], out: Path, duration_s: float = 3.0, cwd: Path | None = None,
                  env: dict[str, str] | None = None, timeout_s: float = 120.0) -> Flight:  # fmt: skip
    """Fly `onboard_command + ["--config", drone_0.json]` against one SITL vehicle: the go once the drone is
    ready, then wait until the process exits (the mission over, landed). Everything started is ended."""
    config_path, plan = one_drone_config(out, duration_s)
    config = plan.configs[0]
    sitl_log = (out / "sitl.log").open("w")
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sim_bullet.cli", "sitl", "--vehicles", "1", "--scenario", str(plan.scenario_path),
         "--seed", str(plan.seed), "--offboard-port", str(plan.offboard_base), "--gcs-port", "0"],
        stdout=sitl_log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    station = GroundStation(plan.control_endpoint, config.swarm)
    drone_log = out / "drone_0.log"
    with drone_log.open("w") as log:
        drone = subprocess.Popen([*onboard_command, "--config", str(config_path)], stdout=log,
                                 stderr=subprocess.STDOUT, cwd=cwd, env=env)  # fmt: skip
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not station.snapshot()[0]:
            if drone.poll() is not None or sitl.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        else:
            station.go(time.monotonic() + GO_DELAY_S, duration_s)
        try:
            drone.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            drone.kill()
            drone.wait()
    finally:
        if drone.poll() is None:
            drone.kill()
            drone.wait()
        station.close()
        sitl.send_signal(signal.SIGTERM)
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            sitl.wait()
        sitl_log.close()
    summary_path = Path(config.summary_path)
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    output = drone_log.read_text(errors="replace") + "\n--- sitl ---\n" + (out / "sitl.log").read_text(errors="replace")
    return Flight(drone.returncode, summary, output, config_path)
