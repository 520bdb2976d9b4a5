"""`flightstack`: the drone-side command line. This release: inspect and validate vehicle profiles."""

from __future__ import annotations

import argparse
import json
import sys

from . import __version__
from .config import run_cli
from .profile import DEFAULT_PROFILE, load_profile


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flightstack", description=__doc__)
    parser.add_argument("--version", action="version", version=f"flightstack {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    profile = sub.add_parser("profile", help="load, validate and show a vehicle profile")
    profile.add_argument("profile", nargs="?", default=DEFAULT_PROFILE, help="profile name or YAML path")
    profile.add_argument("--json", action="store_true", help="print every parameter in SI units as JSON")
    profile.set_defaults(func=_cmd_profile)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
