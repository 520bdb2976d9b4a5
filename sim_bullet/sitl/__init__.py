"""PX4-style SITL vehicles on the PyBullet simulator, speaking MAVLink 2 (pymavlink) to unmodified MAVSDK.

`sim-bullet sitl --vehicles N` or `run_sitl(SitlConfig(...))`: vehicle i has sysid i + 1, component 1, and
sends its offboard link to UDP 14540 + i and its GCS link to 14550, as PX4 SITL does. Modules: `frames`
(the one ENU/FLU <-> NED/FRD conversion), `px4_modes` (modes, arming, offboard rules, failsafes),
`params` (the PX4 parameters), `battery` (drain with thrust), `vehicle` (one MAVLink vehicle), `server`
(N vehicles and one world, realtime or lockstep).
"""

from .frames import GeoOrigin
from .server import SitlConfig, SitlServer, run_sitl

__all__ = ["GeoOrigin", "SitlConfig", "SitlServer", "run_sitl"]
