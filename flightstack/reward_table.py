"""The reward table as data: every value of a scenario's `rewards:` mapping and the priority rules it must
keep (the reward design's orderings). The simulator computes the per-step rewards from it
(`sim_bullet.rewards`); the table itself is part of the scenario schema, which the drone side reads too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from .config import ConfigError, Section

REBOUND_FORMS = ("report", "code")

# "<<" of |R_ocp| << |R_iscp|, read as "at least this many times": the design's own table has
# |R_ocp| / |R_iscp| = 60 / 80, so a stricter reading would reject its values (docs/reward-design.md, Priorities).
MUCH_LESS = 1.25

COLLISION_FIELDS = ("intra_swarm_collision", "obstacle_collision", "boundary_collision", "ground_collision")
SHAPING_FIELDS = ("alive_bonus", "lost_penalty", "sensed_count_change", "obstacle_proximity", "drone_proximity")


class RewardTableError(ValueError):
    """A reward table breaks the design's priorities; `broken` lists every broken rule."""

    def __init__(self, broken: list[str]) -> None:
        self.broken = tuple(broken)
        super().__init__("reward table breaks: " + "; ".join(broken))


@dataclass(frozen=True)
class RewardTable:
    """Reward values (docs/reward-design.md, Reward table: their sources) and the shaping switches.

    Every field is an optional key of a scenario's `rewards:` mapping, under the same name.
    """

    swarmation: float = 200.0  # R_swarm, paid to a drone for each drone it adds to its set
    good_region: float = 40.0  # R_good: a member in (r_in, r_out]
    sensing_zone: float = 10.0  # a member in (r_out, r_sense]
    leader_group: float = 0.0  # per step in the leader's connected group (module docstring); 0: off
    intra_swarm_collision: float = -80.0  # R_iscp: collision with another drone
    obstacle_collision: float = -60.0  # R_ocp
    boundary_collision: float = -60.0
    ground_collision: float = -60.0  # not in the Unity scene (no floor there): counts like a boundary
    too_close: float = -30.0  # R_tooclose: a member closer than r_tooclose
    bad_region: float = -10.0  # R_bad: a member in [r_tooclose, r_in]
    rebound_factor: float = 0.5  # rr_factor
    rebound_form: str = "report"  # "report" (others receive the rebound) or "code" (the joiner does)
    alive_bonus: bool = False  # ALIVE_BONUS per step
    lost_penalty: bool = False  # LOST_PENALTY when no drone is sensed
    sensed_count_change: bool = False  # SENSED_RISE_BONUS, SENSED_SHORTFALL_PENALTY, SWARM_SHORTFALL_PENALTY
    obstacle_proximity: bool = False  # per ray closer than r_out, linear 0 .. -1
    drone_proximity: bool = False  # DRONE_PROXIMITY_BONUS per sensed drone closer than r_out

    @classmethod
    def from_section(cls, section: Section) -> RewardTable:
        """Read a `rewards:` mapping (every key optional), reject unknown keys, and check the priorities."""
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "rebound_form":
                values[f.name] = section.string(f.name, f.default, choices=REBOUND_FORMS)
            elif isinstance(f.default, bool):
                values[f.name] = section.boolean(f.name, f.default)
            else:
                values[f.name] = section.number(f.name, f.default)
        section.finish()
        table = cls(**values)
        try:
            validate_priorities(table)
        except RewardTableError as exc:
            raise ConfigError(section.source, section.path or "rewards", str(exc)) from exc
        return table


def _value_fields(table: RewardTable) -> list[str]:
    return [f.name for f in fields(table) if not isinstance(f.default, bool | str)]


def _magnitude_rules(table: RewardTable) -> list[tuple[str, bool]]:
    """(rule, holds) for each ordering (docs/reward-design.md, Priorities); the ground counts as a collision."""
    a = {name: abs(getattr(table, name)) for name in _value_fields(table)}
    collisions = COLLISION_FIELDS
    rules = [(f"|swarmation| > |{c}|", a["swarmation"] > a[c]) for c in collisions]
    rules += [(f"|{c}| > |good_region|", a[c] > a["good_region"]) for c in collisions]
    rules += [(f"|{c}| > leader_group", a[c] > a["leader_group"]) for c in collisions]
    rules += [
        ("|bad_region| < |too_close|", a["bad_region"] < a["too_close"]),
        ("|too_close| < |obstacle_collision|", a["too_close"] < a["obstacle_collision"]),
        (
            f"|obstacle_collision| * MUCH_LESS ({MUCH_LESS}) <= |intra_swarm_collision|",
            a["obstacle_collision"] * MUCH_LESS <= a["intra_swarm_collision"],
        ),
        ("good_region > |bad_region|", table.good_region > a["bad_region"]),
    ]
    return rules


def validate_priorities(table: RewardTable) -> None:
    """Raise RewardTableError listing every broken rule: signs, the design's orderings, rebound settings."""
    broken = []
    values = {name: getattr(table, name) for name in _value_fields(table)}
    not_finite = [
        f"{name} must be a finite number, got {value!r}"
        for name, value in values.items()
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value)
    ]
    if not_finite:
        raise RewardTableError(not_finite)
    for name in ("swarmation", "good_region", "sensing_zone"):
        if not getattr(table, name) > 0:
            broken.append(f"{name} must be > 0 (a reward), got {getattr(table, name)!r}")
    if not table.leader_group >= 0:
        broken.append(f"leader_group must be >= 0 (a reward, 0 turns it off), got {table.leader_group!r}")
    for name in (*COLLISION_FIELDS, "too_close", "bad_region"):
        if not getattr(table, name) < 0:
            broken.append(f"{name} must be < 0 (a penalty), got {getattr(table, name)!r}")
    for rule, holds in _magnitude_rules(table):
        if not holds:
            broken.append(rule)
    if not 0 <= table.rebound_factor <= 1:
        broken.append(f"rebound_factor must be in [0, 1], got {table.rebound_factor!r}")
    if table.rebound_form not in REBOUND_FORMS:
        broken.append(f"rebound_form must be one of {list(REBOUND_FORMS)}, got {table.rebound_form!r}")
    for name in SHAPING_FIELDS:
        if not isinstance(getattr(table, name), bool):
            broken.append(f"{name} must be true or false, got {getattr(table, name)!r}")
    if broken:
        raise RewardTableError(broken)
