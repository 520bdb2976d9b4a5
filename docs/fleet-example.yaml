# A fleet file: six Crazyflie-class PX4 vehicles flying the demo mission (docs/fleet.md explains every key).
# Relative paths are taken from this file's folder. Check it without flying: flightstack fleet validate FILE.
fleet: 1                      # the file format's version
swarm: lab                    # the swarm's name: Zenoh keys swarm/v1/lab/..., certificate names drone-<k>.lab
credentials: null             # a folder made by `flightstack keys init --swarm lab`; null: plain links (lab only)

origin:                       # where world ENU (0, 0, 0), the arena's centre, lies on Earth: PX4 is given
  latitude_deg: 47.397742     # its mission and geofence in latitude and longitude
  longitude_deg: 8.545594
  altitude_m: 488.0

mission:
  scenario: demo              # a shipped scenario or a scenario file: the arena, the swarm's zones, the waypoints
  # waypoints_m: [[-1.6, 0.0, 1.0], [1.6, 0.0, 1.0]]   # instead of the scenario's, world ENU metres
  geofence:                   # uploaded to every vehicle as PX4's own fence before take-off
    arena_margin_m: 0.1       # default polygon: the arena's footprint less this margin
    # polygon_m: [[-4.9, -2.4], [4.9, -2.4], [4.9, 2.4], [-4.9, 2.4]]
    exclusion_circles_m: []   # [east, north, radius]: places no vehicle may enter
    max_altitude_m: 2.5       # the ceiling (default: the arena's height); null: none
    action: land              # PX4's GF_ACTION: none, warning, hold, return, terminate or land

types:                        # what vehicles share; `all` is every type's default
  all:
    profile: cf21             # the vehicle profile (calibration/profiles/cf21.yaml)
    policy: ../policies/swarm-v3/swarm-v3.onnx   # or `baseline`, the classical flocking controller
    px4_params:               # checked on every vehicle before take-off (`fleet check --set-params` sets them)
      COM_OF_LOSS_T: 1.0      # offboard loss: 1 s, then COM_OBL_RC_ACT
      COM_OBL_RC_ACT: 4       # ... land
    battery: {min_cell_v: 3.8, min_remaining: 0.5}
  spare:                      # a second type: another battery threshold
    battery: {min_cell_v: 3.9}

vehicles:                     # per vehicle: its id in the swarm, its two MAVLink links, system id and start
  # link: the ground station's own link to the flight controller (preflight, status, land, e-stop);
  # onboard_link: the onboard process's link to it (the launcher's MAVSDK for `local`, the companion's for
  # `remote`); zenoh: the vehicle's mesh endpoints (needed by all once one vehicle is remote)
  - {id: 0, link: "udpin://0.0.0.0:14550", onboard_link: "udpin://0.0.0.0:14540", sysid: 1, start_m: [-4.2, -0.9, 0.0],
     zenoh: {listen: ["tcp/10.0.0.1:7450"]}}
  - {id: 1, link: "udpin://0.0.0.0:14551", onboard_link: "udpin://0.0.0.0:14541", sysid: 2, start_m: [-4.2, 0.0, 0.0],
     zenoh: {listen: ["tcp/10.0.0.1:7451"], connect: ["tcp/10.0.0.1:7450"]}}
  - {id: 2, link: "udpin://0.0.0.0:14552", onboard_link: "udpin://0.0.0.0:14542", sysid: 3, start_m: [-4.2, 0.9, 0.0],
     zenoh: {listen: ["tcp/10.0.0.1:7452"], connect: ["tcp/10.0.0.1:7450"]}}
  - {id: 3, link: "udpin://0.0.0.0:14553", onboard_link: "udpin://0.0.0.0:14543", sysid: 4, start_m: [-3.0, -0.9, 0.0],
     zenoh: {listen: ["tcp/10.0.0.1:7453"], connect: ["tcp/10.0.0.1:7450"]}}
  - {id: 4, link: "udpin://0.0.0.0:14554", onboard_link: "udpin://0.0.0.0:14544", sysid: 5, start_m: [-3.0, 0.0, 0.0],
     zenoh: {listen: ["tcp/10.0.0.1:7454"], connect: ["tcp/10.0.0.1:7450"]}, type: spare}
  - id: 5
    link: "serial:///dev/ttyUSB0:57600"          # a telemetry radio to the flight controller
    onboard_link: "serial:///dev/ttyAMA0:921600"  # the companion computer's UART to it (TELEM2)
    sysid: 6
    start_m: [-3.0, 0.9, 0.0]
    onboard: remote           # its onboard process runs on its companion computer, supervised over Zenoh
    zenoh: {listen: ["tcp/0.0.0.0:7447"], connect: ["tcp/10.0.0.1:7450"]}
    enabled: true             # false: listed but left on the ground

ground_station:               # where its control session listens and how the drones reach it
  listen: ["tcp/0.0.0.0:7446"]   # (both left out: loopback, when every onboard process runs on this computer)
  address: "tcp/10.0.0.1:7446"
takeoff: {stage_size: 2, stage_interval_s: 2.0}   # the staged take-off: 2 vehicles at a time, 2 s apart

preflight:                    # each check's threshold; a vehicle failing one is excluded or aborts all
  heartbeat_min_hz: 0.8
  start_tolerance_m: 0.3      # the vehicle's pose against its declared start
  position_variance_max_m2: 0.01
  clock_offset_max_ms: 20.0   # its onboard clock against the ground station's, after estimation
  timeout_s: 5.0             # a vehicle that does not answer within it fails its link check
on_vehicle_failure: exclude   # exclude: fly without it; abort_all: nobody takes off
min_vehicles: 4               # fewer than this pass preflight: nobody takes off
ground_station_lost: {action: land, timeout_s: 5.0}   # finish, hold or land, after this long without it
