"""Typed, validated reading of YAML configuration (vehicle profiles, scenarios, curricula).

Every error names the file and the dotted key that is wrong, and what was allowed, so that a typo in a
YAML file is found at load time and never becomes a silently different run.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

_MISSING = object()


class ConfigError(ValueError):
    """A configuration file is malformed: carries the file, the key and the reason."""

    def __init__(self, source: str | Path, key: str, message: str) -> None:
        self.source = str(source)
        self.key = key or "<top level>"
        self.reason = message
        super().__init__(f"{self.source}: {self.key}: {message}")


def load_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML file whose top level must be a mapping."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read file ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not a text file (byte {exc.start} is not UTF-8)") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(path, "", f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from exc
    if not isinstance(data, dict):
        raise ConfigError(path, "", f"top level must be a mapping, got {type(data).__name__}")
    return data


class Section:
    """One mapping of a configuration file being read.

    Each accessor checks type and range and records the key as used; `finish()` then rejects keys
    nobody asked for, which catches misspelt options.
    """

    def __init__(self, data: Any, source: str | Path, path: str = "") -> None:
        self.source = str(source)
        self.path = path
        if not isinstance(data, dict):
            raise ConfigError(self.source, path, f"must be a mapping, got {type(data).__name__}")
        self.data: dict[str, Any] = data
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(self.source, self.key(name), message)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self._used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "required key is missing")
            return default
        return self.data[name]

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        integer: bool = False,
    ) -> Any:
        value = self.raw(name, default)
        return check_number(value, self.source, self.key(name), lo=lo, hi=hi, lo_open=lo_open, integer=integer)

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false, got {value!r}")
        return value

    def string(self, name: str, default: Any = _MISSING, *, choices: Sequence[str] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {list(choices)}, got {value!r}")
        return value

    def vector(
        self,
        name: str,
        length: int,
        default: Any = _MISSING,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> Any:  # a tuple of `length` floats: Any, so that it fills a fixed-length tuple field
        value = self.raw(name, default)
        return check_vector(value, length, self.source, self.key(name), lo=lo, hi=hi, lo_open=lo_open)

    def section(self, name: str, default: Any = _MISSING) -> Section:
        value = self.raw(name, default)
        return Section(value, self.source, self.key(name))

    def sections(self, name: str, default: Any = _MISSING) -> list[Section]:
        value = self.raw(name, default)
        if not isinstance(value, list):
            raise self.error(name, f"must be a list, got {type(value).__name__}")
        return [Section(item, self.source, f"{self.key(name)}[{i}]") for i, item in enumerate(value)]

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (allowed: {sorted(self._used)})")


def check_number(
    value: Any,
    source: str,
    key: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    integer: bool = False,
) -> Any:
    """Validate one number; ints are accepted where floats are expected, bools never."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(source, key, f"must be a number, got {value!r}")
    if integer and not isinstance(value, int):
        raise ConfigError(source, key, f"must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(source, key, f"must be finite, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(source, key, f"must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(source, key, f"must be <= {hi}, got {value!r}")
    return value if integer else float(value)


def check_vector(
    value: Any,
    length: int,
    source: str,
    key: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> Any:  # a tuple of `length` floats: Any, so that it fills a fixed-length tuple field
    if not isinstance(value, list | tuple) or len(value) != length:
        raise ConfigError(source, key, f"must be a list of {length} numbers, got {value!r}")
    return tuple(check_number(v, source, f"{key}[{i}]", lo=lo, hi=hi, lo_open=lo_open) for i, v in enumerate(value))


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any], source: str | Path) -> dict[str, Any]:
    """A copy of `data` with dotted keys (`"swarm.drones"`) set to new values, creating mappings on the way."""
    data = copy.deepcopy(data)
    for dotted, value in overrides.items():
        node = data
        parts = dotted.split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(source, dotted, f"override: {part!r} is not a mapping")
            node = child
        node[parts[-1]] = value
    return data


def parse_overrides(pairs: Sequence[str], argument: str = "--set") -> dict[str, Any]:
    """Command-line `KEY=VALUE` pairs (`--set swarm.drones=8`) as the mapping `apply_overrides` takes.

    The value is read as YAML, so numbers, booleans and lists arrive typed (`8`, `true`, `[1, 2]`); the key
    is a dotted path of non-empty parts. A later pair for the same key wins. Every refusal names `argument`
    and the pair."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep:
            raise ConfigError(argument, pair, "expected key=value")
        if not key:
            raise ConfigError(argument, pair, "empty key: expected key=value")
        if any(not part.strip() for part in key.split(".")):
            raise ConfigError(argument, pair, f"key {key!r} has an empty part between dots")
        try:
            out[key] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            reason = getattr(exc, "problem", exc)
            raise ConfigError(argument, key, f"value {value!r} is not valid YAML ({reason})") from exc
    return out


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, run the chosen subcommand (`func` default), and turn a ConfigError or a UsageError (a bad
    command line found after parsing) into one line on stderr and exit code 2."""
    from .arguments import UsageError, error_line

    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        command = getattr(args, "command", None)
        print(error_line(f"{parser.prog} {command}" if command else parser.prog, str(exc)), file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"{parser.prog}: configuration error: {exc}", file=sys.stderr)
        return 2
