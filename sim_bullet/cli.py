"""`sim-bullet`: fly, bench and render from the command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from flightstack import arguments
from flightstack.arguments import UsageError
from flightstack.baseline import FLOCKING_VARIANTS
from flightstack.config import ConfigError, parse_overrides, run_cli
from flightstack.policy_runtime import POLICY_CHOICES
from flightstack.scenario import load_scenario, shipped_scenarios


def _cmd_fly(args: argparse.Namespace) -> int:
    from .fly import fly

    scenario = load_scenario(args.scenario, **parse_overrides(args.set))
    out = Path(args.out) if args.out else Path("runs") / f"fly-{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    summary = fly(scenario, out, seed=args.seed, duration_s=args.duration, gif=not args.no_gif)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        m = summary["metrics"]
        print(
            f"{scenario.name}: {'success' if summary['success'] else 'FAILED'}; "
            f"lost {m['drones_lost']}/{m['drones']}, collisions {m['collisions']}, "
            f"alley passage {m.get('alley_passage_fraction', 'n/a')}, written to {out}"
        )
    return 0 if summary["success"] else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    result = run_bench(quick=args.quick)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for row in result["configs"]:
            print(
                f"{row['drones_per_area']:>3} x {row['areas']:<3} {row['agent_steps_per_s']:>10,.0f} agent steps/s  "
                f"peak RSS {row['peak_rss_mb']:.0f} MB"
            )
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    run = args.run
    if not (run / "flight.npz").is_file():
        raise UsageError("run", f"{str(run)!r} holds no flight.npz: not a run directory written by fly")
    scenario = load_scenario(run / "scenario.yaml")
    if args.area >= scenario.areas:
        raise UsageError("--area", f"the run has {scenario.areas} area(s): must be in [0, {scenario.areas - 1}]")
    from .geometry import FlightRecord
    from .render import render_gif, render_trajectories_png
    from .sim import SwarmSim

    with SwarmSim(scenario) as sim:  # rebuilds the layouts from the recorded scenario and its seed
        layouts = sim.layouts
    record = FlightRecord.load_npz(run / "flight.npz", layouts)
    render_trajectories_png(record, run / "trajectories.png", area=args.area)
    render_gif(record, run / "flight.gif", area=args.area)
    print(f"wrote {run / 'trajectories.png'} and {run / 'flight.gif'}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .eval import HEADLINE, evaluate, markdown_table

    report = evaluate(
        args.policy, args.scenario, args.episodes, seed=args.seed, overrides=parse_overrides(args.set), out_dir=args.out
    )
    if args.json:
        print(json.dumps({k: v for k, v in report.items() if k != "per_episode"}, indent=2))
    else:
        print(f"{report['scenario']} / {report['policy']}, {report['episodes']} episodes")
        print(markdown_table(report["metrics"], HEADLINE))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import signal

    from .train import load_train_config, train

    # Ctrl-C, and SIGTERM from a launcher, end a run with its checkpoint and final policy saved. Installed
    # explicitly: a run started with `nohup ... &` inherits SIGINT ignored, and Python then leaves it so.
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.default_int_handler)
    if args.resume is None and args.config is None:
        raise UsageError("--config", "required unless --resume names a run to continue")
    if args.resume is not None and args.out is not None:
        raise UsageError("--out", "not with --resume: a resumed run continues in its own directory")
    if args.resume:
        run = args.resume
        if not (run / "config.yaml").is_file():
            raise UsageError("--resume", f"{str(run)!r} holds no config.yaml: not a training run directory")
        config = load_train_config(args.config or run / "config.yaml", **parse_overrides(args.set))
    else:
        config = load_train_config(args.config, **parse_overrides(args.set))
        run = args.out
    try:
        run = train(config, run, resume=bool(args.resume))
    except KeyboardInterrupt:
        print("sim-bullet train: interrupted; once PPO has started, the run keeps its checkpoint and final.zip",
              file=sys.stderr)  # fmt: skip
        return 130
    print(f"policy: {run / 'final.zip'}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    import zipfile

    from .export import ExportError, export, run_dir_of

    if not zipfile.is_zipfile(args.model):
        raise UsageError("model", f"{str(args.model)!r} is not a Stable-Baselines3 model (.zip)")
    run = run_dir_of(args.model)
    for name in ("config.json", "config.yaml"):
        if not (run / name).is_file():
            raise UsageError("model", f"{str(args.model)!r} is not in a training run directory (no {run / name})")
    try:
        result = export(args.model, args.out)
    except ExportError as exc:
        print(f"sim-bullet export: refused: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in result.items() if k != "metadata"}, indent=2))
    return 0


def _saved_evaluation(path: Path) -> dict:
    """A card's evaluation.json, checked for what `write_card` reads from it."""
    try:
        evaluation = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(path, "", f"not a JSON file ({exc})") from exc
    if not isinstance(evaluation, dict):
        raise ConfigError(path, "", f"top level must be a mapping, got {type(evaluation).__name__}")
    for key in ("policy", "baseline", "episodes"):
        if key not in evaluation:
            raise ConfigError(path, key, "required key is missing (not an evaluation.json written by card)")
    return evaluation


def _cmd_card(args: argparse.Namespace) -> int:
    from .model_card import write_card

    for name in ("config.json", "config.yaml", "checkpoints/state.json"):
        if not (args.run / name).is_file():
            raise UsageError("run", f"{str(args.run)!r} holds no {name}: not a training run directory")
    evaluation = _saved_evaluation(args.from_evaluation) if args.from_evaluation else None
    card = write_card(args.run, args.policy, args.out, args.episodes, args.teacher, args.workers, evaluation)
    print(f"wrote {card}")
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    for name in shipped_scenarios():
        scenario = load_scenario(name)
        print(
            f"{name:<16} {scenario.swarm.drones} drones, {scenario.areas} area(s), "
            f"{scenario.arena.size_m[0]:g} x {scenario.arena.size_m[1]:g} m: {scenario.description.strip()}"
        )
    return 0


def _check_home(home: list[float]) -> None:
    lat, lon, _ = home
    if not -90.0 <= lat <= 90.0:
        raise UsageError("--home", f"latitude must be in [-90, 90] degrees, got {lat:g}")
    if not -180.0 <= lon <= 180.0:
        raise UsageError("--home", f"longitude must be in [-180, 180] degrees, got {lon:g}")


def _check_port_range(argument: str, base: int, vehicles: int) -> None:
    """Vehicle i uses port base + i: the last one must still be a port."""
    if base and base + vehicles - 1 > arguments.MAX_PORT:
        raise UsageError(
            argument, f"{base} + {vehicles} vehicles needs ports up to {base + vehicles - 1} > {arguments.MAX_PORT}"
        )


def _cmd_px4_sim(args: argparse.Namespace) -> int:
    from .sitl.px4_sim import GeoReference, serve_px4

    for given, flag, why in (
        (args.param, "--param", "PX4 itself holds its parameters"),
        (args.out, "--out", "the external-simulator interface records no flight"),
        (args.lockstep, "--lockstep", "lockstep is the default there; --realtime runs it free"),
        (args.signing_keys, "--signing-keys", "PX4 itself signs its MAVLink (MAV_SIGN_CFG, SETUP_SIGNING)"),
    ):
        if given:
            raise UsageError(flag, f"not with --px4-sim: {why}")
    _check_port_range("--px4-port", args.px4_port, args.vehicles)

    def listening(ports: list[int]) -> None:
        if not args.json:
            mode = "free-running" if args.realtime else "lockstep"
            print(f"px4-sim: {len(ports)} vehicle(s) waiting for PX4 on TCP {args.host}:{ports[0]}..{ports[-1]}, "
                  f"{mode}; Ctrl-C stops", flush=True)  # fmt: skip

    summary = serve_px4(
        args.scenario,
        drones=args.vehicles,
        port_base=args.px4_port,
        host=args.host,
        lockstep=not args.realtime,
        real_time_factor=args.speed or 1.0,
        geo=GeoReference(lat_deg=args.home[0], lon_deg=args.home[1], alt_m=args.home[2]),
        seed=args.seed,
        max_wall_s=args.duration,  # in lockstep world time stands still until PX4 answers
        on_listening=listening,
        **parse_overrides(args.set),
    )
    print(json.dumps(summary, indent=2) if args.json else f"served {summary}")
    return 0


def _signing_keys(folder: Path, vehicles: int) -> dict[int, bytes]:
    """Vehicle i's MAVLink signing key from a swarm's credentials folder (drone_<i>/mavlink.key)."""
    from flightstack.signing import read_key

    keys = {}
    for i in range(vehicles):
        path = folder / f"drone_{i}" / "mavlink.key"
        try:
            keys[i] = read_key(path)
        except (OSError, ValueError) as exc:
            raise UsageError("--signing-keys", f"no usable key for vehicle {i}: {exc}") from None
    return keys


def _spawn(points: list[str] | None, vehicles: int, scenario) -> tuple[tuple[float, float], ...] | None:
    """`--spawn E,N ...`: one start per vehicle, inside the arena."""
    if points is None:
        return None
    if len(points) != vehicles:
        raise UsageError("--spawn", f"needs one EAST,NORTH per vehicle ({vehicles}), got {len(points)}")
    half_x, half_y = scenario.arena.size_m[0] / 2, scenario.arena.size_m[1] / 2
    starts = []
    for text in points:
        parts = text.split(",")
        try:
            east, north = (float(v) for v in parts)
        except ValueError:
            raise UsageError("--spawn", f"{text!r} is not EAST,NORTH (metres)") from None
        if not (abs(east) < half_x and abs(north) < half_y):
            raise UsageError("--spawn", f"{text!r} lies outside the {2 * half_x:g} x {2 * half_y:g} m arena")
        starts.append((east, north))
    return tuple(starts)


def _gcs_ports(args: argparse.Namespace) -> tuple[int, ...]:
    _check_port_range("--gcs-port-base", args.gcs_port_base, args.vehicles)
    return tuple(args.gcs_port_base + i for i in range(args.vehicles))


def _battery_soc(text: str | None, vehicles: int) -> tuple[float, ...] | None:
    """`--battery-soc 1.0,0.1,...`: each vehicle's starting charge (one value: every vehicle's)."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError("--battery-soc", f"{text!r} is not a comma-separated list of fractions") from None
    if len(values) == 1:
        values *= vehicles
    if len(values) != vehicles or not all(0.0 <= v <= 1.0 for v in values):
        raise UsageError("--battery-soc", f"needs one fraction in [0, 1] per vehicle ({vehicles}), got {text!r}")
    return tuple(values)


def _cmd_sitl(args: argparse.Namespace) -> int:
    _check_home(args.home)
    if args.px4_sim:
        return _cmd_px4_sim(args)
    if args.speed is not None and not args.lockstep:
        raise UsageError("--speed", "only with --lockstep: in real time the world runs at the wall clock's rate")
    _check_port_range("--offboard-port", args.offboard_port, args.vehicles)
    overrides = parse_overrides(args.set)
    for key, instead in (
        ("swarm.drones", "--vehicles sets the swarm's size"),
        ("areas", "the vehicles share one area"),
    ):
        if key in overrides:
            raise UsageError("--set", f"{key} is not a SITL override: {instead}")
    scenario = load_scenario(args.scenario, **overrides, **{"swarm.drones": args.vehicles, "areas": 1})
    from flightstack.profile import load_profile

    from .sitl import GeoOrigin, SitlConfig, run_sitl
    from .sitl.params import check_overrides, default_params

    params = check_overrides(
        default_params(load_profile(scenario.profile), 1), parse_overrides(args.param, "--param"), "--param"
    )
    config = SitlConfig(
        vehicles=args.vehicles,
        scenario=scenario,
        lockstep=args.lockstep,
        speed=args.speed or 1.0,
        host=args.host,
        offboard_port_base=args.offboard_port,
        gcs_port=None if args.gcs_port_base else args.gcs_port or None,
        gcs_ports=_gcs_ports(args) if args.gcs_port_base else None,
        origin=GeoOrigin(args.home[0], args.home[1], args.home[2]),
        params=params,
        seed=args.seed,
        signing_keys=_signing_keys(args.signing_keys, args.vehicles) if args.signing_keys else None,
        spawn_m=_spawn(args.spawn, args.vehicles, scenario),
        battery_soc=_battery_soc(args.battery_soc, args.vehicles),
    )
    if not args.json:
        gcs = f", GCS link to {config.gcs_port}" if config.gcs_port else ""
        if config.gcs_ports:
            gcs = f", GCS links to {config.gcs_ports[0]}..{config.gcs_ports[-1]}"
        print(
            f"sitl: {config.vehicles} vehicle(s), sysid 1..{config.vehicles}, offboard links to "
            f"{config.host}:{config.offboard_port_base}..{config.offboard_port_base + config.vehicles - 1}{gcs}, "
            f"{'lockstep x' + format(config.speed, 'g') if config.lockstep else 'realtime'}; Ctrl-C stops",
            flush=True,
        )
        signing = "on (MAVLink 2, keys from " + str(args.signing_keys) + ")" if args.signing_keys else "off"
        print(f"sitl: protections: link peer only, ground-station sysids only, heartbeat locked; signing {signing}")
    summary = run_sitl(config, duration_s=args.duration, out_dir=args.out)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"served {summary['sim_time_s']} s of simulated time ({summary['ticks']} ticks)")
        for v in summary["vehicles"]:
            print(f"sysid {v['sysid']}: {v['mode']}, armed {v['armed']}, at {v['position_m']} m")
    return 0


def build_parser() -> argparse.ArgumentParser:
    a = arguments
    parser = a.CommandLineParser(prog="sim-bullet", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    set_help = "override a scenario key (dotted), e.g. --set swarm.drones=8; the value is read as YAML"

    fly = sub.add_parser("fly", help="fly a scenario with scripted guidance; writes GIF, PNG and JSON")
    fly.add_argument("--scenario", default="narrow_alley", help="shipped scenario name or YAML path")
    fly.add_argument("--out", type=a.output_dir, help="run directory (default runs/fly-<scenario>-<time>)")
    fly.add_argument("--seed", type=a.seed, help="override the scenario's seed")
    fly.add_argument("--duration", type=a.positive_seconds, help="seconds to fly (default: the scenario's episode_s)")
    fly.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    fly.add_argument("--no-gif", action="store_true", help="skip the animation")
    fly.add_argument("--json", action="store_true", help="print the summary as JSON")
    fly.set_defaults(func=_cmd_fly)

    bench = sub.add_parser("bench", help="simulator throughput (agent steps/s, peak RSS) for 8, 64 and 256 drones")
    bench.add_argument("--quick", action="store_true", help="4 s per configuration instead of 20 s")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--out", type=a.output_file, help="also write the JSON to this file")
    bench.set_defaults(func=_cmd_bench)

    render = sub.add_parser("render", help="re-render the GIF and PNG of a run directory written by fly")
    render.add_argument("run", type=a.existing_dir, help="run directory holding flight.npz and scenario.yaml")
    render.add_argument("--area", type=a.integer(0), default=0, help="which training area of the run to draw")
    render.set_defaults(func=_cmd_render)

    evaluate = sub.add_parser("eval", help="fly a policy for N episodes; metrics with 95 %% intervals")
    evaluate.add_argument("--policy", type=a.policy, default="baseline", help=POLICY_CHOICES)
    evaluate.add_argument("--scenario", default="formation", help="shipped scenario name or YAML path")
    evaluate.add_argument("--episodes", type=a.count, default=20, help="how many episodes (at least 1)")
    evaluate.add_argument(
        "--seed", type=a.seed, default=1_000_003, help="first evaluation seed (never used in training)"
    )
    evaluate.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    evaluate.add_argument("--out", type=a.output_dir, help="also write eval.json and eval.md into this directory")
    evaluate.add_argument("--json", action="store_true", help="print the summary as JSON")
    evaluate.set_defaults(func=_cmd_eval)

    training = sub.add_parser("train", help="train the shared swarm policy with PPO through the curriculum")
    training.add_argument(
        "--config",
        type=a.existing_file,
        help="training config YAML (e.g. sim_bullet/configs/ppo_curriculum.yaml); with --resume: instead of the "
        "run's own",
    )
    training.add_argument("--out", type=a.output_dir, help="run directory (default runs/train-<name>-<time>)")
    training.add_argument(
        "--resume", type=a.existing_dir, help="continue the run in this directory from its latest checkpoint"
    )
    training.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (dotted)"
    )
    training.set_defaults(func=_cmd_train)

    exporting = sub.add_parser("export", help="export a trained policy to ONNX (parity-checked against torch)")
    exporting.add_argument("model", type=a.existing_file, help="a run's final.zip or checkpoints/latest.zip")
    exporting.add_argument("--out", type=a.output_path, required=True, help="the .onnx file to write")
    exporting.set_defaults(func=_cmd_export)

    card = sub.add_parser("card", help="evaluate a policy and the baseline everywhere; write its model card")
    card.add_argument("run", type=a.existing_dir, help="the training run directory")
    card.add_argument("--policy", type=a.policy_file, required=True, help="the exported .onnx policy")
    card.add_argument("--out", type=a.output_dir, required=True, help="directory to ship into, e.g. policies/NAME")
    card.add_argument("--episodes", type=a.count, default=100, help="episodes per scenario (at least 1)")
    card.add_argument(
        "--teacher",
        choices=sorted(FLOCKING_VARIANTS),
        help="also evaluate this imitation teacher (e.g. 'chain') and show its rows",
    )
    card.add_argument("--workers", type=a.count, default=1, help="evaluations run at a time (processes)")
    card.add_argument(
        "--from-evaluation",
        type=a.existing_file,
        help="write the card from this evaluation.json instead of flying",
    )
    card.set_defaults(func=_cmd_card)

    sitl = sub.add_parser("sitl", help="PX4-style SITL vehicles speaking MAVLink 2, for MAVSDK and ground stations")
    sitl.add_argument("--vehicles", type=a.vehicles, default=1, help=f"vehicle i has sysid i+1 (1 to {a.MAX_VEHICLES})")
    sitl.add_argument("--scenario", default="formation", help="shipped scenario name or YAML path (arena, spawn)")
    clock = sitl.add_mutually_exclusive_group()
    clock.add_argument("--realtime", action="store_true", help="step the world at wall-clock rate (default)")
    clock.add_argument(
        "--lockstep", action="store_true", help="step the world only when told (here: at --speed x wall clock)"
    )
    sitl.add_argument(
        "--speed",
        type=a.number(0.0, lo_open=True),
        help="--lockstep or --px4-sim: simulated seconds per wall second (default 1)",
    )
    sitl.add_argument("--host", type=a.host, default="127.0.0.1", help="address the vehicles send to")
    sitl.add_argument("--offboard-port", type=a.port, default=14540, help="vehicle i sends its offboard link here + i")
    sitl.add_argument("--gcs-port", type=a.port_or_zero, default=14550, help="every vehicle's GCS link (0: none)")
    sitl.add_argument(
        "--gcs-port-base",
        type=a.port_or_zero,
        default=0,
        metavar="PORT",
        help="instead: vehicle i's GCS link to PORT + i, a link per vehicle as a telemetry radio each gives",
    )
    sitl.add_argument(
        "--battery-soc", metavar="SOC[,SOC...]", help="each vehicle's starting charge, 0..1 (one value: all)"
    )
    sitl.add_argument(
        "--signing-keys",
        type=a.existing_dir,
        help="a swarm's credentials folder (flightstack keys init): MAVLink 2 signing on, vehicle i with "
        "drone_<i>/mavlink.key; unsigned, wrongly signed and replayed frames are refused",
    )
    sitl.add_argument(
        "--home",
        type=a.number(),
        nargs=3,
        default=(47.397742, 8.545594, 488.0),
        metavar=("LAT", "LON", "ALT"),
        help="where the arena origin lies (degrees, degrees, m AMSL)",
    )
    sitl.add_argument(
        "--param", action="append", default=[], metavar="NAME=VALUE", help="PX4 parameter default (within its range)"
    )
    sitl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    sitl.add_argument("--seed", type=a.seed, help="override the scenario's seed")
    sitl.add_argument(
        "--spawn",
        action="append",
        metavar="EAST,NORTH",
        help="a vehicle's start (m, world ENU) instead of the scenario's, once per vehicle in order "
        "(--spawn=-4,-1 for a negative east)",
    )
    sitl.add_argument(
        "--duration",
        type=a.positive_seconds,
        help="serve this many seconds, then exit (default: until Ctrl-C)",
    )
    sitl.add_argument(
        "--out", type=a.output_dir, help="on exit, write the ground truth here: flight.npz, metrics.json, PNG, GIF"
    )
    sitl.add_argument(
        "--px4-sim",
        action="store_true",
        help="instead of MAVLink vehicles, serve PX4's external-simulator interface (HIL_SENSOR/HIL_GPS in, "
        "HIL_ACTUATOR_CONTROLS out) on TCP --px4-port + i for a real PX4 SITL binary",
    )
    sitl.add_argument(
        "--px4-port", type=a.port_or_zero, default=4560, help="--px4-sim: vehicle i listens on this + i (0: any)"
    )
    sitl.add_argument("--json", action="store_true", help="print the final summary as JSON")
    sitl.set_defaults(func=_cmd_sitl)

    scenarios = sub.add_parser("scenarios", help="list the shipped scenarios")
    scenarios.set_defaults(func=_cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
