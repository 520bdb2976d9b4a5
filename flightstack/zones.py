"""The zone division around each drone (docs/reward-design.md, Zones): where a neighbour at a given
distance lies.

Boundaries are exactly those of the Unity project's code (`Drone_Common.cs`): too close below r_tooclose; bad
region from r_tooclose to r_in, both ends included; good region above r_in up to r_out included; sensing
zone above r_out up to r_sense included; outside beyond r_sense. A distance that is not finite (NaN for
"no such drone", inf) is outside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np


class Zone(IntEnum):
    TOO_CLOSE = 0
    BAD = 1
    GOOD = 2
    SENSED = 3
    OUTSIDE = 4


@dataclass(frozen=True)
class ZoneRadii:
    """The four radii in metres, r_tooclose < r_in < r_out < r_sense (the design's names in brackets).

    Field names match the scenario file's `swarm.zones` keys, so `ZoneRadii(**asdict(scenario.swarm.zones))`
    builds one from a loaded scenario.
    """

    too_close_m: float  # r_tooclose
    good_inner_m: float  # r_in
    good_outer_m: float  # r_out
    sense_m: float  # r_sense

    def __post_init__(self) -> None:
        values = [getattr(self, f.name) for f in fields(self)]
        finite = all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values)
        if not finite or not 0 < values[0] < values[1] < values[2] < values[3]:
            given = ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in fields(self))
            raise ValueError(
                f"zone radii must be finite with 0 < too_close_m < good_inner_m < good_outer_m < sense_m, got {given}"
            )


def classify(distance_m: np.ndarray, radii: ZoneRadii) -> np.ndarray:
    """The Zone code (int8) of every distance, same shape as `distance_m`."""
    d = np.asarray(distance_m, dtype=float)
    with np.errstate(invalid="ignore"):
        zone = np.select(
            [
                ~np.isfinite(d),
                d < radii.too_close_m,
                d <= radii.good_inner_m,
                d <= radii.good_outer_m,
                d <= radii.sense_m,
            ],
            [Zone.OUTSIDE, Zone.TOO_CLOSE, Zone.BAD, Zone.GOOD, Zone.SENSED],
            default=Zone.OUTSIDE,
        )
    return zone.astype(np.int8)
