"""Command-line argument types shared by `sim-bullet` and `flightstack`.

Each type refuses a bad value while the command line is parsed, before any work starts, with one line
that names the argument and what it allows (`sim-bullet sitl: error: argument --vehicles: must be an
integer in [1, 254], got '0'`), exit code 2. A check that needs two arguments at once, or a look inside a
folder, raises `UsageError` naming the argument (a malformed file: `ConfigError` naming the file and key),
which `flightstack.config.run_cli` turns into one line and exit code 2 as well.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

MAX_PORT = 65535
MAX_VEHICLES = 254
"""MAVLink system ids 1..254 (255 is the ground stations'); vehicle i has sysid i + 1."""


def error_line(prog: str, message: str) -> str:
    return f"{prog}: error: {message} (see {prog} --help)"


class CommandLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr, pointing to --help instead of printing the usage.

    Subparsers inherit the class, so every subcommand reports the same way."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, error_line(self.prog, message) + "\n")


class UsageError(ValueError):
    """Arguments that parse one by one but not together (a port range past 65535), or a value whose check
    needs more than its text (a run directory without its files); `run_cli` reports it in argparse's words."""

    def __init__(self, argument: str, message: str) -> None:
        self.argument = argument
        super().__init__(f"argument {argument}: {message}")


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is not None and hi is not None and not lo_open:
        return f"in [{lo}, {hi}]"
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo}")
    if hi is not None:
        parts.append(f"<= {hi}")
    return " and ".join(parts)


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: a whole number in [lo, hi] (either bound optional)."""
    allowed = " ".join(filter(None, ["an integer", _range_text(lo, hi, False)]))

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}")
        return value

    return parse


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number in the range (lo excluded when `lo_open`)."""
    allowed = " ".join(filter(None, ["a finite number", _range_text(lo, hi, lo_open)]))

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}") from None
        below = lo is not None and (value <= lo if lo_open else value < lo)
        if not math.isfinite(value) or below or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}")
        return value

    return parse


seed = integer(0, 2**32 - 1)
"""A random seed: non-negative (numpy refuses others), 32 bits so that seed + episode stays a valid seed."""
positive_seconds = number(0.0, lo_open=True)
count = integer(1)
port = integer(1, MAX_PORT)
port_or_zero = integer(0, MAX_PORT)
vehicles = integer(1, MAX_VEHICLES)


def existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is {'a directory' if path.is_dir() else 'no such file'}")
    return path


def existing_dir(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is {'a file' if path.exists() else 'no such directory'}")
    return path


def _writable_ancestor(path: Path, text: str) -> None:
    """The nearest existing folder above `path` must be a directory this process can write into."""
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} cannot be created: {str(ancestor)!r} is a file")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text!r} cannot be created: {str(ancestor)!r} is not writable")


def output_dir(text: str) -> Path:
    """A directory the command may create (with its parents) or write into."""
    path = Path(text)
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a file, not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{text!r} is not writable")
        return path
    _writable_ancestor(path, text)
    return path


def output_file(text: str) -> Path:
    """A file the command may write, in a directory that already exists."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    if not path.absolute().parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no such directory {str(path.absolute().parent)!r}")
    if not os.access(path if path.exists() else path.absolute().parent, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r} is not writable")
    return path


def output_path(text: str) -> Path:
    """A file the command may write, creating the directories above it."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    _writable_ancestor(path, text)
    return path


def policy(text: str) -> str:
    """A policy argument: a flocking variant's name, or an ONNX policy file the runtime opens
    (`flightstack.policy_runtime.check_policy`); kept as typed."""
    from .config import ConfigError
    from .policy_runtime import check_policy

    try:
        check_policy(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc.reason}") from None
    return text


def policy_file(text: str) -> Path:
    """An exported ONNX policy file the runtime opens (no flocking variant's name)."""
    return Path(policy(str(existing_file(text))))


def host(text: str) -> str:
    """An IP address, or a host name this machine resolves."""
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    try:
        socket.getaddrinfo(text, None, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        reason = f"{text!r} is neither an IP address nor a host name that resolves ({exc})"
        raise argparse.ArgumentTypeError(reason) from None
    return text
