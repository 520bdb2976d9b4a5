"""The ground station's side of mission control: one Zenoh session that hears every drone's readiness and
progress and sends the go and the stop (messages and keys: `flightstack.control`).

The session listens on the control endpoint that every drone's onboard process connects to, and answers
each drone's clock exchange on the time queryable: this station's monotonic clock is the swarm's timebase
(`flightstack.timesync`). Zenoh runs the
subscriber callbacks on its own threads: they decode strictly, store the result or count the refusal under
one lock, and never raise, so a malformed message from one drone costs that message and nothing else.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable

import zenoh

from ..control import (
    MAX_START_IN_S,
    DropCounts,
    Go,
    Launch,
    Progress,
    Ready,
    Stop,
    TimeReply,
    TimeRequest,
    decode,
    encode,
    go_key,
    launch_key,
    presence_selector,
    progress_selector,
    ready_selector,
    stop_key,
    time_key,
)
from ..peer import drone_id_of_key, zenoh_config


class GroundStation:
    """Readiness and progress in, go and stop out, for one swarm over one control endpoint."""

    def __init__(
        self,
        endpoint: str,
        swarm: str,
        lease_ms: int = 500,
        credentials: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        router: bool = False,
    ) -> None:
        """credentials: the ground station's credentials folder (`flightstack keys init` makes ground/), for
        mutual TLS and access control (`flightstack.peer.zenoh_config`); None: plain TCP. clock: the swarm's
        timebase, which the go's start is on and the time queryable answers with. router: the session is a
        Zenoh router, through which drones joined as clients reach each other (a fleet beyond a peer mesh)."""
        self.swarm = swarm
        self._clock = clock
        self.drops = DropCounts()
        """Refused ready and progress messages, by reason."""
        self._lock = threading.Lock()
        self._ready: set[int] = set()
        self._progress: dict[int, Progress] = {}
        self._heard_s: dict[int, float] = {}
        self._present: set[int] = set()
        self._gone_s: dict[int, float] = {}  # drone -> when its presence token went
        mode = "router" if router else "peer"
        self._session = zenoh.open(zenoh_config((endpoint,), (), mode=mode, lease_ms=lease_ms, credentials=credentials))
        self._declared: list = []
        try:
            self._declared.append(self._session.declare_subscriber(ready_selector(swarm), self._on_ready))
            self._declared.append(self._session.declare_subscriber(progress_selector(swarm), self._on_progress))
            self._launch = self._session.declare_publisher(launch_key(swarm))
            self._go = self._session.declare_publisher(go_key(swarm))
            self._stop = self._session.declare_publisher(stop_key(swarm))
            self._declared += [self._launch, self._go, self._stop]
            self._declared.append(self._session.declare_queryable(time_key(swarm), self._on_time))
            self._declared.append(
                self._session.liveliness().declare_subscriber(presence_selector(swarm), self._on_presence, history=True)
            )
        except BaseException:
            self.close()
            raise

    def _on_ready(self, sample: zenoh.Sample) -> None:
        try:
            ready = decode(sample.payload.to_bytes(), Ready, key=str(sample.key_expr))
        except Exception as exc:  # a Zenoh callback never raises: the refusal is counted
            self.drops.count(exc)
            return
        with self._lock:
            self._ready.add(ready.drone_id)

    def _on_progress(self, sample: zenoh.Sample) -> None:
        try:
            progress = decode(sample.payload.to_bytes(), Progress, key=str(sample.key_expr))
        except Exception as exc:  # as in _on_ready
            self.drops.count(exc)
            return
        with self._lock:
            self._progress[progress.drone_id] = progress
            self._heard_s[progress.drone_id] = self._clock()

    def _on_presence(self, sample: zenoh.Sample) -> None:
        try:
            drone_id = drone_id_of_key(str(sample.key_expr))
            if drone_id is None:
                return
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._present.add(drone_id)
                    self._gone_s.pop(drone_id, None)
                elif drone_id in self._present:
                    self._present.discard(drone_id)
                    self._gone_s[drone_id] = self._clock()
        except Exception as exc:  # as in _on_ready
            self.drops.count(exc)

    def present(self) -> set[int]:
        """The drones whose control session is there now (their presence tokens)."""
        with self._lock:
            return set(self._present)

    def gone_s(self, drone_id: int) -> float | None:
        """When drone_id's control session went (its process ended, or fell silent for the lease), on this
        station's clock; None while it is there, or before it was ever seen."""
        with self._lock:
            return self._gone_s.get(drone_id)

    def _on_time(self, query: zenoh.Query) -> None:
        received_s = self._clock()
        try:
            payload = query.payload
            request = decode(b"" if payload is None else payload.to_bytes(), TimeRequest)
            query.reply(query.key_expr, encode(TimeReply(request.nonce, received_s, self._clock())))
        except Exception as exc:  # as in _on_ready
            self.drops.count(exc)
        finally:
            query.drop()

    def snapshot(self) -> tuple[set[int], dict[int, Progress]]:
        """The drones that announced readiness, and every drone's latest progress."""
        with self._lock:
            return set(self._ready), dict(self._progress)

    def now(self) -> float:
        """This station's clock: the swarm's timebase."""
        return self._clock()

    def silent_s(self, drone_id: int) -> float:
        """Seconds since drone_id's last progress (inf: never heard)."""
        with self._lock:
            heard = self._heard_s.get(drone_id)
        return float("inf") if heard is None else self._clock() - heard

    def launch(self, launch: Launch) -> None:
        """A fleet's take-off order (`flightstack.control.Launch`), its times on this station's clock."""
        if launch.takeoff_s(launch.members[-1]) - self._clock() > MAX_START_IN_S:
            raise ValueError(f"the last take-off lies more than {MAX_START_IN_S:g} s ahead")
        self._launch.put(encode(launch))

    def go(self, start_s: float, duration_s: float) -> None:
        """Start at `start_s` on this station's clock, the swarm's timebase (each drone converts it to its own
        clock). A start further ahead than `MAX_START_IN_S` is refused here (ValueError), not sent early."""
        if start_s - self._clock() > MAX_START_IN_S:
            raise ValueError(f"start {start_s - self._clock():.1f} s ahead, at most {MAX_START_IN_S:g} s")
        self._go.put(encode(Go(start_at_s=start_s, duration_s=duration_s)))

    def stop(self, reason: str, emergency: bool = False) -> None:
        self._stop.put(encode(Stop(reason=reason, emergency=emergency)))

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):  # shutting down: the session close below ends it anyway
                entity.undeclare()
        self._declared = []
        with contextlib.suppress(Exception):
            self._session.close()


__all__ = ["GroundStation"]
