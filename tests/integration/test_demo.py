"""`flightstack demo --short` for real: the SITL and three onboard processes (real MAVSDK, real Zenoh) fly the
short demo mission with its leader failure; the exit code, the report files, the takeover and that nothing is
left running; the second seed flies with a stranger on its mesh, whose garbage and forged states are refused,
counted and reported. Also: each drone's config file reads back to the configs the plan derived, setup
errors exit 2, and both Ctrl-C in the middle of a flight and the wall-clock limit end every process.

The two short demos fly at the same time (`short_demos`): each run mostly waits on the wall clock (a 34 s
mission flown at its real pace, using under one CPU), so the pair takes the time of one, and each must still
succeed, and within SHORT_LIMIT_S, on a machine that the other keeps busy. So does the wall-clock limit's
demo beside the interrupt test's (`limited_demo`). Each run's directory, ports and Zenoh mesh are its own (no
scouting: a mesh is only the endpoints its configs name)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

pytest.importorskip("mavsdk.asyncio")

from flightstack.ground.demo import DemoOptions, make_plan
from flightstack.onboard import OnboardConfig
from flightstack.peer import MAX_SEQ, PeerState, encode, state_key, zenoh_config
from tests.flightstack.test_layering import RECORD_MODULES, backend_modules, forbidden_in

SHORT_LIMIT_S = 90.0


def demo_command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "flightstack.cli", "demo", "--short", "--out", str(out), *extra]


def processes_mentioning(text: str) -> list[tuple[int, str]]:
    """Live processes whose command line contains text (the run directory names every child's files)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            found.append((int(entry.name), cmdline))
    return found


def assert_nothing_left(out: Path) -> None:
    deadline = time.monotonic() + 5.0
    while (left := processes_mentioning(str(out))) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"processes left behind: {left}"


SECOND_SEED = "3"


class Intruder(threading.Thread):
    """A stranger's Zenoh session on the demo's mesh (no credentials are needed on a plain mesh): once drone
    0's config names its endpoint, it joins there and sends, 20 times a second, garbage on a state key and
    drone 1's state with a forged huge sequence number (which would silence drone 1 if it were stored)."""

    def __init__(self, out: Path) -> None:
        super().__init__(name="intruder", daemon=True)
        self.out, self.stop, self.sent, self.error = out, threading.Event(), 0, ""

    def run(self) -> None:
        try:
            path = self.out / "drone_0.json"
            while not self.stop.is_set() and not path.exists():
                self.stop.wait(0.1)
            if self.stop.is_set():
                return
            self.stop.wait(0.5)  # written whole by then
            config = json.loads(path.read_text())
            session = zenoh.open(zenoh_config((), tuple(config["listen"]), lease_ms=500))
            forged = encode(PeerState(1, 0.0, MAX_SEQ, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), "leader"))
            try:
                while not self.stop.wait(0.05):
                    session.put(state_key(config["swarm"], 1), forged)
                    session.put(state_key(config["swarm"], 7), b"\x00not a state\xff")
                    self.sent += 2
            finally:
                session.close()
        except Exception as exc:  # reported by the test
            self.error = repr(exc)


@dataclasses.dataclass
class DemoRun:
    """One demo process in the background, its output written to files beside its run directory."""

    out: Path
    process: subprocess.Popen
    started: float
    intruder: Intruder | None = None
    wall_s: float | None = None

    @classmethod
    def start(cls, out: Path, command: list[str], intruder: Intruder | None = None) -> DemoRun:
        out.parent.mkdir(parents=True, exist_ok=True)
        if intruder is not None:
            intruder.start()
        with (out.parent / "stdout.txt").open("w") as stdout, (out.parent / "stderr.txt").open("w") as stderr:
            process = subprocess.Popen(command, stdout=stdout, stderr=stderr, text=True)
        return cls(out, process, time.monotonic(), intruder)

    def ended(self) -> bool:
        """Whether the process has exited; the first time it is seen so, its wall time is taken and its
        intruder (if any) stopped."""
        if self.wall_s is None and self.process.poll() is not None:
            self.wall_s = time.monotonic() - self.started
            self.stop_intruder()
        return self.wall_s is not None

    def stop_intruder(self) -> None:
        if self.intruder is not None:
            self.intruder.stop.set()
            self.intruder.join(timeout=10)

    def result(self) -> subprocess.CompletedProcess[str]:
        stdout, stderr = ((self.out.parent / name).read_text() for name in ("stdout.txt", "stderr.txt"))
        return subprocess.CompletedProcess(self.process.args, self.process.returncode, stdout, stderr)


@pytest.fixture(scope="module")
def short_demos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, DemoRun]:
    """Both short demos, flown at the same time: "secured" (the default seed, the loops at a real-time
    priority, --secure, the ground station recording its modules) and "intruded" (SECOND_SEED, the loops at
    normal priority, a stranger on its plain mesh). Every process is ended, whatever happens."""
    secured = tmp_path_factory.mktemp("secured")
    # The onboard loops at a real-time priority, as on companion computers (where the system refuses it,
    # they fly at normal priority and their summaries say so). --secure: credentials made into the run
    # directory, every Zenoh session mutual TLS with access control.
    # Run through the layering test's recorder: the ground-station process's modules at exit.
    record = RECORD_MODULES.format(path=str(secured / "modules.json"))
    secured_command = [sys.executable, "-c", record, *demo_command(secured / "demo")[3:]]
    intruded = tmp_path_factory.mktemp("intruded") / "demo"
    intruded_command = [*demo_command(intruded), "--seed", SECOND_SEED, "--normal-priority"]
    runs = {
        "secured": DemoRun.start(secured / "demo", [*secured_command, "--realtime-priority", "20", "--secure"]),
        "intruded": DemoRun.start(intruded, intruded_command, Intruder(intruded)),
    }
    deadline = time.monotonic() + SHORT_LIMIT_S + 60
    try:
        while not all([run.ended() for run in runs.values()]) and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        for run in runs.values():
            if run.process.poll() is None:
                run.process.kill()
                run.process.wait()
            run.ended()
            run.stop_intruder()
    return runs


def test_short_demo_flies_the_mission_with_a_takeover_on_a_secured_mesh(short_demos):
    run = short_demos["secured"]
    out, result = run.out, run.result()
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert run.wall_s is not None and run.wall_s < SHORT_LIMIT_S, f"the short demo took {run.wall_s:.0f} s"
    assert "report" in result.stdout and "SUCCESS" in result.stdout
    # The ground station (its SITL and onboard processes are children, started with the simulator on
    # purpose) loads no simulator or trainer module but the registered backend's own.
    modules = json.loads((out.parent / "modules.json").read_text())
    assert {"flightstack.ground.demo", "flightstack.ground.station", "zenoh"} <= set(modules)
    assert forbidden_in(modules, allowed=backend_modules()) == []
    assert "mission " in result.stdout and "leader" in result.stdout  # progress lines
    for name in ("report.md", "report.json", "timeline.png", "scenario.yaml", "sitl/flight.gif", "sitl/metrics.json",
                 "sitl/trajectories.png"):  # fmt: skip
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["success"] and report["drones"] == 3
    assert report["failed_leader"] == 0 and report["acting_leader"] in (1, 2)
    assert 0.0 < report["takeover_s"] < 2.0
    assert report["waypoints_reached"] == report["waypoints_total"]
    assert report["drones_lost"] == 0 and report["collisions"]["drone"] == 0
    roles = {row["drone"]: row for row in report["per_drone"]}
    assert roles[0]["stop_reason"] == "vehicle down: disarmed" and not roles[0]["landed"]
    assert all(roles[i]["landed"] and roles[i]["ticks"] > 100 for i in (1, 2))
    markdown = (out / "report.md").read_text()
    assert "](sitl/flight.gif)" in markdown and "](sitl/trajectories.png)" in markdown
    assert "takeover time" in markdown and "Success means" in markdown
    assert report["control_drops"] == {}  # the ground station refused no ready or progress message
    for i in range(3):
        summary = json.loads((out / f"drone_{i}.summary.json").read_text())
        scheduling = summary["scheduling"]
        assert scheduling == "SCHED_FIFO 20" or scheduling.startswith("normal (SCHED_FIFO 20 refused"), scheduling
        assert summary["control_drops"] == {}  # nor any drone a go or a stop
        assert summary["security"].startswith(f"Zenoh: mutual TLS as drone-{i}.demo"), summary["security"]
        assert "access control deny-by-default" in summary["security"]
        assert (out / "keys" / f"drone_{i}" / "key.pem").stat().st_mode & 0o077 == 0
        if summary["landed"]:  # MAVSDK flew it through the signing relay, both ways
            relay = summary["mavlink_signing"]
            assert relay["to_vehicle"] > 100 and relay["to_client"] > 100 and relay["refused"] == {}, relay
    assert "setup    Zenoh: mutual TLS as ground.demo" in result.stdout
    assert "signing on (MAVLink 2" in (out / "sitl.log").read_text()
    vehicles = json.loads((out / "sitl" / "metrics.json").read_text())["vehicles"]
    assert all(v["links"]["offboard"]["bad_signature"] == 0 for v in vehicles)
    assert_nothing_left(out)


def test_short_demo_succeeds_on_a_second_seed_at_normal_priority_with_an_intruder(short_demos):
    # Another draw of the spawn points and the failure time, the loops at normal priority: the mission must not
    # hang on one lucky seed, and the report states every process's CPU share and threads either way. A stranger
    # on the mesh sends garbage and a seq-poisoning forgery throughout: both are refused, and counted where the
    # operator looks (the drones' summaries, the report, the progress lines).
    run = short_demos["intruded"]
    out, result, intruder = run.out, run.result(), run.intruder
    assert intruder is not None and intruder.error == "" and intruder.sent > 100, (intruder.error, intruder.sent)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert run.wall_s is not None and run.wall_s < SHORT_LIMIT_S, f"the short demo took {run.wall_s:.0f} s"
    assert "loops at normal priority (asked for)" in result.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["success"] and report["seed"] == int(SECOND_SEED)
    assert report["waypoints_reached"] == report["waypoints_total"] and report["collisions"]["drone"] == 0
    processes = {row["process"]: row for row in report["processes"]["rows"]}
    assert set(processes) == {"drone 0", "drone 1", "drone 2", "sitl", "ground station"}
    for name in ("drone 1", "drone 2", "sitl"):
        assert 0.0 < processes[name]["cpu_share"] < 2.0 and processes[name]["threads"] >= 1, processes[name]
    assert processes["drone 1"]["scheduling"] == "normal" and processes["drone 1"]["threads"] > 2  # Zenoh, MAVSDK
    assert isinstance(report["loops"]["held"], bool) and "48 Hz" in report["loops"]["verdict"]
    markdown = (out / "report.md").read_text()
    assert "## Loop timing and CPU" in markdown and "| sitl | normal |" in markdown
    # the intrusion: refused, counted, reported; drone 1 was never silenced (it flew and landed, above)
    for row in report["per_drone"]:
        refused = row["refused"]
        assert refused.get("peer.malformed", 0) > 20, (row["drone"], refused)
        if row["drone"] != 1:
            assert refused.get("peer.seq_jump", 0) > 20, (row["drone"], refused)
    assert report["refused_messages"] >= sum(sum(r["refused"].values()) for r in report["per_drone"]) > 100
    assert "refused" in result.stdout  # the progress lines
    assert "messages refused" in (out / "drone_0.log").read_text()  # the burst warning
    assert "peer.malformed" in markdown
    assert_nothing_left(out)


def test_each_drone_config_reads_back_exactly(tmp_path):
    plan = make_plan(DemoOptions(out=tmp_path, short=True, realtime_priority=30))
    assert plan.drones == 3 and plan.fail_at_s is not None and 18.0 <= plan.fail_at_s <= 18.5
    for config, path in zip(plan.configs, plan.config_paths, strict=True):
        assert OnboardConfig.read(path) == config and config.realtime_priority == 30
    data = json.loads(plan.config_paths[0].read_text())
    for bad in (0, 99, 2.5, True, "50"):
        with pytest.raises(ValueError, match="realtime_priority: must be an integer in"):
            OnboardConfig.from_dict(data | {"realtime_priority": bad})
    assert [c.fail_at_s is not None for c in plan.configs] == [True, False, False]
    assert len({c.address for c in plan.configs} | {c.listen[0] for c in plan.configs}) == 6
    # The drones share this computer: their ticks take turns, a third of a period apart.
    period = 1.0 / plan.configs[0].loop.rate_hz
    assert [c.loop.tick_phase_s for c in plan.configs] == pytest.approx([0.0, period / 3, 2 * period / 3])


def test_the_full_demo_flies_the_shipped_policy_and_the_short_form_the_baseline(tmp_path):
    from flightstack.ground.demo import DEMO_POLICY
    from flightstack.policy_runtime import OnnxPolicy
    from sim_bullet.env import SwarmEnvCore

    plan = make_plan(DemoOptions(out=tmp_path / "full"))
    assert plan.drones == 6 and {c.policy for c in plan.configs} == {str(DEMO_POLICY)}
    # the shipped policy's specs are the demo swarm's (OnnxPolicy refuses a mismatch, naming the field)
    core = SwarmEnvCore(plan.scenario_path, seed=0)
    OnnxPolicy(DEMO_POLICY, core.obs_spec, core.action_spec)
    core.close()
    short = make_plan(DemoOptions(out=tmp_path / "short", short=True))
    assert {c.policy for c in short.configs} == {"baseline"}
    chosen = make_plan(DemoOptions(out=tmp_path / "chain", policy="chain"))
    assert {c.policy for c in chosen.configs} == {"chain"}


def test_setup_errors_exit_2(tmp_path):
    result = subprocess.run(
        demo_command(tmp_path / "demo", "--policy", str(tmp_path / "missing.onnx")),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "missing.onnx" in result.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "flightstack.cli", "onboard", "--config", str(tmp_path / "nope.json")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "nope.json" in bad.stderr


@pytest.fixture(scope="module")
def limited_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoRun]:
    """A demo with an 8 s wall-clock limit, started in the background: it runs out while the interrupt test
    flies its own demo beside it (both mostly wait on their processes' start), and the limit's test reads
    how it ended."""
    out = tmp_path_factory.mktemp("limited") / "demo"
    run = DemoRun.start(out, demo_command(out, "--limit-s", "8"))
    yield run
    if run.process.poll() is None:
        run.process.kill()
        run.process.wait()


@pytest.mark.usefixtures("limited_demo")
def test_interrupt_mid_flight_ends_every_process(tmp_path):
    out = tmp_path / "demo"
    demo = subprocess.Popen(demo_command(out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert demo.stdout is not None
        deadline = time.monotonic() + 60
        for line in demo.stdout:
            if "every drone airborne" in line or time.monotonic() > deadline:
                break
        assert processes_mentioning(str(out)), "no child processes seen"
        demo.send_signal(signal.SIGINT)
        rest = demo.communicate(timeout=40)[0]
        assert demo.returncode == 130, rest
        assert_nothing_left(out)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()


def test_wall_clock_limit_ends_every_process(limited_demo):
    out = limited_demo.out
    limited_demo.process.wait(timeout=max(1.0, limited_demo.started + 60 - time.monotonic()))
    result = limited_demo.result()
    assert result.returncode == 1, result.stdout + result.stderr
    assert "wall-clock limit of 8 s reached" in result.stdout
    assert_nothing_left(out)
