"""What the observation and action specs share: exact number text and reading a spec back from an exported
policy's metadata (string entries under a prefix, a version, one entry per field, and the spec id)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import fields
from typing import Any


def number_text(value: float) -> str:
    """Shortest text that reads back as exactly `value` ("2" for 2.0, "0.1" for 0.1)."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def spec_from_metadata(
    cls: type,
    metadata: dict[str, str],
    *,
    prefix: str,
    version: str,
    what: str,
    error: type[ValueError],
    converters: Mapping[str, Callable[[str], Any]],
) -> tuple[Any, Callable[[str], str]]:
    """Build `cls` from `metadata`: the version must be `version`, every dataclass field must have an entry
    (converted by `converters`, str by default), and the stored spec id must match the rebuilt spec.

    Returns the spec and the entry reader, for checks of further entries. Errors are `error`, naming the key.
    """

    def entry(key: str) -> str:
        full = prefix + key
        if full not in metadata:
            raise error(f"{full}: missing from the metadata")
        value = metadata[full]
        if not isinstance(value, str):
            raise error(f"{full}: must be a string, got {type(value).__name__}")
        return value

    found = entry("version")
    if found != version:
        raise error(f"{prefix}version: unknown {what} version {found!r} (this stack knows {version!r})")
    values: dict[str, Any] = {}
    for spec_field in fields(cls):
        key = spec_field.name
        text = entry(key)
        try:
            values[key] = converters.get(key, str)(text)
        except ValueError:
            raise error(f"{prefix}{key}: malformed value {text!r}") from None
    try:
        spec = cls(**values)
    except error as exc:
        raise error(f"{prefix}{exc}") from None
    if entry("spec_id") != spec.spec_id:
        raise error(f"{prefix}spec_id: {entry('spec_id')!r} disagrees with the fields ({spec.spec_id!r})")
    return spec, entry
