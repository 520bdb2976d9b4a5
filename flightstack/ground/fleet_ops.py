"""Whole-fleet commands over every vehicle's own MAVLink link: `status`, `land` and `estop`
(`flightstack fleet ...`, docs/fleet.md).

Each vehicle is reached by its own MAVSDK instance on its own link, all at once, so that one silent vehicle
delays nobody. `land` asks every vehicle to land and reports who confirmed it (PX4 in Land mode or on the
ground); `estop` repeats the land request every `ESTOP_REPEAT_S` until every vehicle confirms or its link
has been silent for the timeout; `estop --kill` cuts the motors instead (they fall), and the command line
asks for a confirmation first. These go to PX4 itself, not to the onboard processes, so they work when an
onboard process is dead or its companion computer is gone.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .fleet import Fleet, FleetVehicle

ESTOP_REPEAT_S = 0.1  # the land request is repeated this often until it is confirmed
STATUS_WAIT_S = 1.0  # how long a status waits for a vehicle's first position


@contextlib.asynccontextmanager
async def connected(vehicle: FleetVehicle, timeout_s: float) -> AsyncIterator[Any]:
    """The vehicle's MAVSDK system on its own link, or None when no autopilot answered within timeout_s.

    MAVSDK aborts the process when a plugin outlives its Mavsdk instance: create plugins in a coroutine that
    returns before this context ends, never as locals of the `async with` block's own frame."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(vehicle.link.mavsdk_url)
        yield await sdk.first_autopilot(timeout_s)


@dataclass
class VehicleStatus:
    id: int
    reached: bool
    mode: str = ""
    armed: bool = False
    in_air: bool = False
    landed_state: str = ""
    battery_remaining: float | None = None
    position_m: list[float] | None = None  # world ENU
    confirmed: bool = False  # land / estop: the vehicle is landing or on the ground
    confirmed_after_s: float | None = None  # from the first command sent
    error: str = ""


async def _status(system, status: VehicleStatus) -> None:
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from ..frames import ned_to_enu

    telemetry = TelemetryAsync(system)
    status.mode = (await telemetry.flight_mode()).name
    status.armed = bool(await telemetry.armed())
    status.in_air = bool(await telemetry.in_air())
    status.landed_state = (await telemetry.landed_state()).name
    deadline = time.monotonic() + STATUS_WAIT_S
    while True:  # right after connecting, MAVSDK may not have heard a battery or a position yet (NaN)
        remaining = (await telemetry.battery()).remaining_percent / 100.0
        p = (await telemetry.position_velocity_ned()).position
        ned = np.array([p.north_m, p.east_m, p.down_m])
        if (math.isfinite(remaining) and np.isfinite(ned).all()) or time.monotonic() > deadline:
            break
        await asyncio.sleep(0.05)
    status.battery_remaining = round(remaining, 3) if math.isfinite(remaining) else None
    if np.isfinite(ned).all():
        status.position_m = [round(float(c), 3) for c in ned_to_enu(ned)]


async def _landing_or_down(system) -> bool:
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    telemetry = TelemetryAsync(system)
    if await telemetry.landed_state() in (LandedState.LANDING, LandedState.ON_GROUND):
        return True
    return await telemetry.flight_mode() == FlightMode.LAND


async def _one(fleet: Fleet, vehicle: FleetVehicle, action: str, timeout_s: float) -> VehicleStatus:
    status = VehicleStatus(vehicle.id, reached=False)
    started = time.monotonic()
    async with connected(vehicle, timeout_s) as system:
        if system is None:
            status.error = f"no autopilot within {timeout_s:g} s on {vehicle.link.mavsdk_url}"
            return status
        status.reached = True
        await _act(system, action, status, started + timeout_s)
        await _status(system, status)
    return status


async def _act(system, action: str, status: VehicleStatus, deadline: float) -> None:
    from mavsdk.plugins.action import Action

    from ..mavsdk_link import in_thread

    commands = Action(system._system)  # blocking calls in threads of their own: none can hang the exit
    started = time.monotonic()
    while action != "status":
        try:
            if action == "kill":
                await asyncio.wait_for(in_thread(commands.kill), ESTOP_REPEAT_S * 5)
                status.confirmed = True
            elif await _landing_or_down(system):
                status.confirmed = True
            else:
                await asyncio.wait_for(in_thread(commands.land), ESTOP_REPEAT_S * 5)
        except Exception as exc:  # denied, or the answer lost: repeat until the deadline
            status.error = str(exc)
        if status.confirmed:
            status.confirmed_after_s = round(time.monotonic() - started, 3)
            status.error = ""
            break
        if time.monotonic() > deadline:
            break
        await asyncio.sleep(ESTOP_REPEAT_S if action == "estop" else 0.5)


async def fleet_command(
    fleet: Fleet,
    action: str,
    *,
    timeout_s: float | None = None,
    progress: Callable[[str], None] = print,
) -> list[VehicleStatus]:
    """`action` on every enabled vehicle at once: "status", "land" (until confirmed or timeout), "estop"
    (land, repeated fast) or "kill" (motors off). A line through `progress` as each vehicle finishes."""
    timeout = fleet.preflight.timeout_s if timeout_s is None else timeout_s

    async def run(vehicle: FleetVehicle) -> VehicleStatus:
        status = await _one(fleet, vehicle, action, timeout)
        if not status.reached:
            progress(f"vehicle {vehicle.id}: UNREACHED ({status.error})")
        elif action == "status":
            battery = "unknown" if status.battery_remaining is None else f"{status.battery_remaining:.0%}"
            progress(f"vehicle {vehicle.id}: {status.mode}, {'armed' if status.armed else 'disarmed'}, "
                     f"{status.landed_state}, battery {battery}")  # fmt: skip
        else:
            done = f"confirmed after {status.confirmed_after_s:.2f} s" if status.confirmed else "NOT confirmed"
            progress(f"vehicle {vehicle.id}: {action} {done}, {status.mode}, {status.landed_state}")
        return status

    return list(await asyncio.gather(*(run(v) for v in fleet.enabled)))


def statuses_to_dict(statuses: list[VehicleStatus]) -> list[dict[str, Any]]:
    return [asdict(s) for s in statuses]


__all__ = ["ESTOP_REPEAT_S", "VehicleStatus", "connected", "fleet_command", "statuses_to_dict"]
