"""The swarm policy's action: values in [-1, 1] mapped by one function to a world ENU velocity setpoint.

The policy acts in its heading frame (the frame its observation is in), so the mapping rotates the
horizontal command by the drone's estimated yaw. What comes out is what MAVSDK offboard sends (after the
ENU-to-NED conversion at the MAVLink edge) and what the simulated low-level controller tracks.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np

from .specs import number_text, spec_from_metadata

ACTION_VERSION = "swarm-act-v1"
METADATA_PREFIX = "action."
_FLOAT_FIELDS = ("max_speed_xy_m_s", "max_speed_z_m_s")


class ActionSpecError(ValueError):
    """An action spec or its metadata is malformed: the message names the field."""


@dataclass(frozen=True)
class ActionSpec:
    """What the policy's action values mean."""

    dims: int = 2
    """2: a horizontal velocity (x, y in the heading frame), altitude held elsewhere; 3: plus vertical speed."""
    max_speed_xy_m_s: float = 1.0
    """Horizontal speed at full action; the horizontal command's norm never exceeds it."""
    max_speed_z_m_s: float = 0.5
    """Vertical speed at full action (dims 3)."""

    def __post_init__(self) -> None:
        if isinstance(self.dims, bool):
            raise ActionSpecError(f"dims: must be 2 or 3, got {self.dims!r}")
        try:
            dims = operator.index(self.dims)
        except TypeError:
            raise ActionSpecError(f"dims: must be 2 or 3, got {self.dims!r}") from None
        if dims not in (2, 3):
            raise ActionSpecError(f"dims: must be 2 or 3, got {dims}")
        object.__setattr__(self, "dims", dims)
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise ActionSpecError(f"{name}: must be a number, got {value!r}")
            value = float(value)
            if not (math.isfinite(value) and value > 0.0):
                raise ActionSpecError(f"{name}: must be finite and > 0, got {value}")
            object.__setattr__(self, name, value)

    @property
    def size(self) -> int:
        return self.dims

    @property
    def spec_id(self) -> str:
        """Changes whenever the meaning of an action value changes; numbers are written exactly."""
        return (
            f"{ACTION_VERSION}/D{self.dims}/xy{number_text(self.max_speed_xy_m_s)}/z{number_text(self.max_speed_z_m_s)}"
        )

    def to_metadata(self) -> dict[str, str]:
        """String entries for an exported policy's metadata (ONNX metadata_props), keys under METADATA_PREFIX."""
        entries = {
            "spec_id": self.spec_id,
            "version": ACTION_VERSION,
            "dims": str(self.dims),
            "max_speed_xy_m_s": repr(self.max_speed_xy_m_s),
            "max_speed_z_m_s": repr(self.max_speed_z_m_s),
        }
        return {METADATA_PREFIX + key: value for key, value in entries.items()}

    @classmethod
    def from_metadata(cls, metadata: dict[str, str]) -> ActionSpec:
        """The spec `to_metadata` wrote. Other keys are ignored; an unknown version, a missing or malformed
        entry, or a spec id that disagrees with the fields raises ActionSpecError naming the key."""

        converters = {name: (float if name in _FLOAT_FIELDS else int) for name in ("dims", *_FLOAT_FIELDS)}
        spec, _ = spec_from_metadata(
            cls,
            metadata,
            prefix=METADATA_PREFIX,
            version=ACTION_VERSION,
            what="action",
            error=ActionSpecError,
            converters=converters,
        )
        return spec


def _finite_rows(name: str, values: np.ndarray, vector: bool) -> None:
    bad = ~np.isfinite(values)
    if vector:
        bad = bad.any(axis=-1)
    count = int(np.count_nonzero(bad))
    if count:
        raise ValueError(f"{name}: {count} of {bad.size} rows are not finite")


def _yaw_for(yaw_rad: np.ndarray | float, lead: tuple[int, ...]) -> np.ndarray:
    yaw = np.asarray(yaw_rad, dtype=float)
    try:
        yaw = np.broadcast_to(yaw, lead)
    except ValueError:
        raise ValueError(f"yaw_rad: shape {yaw.shape} does not fit the leading shape {lead}") from None
    _finite_rows("yaw_rad", yaw, vector=False)
    return yaw


def action_to_velocity(spec: ActionSpec, action: np.ndarray, yaw_rad: np.ndarray | float) -> np.ndarray:
    """World ENU velocity setpoints (..., 3) in m/s for actions (..., dims) of drones with yaws (...).

    Components are clipped to [-1, 1]; the horizontal part, scaled by max_speed_xy and limited to that
    norm, is rotated from the heading frame into the world by yaw; z is action z times max_speed_z (dims 3)
    or 0. Non-finite actions raise ValueError saying how many rows are bad."""
    action = np.asarray(action, dtype=float)
    if action.ndim < 1 or action.shape[-1] != spec.dims:
        raise ValueError(f"action: last axis must be {spec.dims}, got shape {action.shape}")
    if action.ndim == 1 and np.ndim(yaw_rad) == 0:
        return _one_velocity(spec, action.tolist(), float(yaw_rad))
    _finite_rows("action", action, vector=True)
    yaw = _yaw_for(yaw_rad, action.shape[:-1])
    clipped = np.clip(action, -1.0, 1.0)
    horizontal = clipped[..., :2] / np.maximum(np.linalg.norm(clipped[..., :2], axis=-1, keepdims=True), 1.0)
    horizontal = horizontal * spec.max_speed_xy_m_s
    cos, sin = np.cos(yaw), np.sin(yaw)
    east = cos * horizontal[..., 0] - sin * horizontal[..., 1]
    north = sin * horizontal[..., 0] + cos * horizontal[..., 1]
    up = clipped[..., 2] * spec.max_speed_z_m_s if spec.dims == 3 else np.zeros_like(east)
    return np.stack([east, north, up], axis=-1)


def _one_velocity(spec: ActionSpec, action: list[float], yaw: float) -> np.ndarray:
    """`action_to_velocity` of one drone (the onboard loop's case), the same operations in the same order on
    Python floats: a tenth of the array path's cost."""
    if not all(math.isfinite(a) for a in action):
        raise ValueError("action: 1 of 1 rows are not finite")
    if not math.isfinite(yaw):
        raise ValueError("yaw_rad: 1 of 1 rows are not finite")
    clipped = [min(max(a, -1.0), 1.0) for a in action]
    norm = max(math.sqrt(clipped[0] * clipped[0] + clipped[1] * clipped[1]), 1.0)
    forward = clipped[0] / norm * spec.max_speed_xy_m_s
    left = clipped[1] / norm * spec.max_speed_xy_m_s
    cos, sin = math.cos(yaw), math.sin(yaw)
    up = clipped[2] * spec.max_speed_z_m_s if spec.dims == 3 else 0.0
    return np.array([cos * forward - sin * left, sin * forward + cos * left, up])


def velocity_to_action(spec: ActionSpec, velocity_world: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Actions (..., dims) that ask for world ENU velocities (..., 3) as closely as the spec allows.

    The inverse of action_to_velocity: a horizontal velocity faster than max_speed_xy keeps its direction
    at full speed, a vertical one is clipped to max_speed_z (and dropped for dims 2)."""
    velocity = np.asarray(velocity_world, dtype=float)
    if velocity.ndim < 1 or velocity.shape[-1] != 3:
        raise ValueError(f"velocity_world: last axis must be 3 (ENU), got shape {velocity.shape}")
    _finite_rows("velocity_world", velocity, vector=True)
    yaw = _yaw_for(yaw_rad, velocity.shape[:-1])
    cos, sin = np.cos(yaw), np.sin(yaw)
    forward = cos * velocity[..., 0] + sin * velocity[..., 1]
    left = -sin * velocity[..., 0] + cos * velocity[..., 1]
    horizontal = np.stack([forward, left], axis=-1) / spec.max_speed_xy_m_s
    horizontal = horizontal / np.maximum(np.linalg.norm(horizontal, axis=-1, keepdims=True), 1.0)
    parts = [horizontal]
    if spec.dims == 3:
        parts.append(np.clip(velocity[..., 2:3] / spec.max_speed_z_m_s, -1.0, 1.0))
    return np.clip(np.concatenate(parts, axis=-1), -1.0, 1.0)
