"""The ground station's own MAVLink link to its vehicles, beside the onboard processes' links: when a drone's
onboard process dies in flight, its vehicle would hover armed in PX4's offboard-loss failsafe until its
battery ran out, so the ground station lands it itself.

One MAVSDK instance listens where the vehicles' ground-station link sends (a SITL's `--gcs-port`, a real
fleet's telemetry radio) and finds each vehicle by its system id; `land(sysid)` sends PX4's land command
and records when, from a thread of its own, so that the ground station's watch loop never waits on it.
"""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import Future
from typing import Any

LAND_RETRY_S = 0.2
LAND_GIVE_UP_S = 5.0


class VehicleSupervisor:
    def __init__(self, address: str, sysids: list[int]) -> None:
        self.address = address
        self.sysids = list(sysids)
        self.landings: dict[int, dict[str, Any]] = {}  # sysid -> when asked, when acknowledged, the answer
        self._systems: dict[int, Any] = {}
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="vehicle supervisor", daemon=True)
        self._pending: list[Future] = []

    def start(self) -> VehicleSupervisor:
        self._thread.start()
        return self

    def stop(self) -> None:
        """After every landing asked for has ended (MAVSDK aborts if a plugin outlives its instance)."""
        for future in self._pending:
            try:
                future.result(timeout=LAND_GIVE_UP_S + 2.0)
            except Exception:  # its outcome is in `landings`
                pass
        if self._thread.is_alive() and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout=10.0)

    @property
    def reached(self) -> list[int]:
        """The system ids heard so far."""
        return sorted(self._systems)

    def land(self, sysid: int) -> Future:
        """Land vehicle `sysid` now (repeated until PX4 accepts it, or LAND_GIVE_UP_S); returns at once."""
        self.landings[sysid] = {"asked_s": time.monotonic(), "accepted_s": None, "result": "pending"}
        future = asyncio.run_coroutine_threadsafe(self._land(sysid), self._loop)
        self._pending.append(future)
        return future

    # -- the thread ----------------------------------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        self._stop = asyncio.Event()
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
            await sdk.add_any_connection(self.address)
            while not self._stop.is_set():
                await self._discover(sdk)
                try:
                    await asyncio.wait_for(self._stop.wait(), 0.5)
                except TimeoutError:
                    pass
            self._systems.clear()  # no System may outlive the instance

    async def _discover(self, sdk) -> None:
        for system in await sdk.get_systems():
            sysid = await system.get_system_id()
            if sysid in self.sysids:
                self._systems[sysid] = system

    async def _land(self, sysid: int) -> None:
        from mavsdk.plugins.action import Action

        from ..mavsdk_link import in_thread

        record = self.landings[sysid]
        deadline = record["asked_s"] + LAND_GIVE_UP_S
        while time.monotonic() < deadline:
            system = self._systems.get(sysid)
            if system is not None:
                try:
                    await asyncio.wait_for(in_thread(Action(system._system).land), 1.0)
                    record.update(accepted_s=time.monotonic(), result="accepted")
                    return
                except Exception as exc:  # denied or unanswered: again until the deadline
                    record["result"] = f"not accepted: {exc}"
            else:
                record["result"] = "vehicle not heard on the ground station's link"
            await asyncio.sleep(LAND_RETRY_S)


__all__ = ["VehicleSupervisor"]
