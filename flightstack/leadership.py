"""Leadership takeover when the leader fails: the decentralised rule every drone evaluates on its own.

The swarm has to recover from a failed leader without a coordinator (docs/reward-design.md, Leader takeover).
The rule here needs no negotiation: each drone keeps the current leader while it is alive (heard within a
staleness timeout) and otherwise names, from its own peer list, the drone of the largest connected group of
living drones that is furthest along the mission's route (on a mission; the lowest index of those level with
it), or the group's lowest-index drone when there is no route. Furthest along because the head of the column
has nobody in front of it to wait for: a successor from the back of a queue in a narrow passage would have
the drones ahead of it waiting for it, with no room to let it by. The rule is deterministic, costs no extra
messages (no votes, no bids, no rounds that can be lost on a lossy link) and uses only what every peer
already has, the peer list, the positions in it and who is in range of whom; drones with the same view
therefore pick the same leader in the same tick. Views that differ (estimates a few centimetres apart, a
message lost) can still name two leaders; the onboard loop reconciles them through the role each drone
broadcasts. The largest group wins because the mission continues with as many drones as can still follow.

Everything is batched over G groups (training areas in simulation, one swarm on a vehicle) of N drones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NO_LEADER = -1


def connected_components(adjacency: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(G, N) component label of every drone: the smallest drone index in its component, -1 if absent.

    adjacency: (G, N, N) bool, i sees / hears j. Links count both ways (a component is the undirected
    reach of the graph); links to or from absent drones join nothing.
    present: (G, N) bool.

    Min-label propagation: every drone starts with its own index and repeatedly takes the smallest label
    among itself and its neighbours, followed by one pointer jump (take the label of the drone whose index
    is one's label), which halves the number of rounds on long chains. It stops when nothing changes,
    after at most N rounds.
    """
    adjacency = np.asarray(adjacency, dtype=bool)
    present = np.asarray(present, dtype=bool)
    if adjacency.ndim != 3 or adjacency.shape[1] != adjacency.shape[2] or adjacency.shape[:2] != present.shape:
        raise ValueError(f"adjacency must be (G, N, N) and present (G, N), got {adjacency.shape} and {present.shape}")
    groups, count = present.shape
    linked = adjacency | adjacency.transpose(0, 2, 1)
    # Absent drones hold a label larger than any index and never update it, so they pass nothing on.
    absent_label = count
    labels = np.where(present, np.arange(count), absent_label)
    rows = np.arange(groups)[:, None]
    for _ in range(count + 1):
        seen = np.where(linked, labels[:, None, :], absent_label).min(axis=2)
        update = np.minimum(labels, seen)
        update = np.where(present, update[rows, np.minimum(update, count - 1)], absent_label)
        if np.array_equal(update, labels):
            break
        labels = update
    return np.where(present, labels, NO_LEADER)


PROGRESS_MARGIN_M = 0.1
"""Successors whose progress along the route lies this close to the best count as level (a few times the
spread of two drones' position estimates of the same drone), and the lowest index of them leads."""


def elect_leader(
    adjacency: np.ndarray,
    alive: np.ndarray,
    leader: np.ndarray,
    progress: np.ndarray | None = None,
    margin_m: float = PROGRESS_MARGIN_M,
) -> np.ndarray:
    """(G,) the leader of each group after this tick.

    A living leader stays. Otherwise the new leader comes from the largest connected component of living
    drones (between components of equal size, the one whose lowest index is lowest): without `progress`
    its lowest-index drone; with it, the drone furthest along the route (`guidance.route_progress`, (G, N)
    metres; NaN counts as last), the lowest index of those within `margin_m` of the furthest. NO_LEADER (-1)
    when no drone is alive.

    The head of the column leads on: a successor from the back of a queue in a narrow passage would have
    the drones in front of it waiting for it to come by, which it cannot.

    adjacency: (G, N, N) bool; alive: (G, N) bool; leader: (G,) int, -1 for none.
    """
    alive = np.asarray(alive, dtype=bool)
    leader = np.asarray(leader, dtype=int)
    groups, count = alive.shape
    if leader.shape != (groups,):
        raise ValueError(f"leader must have shape ({groups},), got {leader.shape}")
    rows = np.arange(groups)
    known = (leader >= 0) & (leader < count)
    keep = known & alive[rows, np.clip(leader, 0, count - 1)]
    labels = connected_components(adjacency, alive)
    # Component sizes indexed by label; argmax returns the first maximum, i.e. the lowest label of the
    # largest components, and a label is the lowest index of its component.
    flat = (rows[:, None] * count + labels)[alive]
    sizes = np.bincount(flat, minlength=groups * count).reshape(groups, count)
    successor = sizes.argmax(axis=1)
    if progress is not None:
        progress = np.asarray(progress, dtype=float)
        if progress.shape != alive.shape:
            raise ValueError(f"progress must have shape {alive.shape}, got {progress.shape}")
        member = alive & (labels == successor[:, None])
        ahead = np.where(member, np.nan_to_num(progress, nan=-np.inf), -np.inf)
        level = member & (ahead >= ahead.max(axis=1, keepdims=True) - margin_m)
        successor = level.argmax(axis=1)  # the first True: the lowest index among the level ones
    successor = np.where(alive.any(axis=1), successor, NO_LEADER)
    return np.where(keep, leader, successor)


@dataclass
class LeaderMonitor:
    """Per group, the time since the leader was last heard, and whether that exceeds the timeout.

    The onboard loop feeds it whether a message from the leader arrived this tick; the simulator feeds it
    the leader's alive flag. The silence clock sizes itself to G on the first `observe` (a leader counts as
    just heard at the start) and restarts for a group whenever its leader is heard or `reset` is called for
    it, e.g. after a takeover.
    """

    timeout_s: float
    silent_s: np.ndarray = field(default_factory=lambda: np.zeros(0), init=False)

    # Silence is summed from float ticks (48 ticks of 1/48 s need not add up to exactly 1.0); a tolerance
    # far below any tick keeps "after timeout_s" exact in whole ticks.
    _TOLERANCE_S = 1e-9

    def __post_init__(self) -> None:
        if not self.timeout_s > 0.0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")

    def observe(self, heard: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
        """Advance by dt seconds; heard (G,) bool says which groups heard their leader this tick.

        Returns `failed` after the update."""
        heard = np.asarray(heard, dtype=bool)
        if heard.ndim != 1:
            raise ValueError(f"heard must have shape (G,), got {heard.shape}")
        if self.silent_s.size == 0:
            self.silent_s = np.zeros(heard.shape)
        elif self.silent_s.shape != heard.shape:
            raise ValueError(f"heard has shape {heard.shape}, the monitor tracks {self.silent_s.shape}")
        self.silent_s = np.where(heard, 0.0, self.silent_s + dt)
        return self.failed

    @property
    def failed(self) -> np.ndarray:
        """(G,) bool: the leader has been silent for at least timeout_s."""
        return self.silent_s >= self.timeout_s - self._TOLERANCE_S

    def reset(self, groups: np.ndarray | None = None) -> None:
        """Restart the silence clock of the groups in the (G,) bool mask, or forget all groups (None)."""
        if groups is None:
            self.silent_s = np.zeros(0)
        else:
            self.silent_s = np.where(np.asarray(groups, dtype=bool), 0.0, self.silent_s)
