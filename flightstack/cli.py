"""`flightstack`: the drone-side command line: inspect and validate vehicle profiles (`profile`), fly a
scenario through the onboard loops (`fly`), the main job on SITL vehicles with one onboard process per drone
(`demo`) and one such process (`onboard`), measure the loop's compute, neighbour-state age and jitter
(`bench`), make a swarm's credentials (`keys`), check a fleet file (`fleet`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import __version__
from . import arguments as a
from .config import parse_overrides, run_cli
from .policy_runtime import POLICY_CHOICES
from .profile import DEFAULT_PROFILE, load_profile

SET_HELP = "override a scenario key (dotted), e.g. --set swarm.drones=8; the value is read as YAML"


def _cmd_profile(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    derived = {
        "weight_n": profile.weight_n,
        "hover_rpm": profile.hover_rpm,
        "max_rpm": profile.max_rpm,
        "max_thrust_n": profile.max_thrust_n,
    }
    if args.json:
        print(
            json.dumps(
                {
                    "name": profile.name,
                    "source": profile.source,
                    "derived": derived,
                    "parameters": profile.as_dict(),
                },
                indent=2,
            )
        )
    else:
        print(f"{profile.name}: {profile.description.strip()}")
        print(f"  source    {profile.source}")
        print(
            f"  mass      {profile.airframe.mass_kg * 1000:.1f} g, hover {profile.hover_rpm:,.0f} rpm, "
            f"max {profile.max_rpm:,.0f} rpm, thrust-to-weight {profile.motors.thrust_to_weight:g}"
        )
        print(
            f"  motor lag {profile.motors.time_constant_s * 1000:.0f} ms, "
            f"rays {profile.sensors.rays.count} x {profile.sensors.rays.max_range_m:g} m"
        )
    return 0


# `flightstack demo` runs its loops at a real-time priority unless told not to: six loops, the SITL and the
# ground station share one computer's CPUs, and at normal priority a loop waits its turn behind the others.
DEMO_REALTIME_PRIORITY = 50
REALTIME_HELP = (
    "run the control loops at this SCHED_FIFO priority (1-98; needs CAP_SYS_NICE or an rtprio limit, else "
    "they run at normal priority and say so)"
)


def _realtime_priority(text: str) -> int:
    from .loop import check_realtime_priority

    try:
        value = int(text)
        check_realtime_priority(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None
    return value


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench, table
    from .policy_runtime import PolicyFileError

    try:
        result = run_bench(
            policy=args.policy,
            quick=args.quick,
            duration_s=args.duration,
            profile=args.profile,
            host_probe=args.host_probe,
            plot=args.plot,
            realtime_priority=args.realtime_priority,
        )
    except PolicyFileError as exc:
        print(f"flightstack: policy refused: {exc}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0


def _cmd_hostcheck(args: argparse.Namespace) -> int:
    from .bench import hostcheck_text, run_hostcheck

    result = run_hostcheck(args.seconds)
    print(json.dumps(result, indent=2) if args.json else hostcheck_text(result))
    return 0 if result["fit"] else 1


def _cmd_fly(args: argparse.Namespace) -> int:
    import asyncio

    from .ground.backends import BackendError, load_backend

    try:
        backend = load_backend()  # the simulator is found by registration, never imported here
    except BackendError as exc:
        print(f"flightstack fly: {exc}", file=sys.stderr)
        return 2
    overrides = parse_overrides(args.set)
    if args.drones is not None:
        overrides["swarm.drones"] = args.drones
    if args.duration_s is not None:
        overrides["episode_s"] = args.duration_s
    report = asyncio.run(
        backend.fly(
            args.scenario,
            seed=args.seed,
            realtime=args.realtime,
            policy=args.policy,
            out_dir=Path(args.out) if args.out else None,
            overrides=overrides,
        )
    )
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        metrics, timing = report["metrics"], report["timing"]
        print(
            f"{report['scenario']} ({report['mode']}, {report['drones']} drones, {report['policy']}): "
            f"formation {metrics['formation_success']}, lost {metrics['drones_lost']}, "
            f"waypoints {metrics['waypoints_reached']}/{metrics['waypoints_total']}, "
            f"lateness p99 {timing['lateness']['p99_ms']:.2f} ms, compute p99 {timing['compute']['p99_ms']:.2f} ms, "
            f"wall {report['wall_s']} s"
        )
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .ground.demo import DemoOptions, run_demo

    options = DemoOptions(
        out=Path(args.out),
        short=args.short,
        scenario=args.scenario,
        policy=args.policy,
        seed=args.seed,
        overrides=parse_overrides(args.set),
        limit_s=args.limit_s,
        realtime_priority=args.realtime_priority,
        secure=args.secure,
    )
    # With --json the progress lines go to stderr and stdout carries only the report.
    stream = sys.stderr if args.json else sys.stdout
    code = run_demo(options, say=lambda line: print(line, file=stream, flush=True))
    report = options.out / "report.json"
    if args.json and report.is_file():
        print(report.read_text())
    return code


def _cmd_keys(args: argparse.Namespace) -> int:
    from .ground.keys import KeysError, add_drone, init_swarm, read_manifest, revoke_drone

    try:
        if args.action == "init":
            manifest = init_swarm(args.out, args.swarm, args.drones)
            folder = args.out
        elif args.action == "add":
            manifest, folder = add_drone(args.dir, args.drone), args.dir
        elif args.action == "revoke":
            manifest, folder = revoke_drone(args.dir, args.drone), args.dir
        else:
            manifest, folder = read_manifest(args.dir), args.dir
    except (KeysError, ValueError) as exc:  # ValueError: a swarm name that cannot be a Zenoh key chunk
        print(f"flightstack keys {args.action}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(manifest, indent=2))
        return 0
    print(f"swarm {manifest['swarm']} in {folder}: drones {manifest['drones']}, revoked {manifest['revoked']}")
    print(f"  CA SHA-256 {manifest['ca_sha256']}")
    if args.action in ("init", "add"):
        print("  copy drone_<k>/ onto drone k (and nothing else), ground/ onto the ground station; keep ca/ offline")
    if args.action in ("add", "revoke"):
        print("  the access rules changed: copy access.json to every node and restart their sessions")
    return 0


def _cmd_fleet(args: argparse.Namespace) -> int:
    from .ground.fleet import fleet_summary, load_fleet

    fleet = load_fleet(args.file)  # a ConfigError: one line naming the key, exit 2
    if args.action == "check":
        return _fleet_check(args, fleet)
    if args.action in ("status", "land", "estop"):
        return _fleet_command(args, fleet)
    if args.action == "rehearse":
        from .ground.rehearsal import rehearse

        say = _stderr if args.json else print
        code = rehearse(fleet, args.out, limit_s=args.limit_s, realtime_priority=None if args.normal_priority else 50,
                        say=say)  # fmt: skip
        if args.json:
            from .ground.rehearsal import read_records

            record = read_records(fleet).get(fleet.sha256, {})
            report = args.out / "report.json"
            shown = json.loads(report.read_text()) if report.is_file() else None
            print(json.dumps({"sha256": fleet.sha256, **record, "report": shown}, indent=2))
        return code
    if args.action == "fly":
        return _fleet_fly(args, fleet)
    if args.action == "configs":
        return _fleet_configs(args, fleet)
    summary = fleet_summary(fleet)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    fence = summary["geofence"]
    print(f"fleet {summary['swarm']} ({args.file}, sha256 {summary['sha256'][:16]}): scenario {summary['scenario']}, "
          f"{len(summary['waypoints_m'])} waypoints, geofence {len(fence['polygon_m'])} vertices "
          f"up to {fence['max_altitude_m']} m, action {fence['action']}")  # fmt: skip
    print(f"  {'id':>3} {'type':<8} {'sysid':>5} {'link':<32} {'start (m)':<20} {'onboard':<7} enabled")
    for v in summary["vehicles"]:
        start = ", ".join(f"{c:.2f}" for c in v["start_m"])
        row = f"{v['id']:>3} {v['type']:<8} {v['sysid']:>5} {v['link']:<32} {start:<20} {v['onboard']:<7}"
        print(f"  {row} {v['enabled']}")
    print(f"  on a vehicle failure: {summary['on_vehicle_failure']} (at least {summary['min_vehicles']} fly)")
    return 0


def _fleet_check(args: argparse.Namespace, fleet) -> int:
    """Preflight: 0 when the fleet may fly (its vehicles that passed), 1 when it may not."""
    import asyncio

    from .ground.preflight import format_report, preflight

    progress = (lambda line: print(line, file=sys.stderr)) if args.json else print
    report = asyncio.run(
        preflight(fleet, set_params=args.set_params, upload_geofence=args.upload_geofence, progress=progress)
    )
    data = report.to_dict()
    if args.out is not None:
        args.out.write_text(json.dumps(data, indent=2))
    print(json.dumps(data, indent=2) if args.json else format_report(report))
    return 0 if report.go else 1


def _fleet_fly(args: argparse.Namespace, fleet) -> int:
    """Fly: refused (1) without a passed rehearsal of exactly this file, unless --no-rehearsal is confirmed."""
    from .arguments import UsageError
    from .ground.flight import FlyOptions, fly
    from .ground.rehearsal import passed_rehearsal, record_path

    record = passed_rehearsal(fleet)
    if record is None and not args.no_rehearsal:
        print(f"flightstack fleet fly: {args.file} (sha256 {fleet.sha256[:16]}) has no passed rehearsal in "
              f"{record_path(fleet)}: run `flightstack fleet rehearse {args.file}` first, or fly unrehearsed with "
              "--no-rehearsal", file=sys.stderr)  # fmt: skip
        return 1
    if record is None and not args.yes:
        if not sys.stdin.isatty():
            raise UsageError("--no-rehearsal", "flies an unrehearsed file: confirm with --yes when not at a terminal")
        answer = input(
            f"Fly {len(fleet.enabled)} vehicles on an unrehearsed file? Type the swarm's name ({fleet.swarm}): "
        )
        if answer.strip() != fleet.swarm:
            print("not confirmed: nothing flies", file=sys.stderr)
            return 1
    if record is not None:
        print(f"flightstack fleet fly: rehearsed and passed in {record['run']} ({record['duration_s']} s)")
    options = FlyOptions(out=args.out, set_params=args.set_params, limit_s=args.limit_s,
                         realtime_priority=None if args.normal_priority else 50)  # fmt: skip
    code = fly(fleet, options, say=_stderr if args.json else print)
    report = args.out / "fleet_report.json"
    if args.json:
        print(report.read_text() if report.is_file() else json.dumps({"success": False, "exit_code": code}))
    return code


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _fleet_configs(args: argparse.Namespace, fleet) -> int:
    """Write every enabled vehicle's onboard config, for the companion computers of `remote` vehicles."""
    from .arguments import UsageError
    from .ground.flight import onboard_configs

    if fleet.ground_station.address is None:
        raise UsageError(args.file.name, "the fleet file gives no ground_station address for the drones to reach")
    configs = onboard_configs(
        fleet, control=fleet.ground_station.address, mesh=[(v.zenoh.listen, v.zenoh.connect) for v in fleet.enabled],
        log_dir=args.log_dir,
    )  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    for k, (vehicle, config) in enumerate(zip(fleet.enabled, configs, strict=True)):
        path = args.out / f"drone_{k}.json"
        config.write(path)
        print(f"vehicle {vehicle.id} ({vehicle.onboard}): drone {k}, {path}")
    print(f"  on each companion computer: flightstack onboard --config drone_<k>.json (logs into {args.log_dir})")
    return 0


def _fleet_command(args: argparse.Namespace, fleet) -> int:
    """status, land, estop [--kill]: 0 when every enabled vehicle answered (and confirmed), else 1."""
    import asyncio

    from .arguments import UsageError
    from .ground.fleet_ops import fleet_command, statuses_to_dict

    action = "kill" if args.action == "estop" and args.kill else args.action
    if action == "kill" and not args.yes:
        if not sys.stdin.isatty():
            raise UsageError("--kill", "cuts the motors in flight: confirm with --yes when not at a terminal")
        answer = input(f"Cut the motors of {len(fleet.enabled)} vehicles now? They fall. Type KILL: ")
        if answer.strip() != "KILL":
            print("not confirmed: nothing sent", file=sys.stderr)
            return 1
    progress = (lambda line: print(line, file=sys.stderr)) if args.json else print
    statuses = asyncio.run(fleet_command(fleet, action, timeout_s=args.timeout, progress=progress))
    if args.json:
        print(json.dumps(statuses_to_dict(statuses), indent=2))
    ok = all(s.reached and (action == "status" or s.confirmed) for s in statuses)
    return 0 if ok else 1


def _cmd_onboard(args: argparse.Namespace) -> int:
    from .onboard import onboard_main

    return onboard_main(args.config)


def build_parser() -> argparse.ArgumentParser:
    parser = a.CommandLineParser(prog="flightstack", description=__doc__)
    parser.add_argument("--version", action="version", version=f"flightstack {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    profile = sub.add_parser("profile", help="load, validate and show a vehicle profile")
    profile.add_argument("profile", nargs="?", default=DEFAULT_PROFILE, help="profile name or YAML path")
    profile.add_argument("--json", action="store_true", help="print every parameter in SI units as JSON")
    profile.set_defaults(func=_cmd_profile)
    fly = sub.add_parser("fly", help="fly a scenario: one onboard loop and Zenoh session per drone")
    fly.add_argument("--scenario", default="waypoints", help="shipped scenario name or YAML path")
    fly.add_argument("--backend", default="sim", choices=["sim"], help="vehicle backend: 'sim' (in-process simulator)")
    timing = fly.add_mutually_exclusive_group()
    timing.add_argument("--lockstep", action="store_true", help="simulated time, deterministic (the default)")
    timing.add_argument("--realtime", action="store_true", help="the world and the loops on the wall clock")
    fly.add_argument("--drones", type=a.count, help="swarm size (default: the scenario's)")
    fly.add_argument("--policy", type=a.policy, default="baseline", help=POLICY_CHOICES)
    fly.add_argument("--seed", type=a.seed, help="episode seed (default: the scenario's)")
    fly.add_argument("--duration-s", type=a.positive_seconds, help="episode length (default: the scenario's)")
    fly.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    fly.add_argument("--out", type=a.output_dir, help="run directory: drone_<i>.jsonl flight logs and metrics.json")
    fly.add_argument("--json", action="store_true", help="print the whole report as JSON")
    fly.set_defaults(func=_cmd_fly)
    bench = sub.add_parser(
        "bench",
        help="per-tick compute with 5 and 15 neighbours, neighbour-state age over Zenoh at 6 and 16 drones, "
        "loop jitter at 50 Hz",
    )
    bench.add_argument("--policy", help="exported ONNX policy (default: the shipped policies/swarm-v3)")
    bench.add_argument("--profile", default=DEFAULT_PROFILE, help="vehicle profile for the simulated sensor noise")
    bench.add_argument("--quick", action="store_true", help="1 s per measurement instead of 10 s")
    bench.add_argument("--duration", type=a.positive_seconds, help="seconds per measurement (overrides --quick)")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument(
        "--plot",
        type=a.output_file,
        help="also draw the wake-up lateness and age samples over time, with the host pauses",
    )
    bench.add_argument(
        "--no-host-probe",
        dest="host_probe",
        action="store_false",
        help="no host pause probe (flightstack.bench.hostprobe; by default every timing is also given without the "
        "samples a pause of the machine itself overlapped)",
    )
    bench.add_argument("--out", type=a.output_file, help="also write the JSON to this file")
    bench.add_argument("--realtime-priority", type=_realtime_priority, metavar="N", help=REALTIME_HELP)
    bench.set_defaults(func=_cmd_bench)
    hostcheck = sub.add_parser(
        "hostcheck",
        help="is this machine punctual enough for 50 Hz loops: its own pauses and how late empty loops wake "
        "(exits 1 when not)",
    )
    hostcheck.add_argument("--seconds", type=a.positive_seconds, default=10.0, help="how long to watch")
    hostcheck.add_argument("--json", action="store_true", help="print one JSON object")
    hostcheck.set_defaults(func=_cmd_hostcheck)
    demo = sub.add_parser(
        "demo",
        help="the main job: the demo mission (a narrow alley, a leader failure) on SITL vehicles, one onboard "
        "process per drone (MAVSDK + Zenoh); writes report.md; exits 1 when the mission fails",
    )
    demo.add_argument(
        "--out", type=a.output_dir, default="runs/demo", help="run directory (its earlier demo files are replaced)"
    )
    demo.add_argument("--short", action="store_true", help="CI form: 3 drones, a shorter route (under 90 s)")
    demo.add_argument("--scenario", default="demo", help="shipped scenario name or YAML path")
    demo.add_argument(
        "--policy",
        type=a.policy,
        help=f"{POLICY_CHOICES} (default: the shipped policies/swarm-v3; the baseline with --short)",
    )
    demo.add_argument("--seed", type=a.seed, help="scenario seed (default: the scenario's); draws the failure time")
    demo.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    demo.add_argument("--limit-s", type=a.positive_seconds, default=170.0, help="wall-clock limit of the whole run")
    demo.add_argument("--json", action="store_true", help="print the report as JSON (progress goes to stderr)")
    demo.add_argument(
        "--secure",
        action="store_true",
        help="generate swarm credentials into the run directory (keys/) and fly over mutual TLS with access control",
    )
    priority = demo.add_mutually_exclusive_group()
    priority.add_argument(
        "--realtime-priority",
        type=_realtime_priority,
        metavar="N",
        default=DEMO_REALTIME_PRIORITY,
        help=f"{REALTIME_HELP}; default {DEMO_REALTIME_PRIORITY}: the drones share this computer's CPUs",
    )
    priority.add_argument(
        "--normal-priority",
        dest="realtime_priority",
        action="store_const",
        const=None,
        help="run the control loops at normal priority",
    )
    demo.set_defaults(func=_cmd_demo)
    keys = sub.add_parser(
        "keys", help="swarm credentials: a CA, certificates for the drones and the ground station, access rules"
    )
    actions = keys.add_subparsers(dest="action", required=True, metavar="ACTION")
    init = actions.add_parser("init", help="make a new swarm folder (docs/security.md says where each file goes)")
    init.add_argument("--swarm", required=True, help="swarm name, as in the Zenoh keys (letters, digits, - and _)")
    init.add_argument("--drones", type=a.integer(1, 254), required=True, help="drones 0 .. N-1 get credentials")
    init.add_argument("--out", type=a.output_dir, required=True, help="the new swarm folder (must be empty)")
    add = actions.add_parser("add", help="credentials for one more drone, signed by the swarm's CA")
    revoke = actions.add_parser("revoke", help="take a drone out of the access rules")
    show = actions.add_parser("show", help="the swarm folder's manifest")
    for action in (add, revoke, show):
        action.add_argument("--dir", type=a.existing_dir, required=True, help="the swarm folder")
    for action in (add, revoke):
        action.add_argument("--drone", type=a.integer(0, 2**31 - 1), required=True, help="the drone's id")
    for action in (init, add, revoke, show):
        action.add_argument("--json", action="store_true", help="print the manifest as JSON")
    keys.set_defaults(func=_cmd_keys)
    fleet = sub.add_parser("fleet", help="a fleet of real vehicles: its fleet file (docs/fleet.md)")
    fleet_actions = fleet.add_subparsers(dest="action", required=True, metavar="ACTION")
    validate = fleet_actions.add_parser("validate", help="read and check a fleet file, and show what it resolves to")
    validate.add_argument("file", type=a.existing_file, help="the fleet file (YAML)")
    validate.add_argument("--json", action="store_true", help="print the resolved fleet as JSON")
    check = fleet_actions.add_parser(
        "check", help="preflight every enabled vehicle at once: a table of checks, then who may fly (exit 1: nobody)"
    )
    check.add_argument("file", type=a.existing_file, help="the fleet file (YAML)")
    check.add_argument("--set-params", action="store_true", help="set the PX4 parameters the file names first")
    check.add_argument(
        "--upload-geofence", action="store_true", help="upload the file's geofence to every vehicle first"
    )
    check.add_argument("--out", type=Path, help="also write the report here (JSON)")
    check.add_argument("--json", action="store_true", help="print the report as JSON (progress lines on stderr)")
    rehearse = fleet_actions.add_parser(
        "rehearse", help="fly the fleet file in SITL (declared starts, its parameters, mission and policy); record it"
    )
    rehearse.add_argument("file", type=a.existing_file, help="the fleet file (YAML)")
    rehearse.add_argument("--out", type=Path, default=Path("runs/rehearsal"), help="run directory (replaced)")
    rehearse.add_argument("--limit-s", type=a.number(1.0), default=170.0, help="wall-clock limit of the rehearsal")
    fly = fleet_actions.add_parser(
        "fly", help="preflight, geofence upload, staged take-off, the mission, the landing (a passed rehearsal first)"
    )
    fly.add_argument("file", type=a.existing_file, help="the fleet file (YAML)")
    fly.add_argument("--out", type=Path, default=Path("runs/fleet"), help="run directory (its earlier run replaced)")
    fly.add_argument("--set-params", action="store_true", help="set the file's PX4 parameters in preflight")
    fly.add_argument("--no-rehearsal", action="store_true", help="fly a file without a passed rehearsal (asks)")
    fly.add_argument("--yes", action="store_true", help="with --no-rehearsal: confirmed, do not ask")
    fly.add_argument("--limit-s", type=a.number(1.0), default=600.0, help="wall-clock limit of the whole flight")
    for each in (rehearse, fly):
        each.add_argument("--json", action="store_true", help="print the report as JSON (progress lines on stderr)")
        each.add_argument(
            "--normal-priority",
            action="store_true",
            help="the onboard loops here at normal priority (default: SCHED_FIFO 50)",
        )
    configs = fleet_actions.add_parser(
        "configs", help="write every enabled vehicle's onboard config (for the companion computers of remote ones)"
    )
    configs.add_argument("file", type=a.existing_file, help="the fleet file (YAML)")
    configs.add_argument("--out", type=a.output_dir, default=Path("fleet-configs"), help="where drone_<k>.json go")
    configs.add_argument(
        "--log-dir", type=Path, default=Path("/var/log/flightstack"), help="where the drones write their flight logs"
    )
    status = fleet_actions.add_parser("status", help="every vehicle's mode, arming, landed state, battery, position")
    land = fleet_actions.add_parser("land", help="land every vehicle now (through PX4, not the onboard processes)")
    estop = fleet_actions.add_parser("estop", help="land-now to every vehicle, repeated until each confirms")
    estop.add_argument("--kill", action="store_true", help="cut the motors instead (they fall); asks to confirm")
    estop.add_argument("--yes", action="store_true", help="with --kill: confirmed, do not ask")
    for each in (status, land, estop):
        each.add_argument("file", type=a.existing_file, help="the fleet file (YAML)")
        each.add_argument(
            "--timeout", type=a.number(0.1, 600), help="seconds per vehicle (default: preflight.timeout_s)"
        )
        each.add_argument("--json", action="store_true", help="print every vehicle's state as JSON")
    fleet.set_defaults(func=_cmd_fleet)
    onboard = sub.add_parser("onboard", help="one drone's onboard process (what `demo` starts per drone)")
    onboard.add_argument(
        "--config", type=a.existing_file, required=True, help="the drone's onboard config (drone_<i>.json)"
    )
    onboard.set_defaults(func=_cmd_onboard)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
