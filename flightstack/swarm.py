"""Who counts whom as a fellow swarm member: the swarmation bookkeeping, batched over G groups
(training areas) of N drones.

As in the Unity project's code (`Drone_Common.HasJustFormedSwarm`; docs/reward-design.md, Swarm sets), each
drone keeps its own set of swarm members, starting with itself. Each step a drone that senses drones outside
its set adds one of them, the nearest, and that addition is its swarmation event. The Unity code names four
cases by the two set sizes at that moment (`MergeCase`); in every case the sensed drone is added. Sets are not
symmetric: j may count i while i does not yet count j. A set never shrinks within an episode, except that a
drone removed from the episode (crashed) is dropped from every set.

Unlike the Unity code, where agents act one after another, every drone of a step sees the set sizes as they
were at the start of the step, so the outcome does not depend on the order of the drones.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class MergeCase(IntEnum):
    """The Unity code's four swarmation cases, by set size (1 = single) of this drone and of the sensed drone."""

    NONE = 0
    BOTH_SINGLE = 1
    THIS_SINGLE = 2  # this drone single, the other already in a swarm
    OTHER_SINGLE = 3  # this drone in a swarm, the other single
    BOTH_SWARMED = 4  # both in swarms (different ones: the other is not in this drone's set)


@dataclass(frozen=True)
class JoinEvents:
    """What one `SwarmMembership.update` did, per drone (G, N)."""

    joined: np.ndarray  # bool: this drone added a drone to its set
    case: np.ndarray  # int8 MergeCase, NONE where nothing was added
    added: np.ndarray  # int: index (within the group) of the added drone, -1 where none


class SwarmMembership:
    """Per-drone swarm member sets of G groups of N drones, as one (G, N, N) boolean array.

    `member[g, i, j]`: drone i of group g counts drone j as a fellow. The diagonal is True for every drone
    present in its episode; a removed drone's row and column are all False.
    """

    def __init__(self, groups: int, size: int) -> None:
        if groups < 1 or size < 1:
            raise ValueError(f"need at least one group of one drone, got groups={groups}, size={size}")
        self.groups = groups
        self.size = size
        self._eye = np.eye(size, dtype=bool)
        self.member = np.broadcast_to(self._eye, (groups, size, size)).copy()
        self.present = np.ones((groups, size), dtype=bool)

    def reset(self, groups: np.ndarray) -> None:
        """Start new episodes in these groups (indices): every drone present and alone in its set."""
        groups = np.asarray(groups, dtype=int)
        self.member[groups] = self._eye
        self.present[groups] = True

    def remove(self, removed: np.ndarray) -> None:
        """Take the drones marked in `removed` (G, N) out of their episodes: out of every set, own set empty."""
        removed = np.asarray(removed, dtype=bool)
        self._check_shape("removed", removed, (self.groups, self.size))
        self.present &= ~removed
        self.member[removed] = False
        self.member &= ~removed[:, None, :]

    def update(self, sensed: np.ndarray, distance_m: np.ndarray) -> JoinEvents:
        """One step of swarmation: each present drone adds the nearest present drone it senses and does not
        count yet, if any.

        sensed: (G, N, N) bool, sensed[g, i, j] = drone i senses drone j this step.
        distance_m: (G, N, N) distances used to pick the nearest; non-finite ones rank last.
        """
        shape = (self.groups, self.size, self.size)
        sensed = np.asarray(sensed, dtype=bool)
        distance_m = np.asarray(distance_m, dtype=float)
        self._check_shape("sensed", sensed, shape)
        self._check_shape("distance_m", distance_m, shape)
        start_sizes = self.sizes()
        candidate = sensed & ~self.member & self.present[:, :, None] & self.present[:, None, :] & ~self._eye
        joined = candidate.any(axis=2)
        rank = np.where(candidate, np.nan_to_num(distance_m, nan=np.inf), np.inf)
        nearest = rank.argmin(axis=2)
        # Where every candidate's distance is non-finite, argmin may land on a non-candidate: take the first.
        nearest_is_candidate = np.take_along_axis(candidate, nearest[:, :, None], axis=2)[:, :, 0]
        nearest = np.where(nearest_is_candidate, nearest, candidate.argmax(axis=2))
        added = np.where(joined, nearest, -1)

        other_sizes = np.take_along_axis(start_sizes, nearest, axis=1)
        this_single = start_sizes == 1
        other_single = other_sizes == 1
        case = np.where(
            this_single,
            np.where(other_single, MergeCase.BOTH_SINGLE, MergeCase.THIS_SINGLE),
            np.where(other_single, MergeCase.OTHER_SINGLE, MergeCase.BOTH_SWARMED),
        )
        case = np.where(joined, case, MergeCase.NONE).astype(np.int8)

        group_index, drone_index = np.nonzero(joined)
        self.member[group_index, drone_index, added[group_index, drone_index]] = True
        return JoinEvents(joined=joined, case=case, added=added)

    def sizes(self) -> np.ndarray:
        """(G, N) int: how many drones each drone counts, itself included (0 for a removed drone)."""
        return self.member.sum(axis=2)

    @staticmethod
    def _check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
        if array.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
