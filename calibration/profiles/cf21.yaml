# Crazyflie 2.1 vehicle profile. Every leaf is {value, unit, source}; flightstack.profile.load_profile()
# checks each unit against the unit it expects, converts to SI (deg -> rad) and checks the range.
# Sources: gym-pybullet-drones cf2x.urdf, Förster 2015 (ETH system identification), Bitcraze, Crazyswarm2;
# each leaf names its own.
# Motor numbering is Bitcraze's: M1 front-right, M2 back-right, M3 back-left, M4 front-left.
# Body frame is FLU (x forward, y left, z up).
name: cf21
description: >-
  Bitcraze Crazyflie 2.1, no decks, stock 250 mAh battery, brushed 7x16 mm motors in an X.
  Physical constants from gym-pybullet-drones cf2x.urdf and Förster 2015; controller gains and
  sensor noise are assumptions for simulation until calibration replaces them.

environment:
  gravity:
    value: 9.81
    unit: "m/s^2"
    source: "standard gravity (9.80665 rounded); note gym-pybullet-drones uses 9.8"

airframe:
  mass:
    value: 0.027
    unit: "kg"
    source: "gym-pybullet-drones cf2x.urdf; Bitcraze Crazyflie 2.1 specification (27 g)"
  arm_length:
    value: 0.0397
    unit: "m"
    source: "gym-pybullet-drones cf2x.urdf (centre to motor axis, X configuration)"
  inertia:
    value: [16.57e-6, 16.66e-6, 29.26e-6]
    unit: "kg m^2"
    source: "Förster 2015 system identification (Ixx, Iyy, Izz), as used by Crazyswarm2's simulator"
  propeller_radius:
    value: 0.0231
    unit: "m"
    source: "gym-pybullet-drones cf2x.urdf (prop_radius 2.31348e-2)"
  collision_radius:
    value: 0.065
    unit: "m"
    source: >-
      assumption: sphere enclosing the rotor tips, arm + propeller radius = 0.0397 + 0.0231 = 0.0628 m,
      plus 2 mm (gym-pybullet-drones' cf2x.urdf uses a 0.06 m cylinder, 3 mm short of the tips)
  rest_height:
    value: 0.015
    unit: "m"
    source: >-
      assumption: height of the body centre above the floor when resting; the CF2.1 is 29 mm tall
      with the battery below the frame

motors:
  kf:
    value: 3.16e-10
    unit: "N/rpm^2"
    source: "Förster 2015 system identification; gym-pybullet-drones cf2x.urdf"
  km:
    value: 7.94e-12
    unit: "N m/rpm^2"
    source: "Förster 2015 system identification; gym-pybullet-drones cf2x.urdf"
  thrust_to_weight:
    value: 2.25
    unit: "1"
    source: "gym-pybullet-drones cf2x.urdf (thrust2weight)"
  min_rpm:
    value: 0
    unit: "rpm"
    source: "assumption: brushed motors can be stopped in flight; gym-pybullet-drones clips at 0"
  time_constant:
    value: 0.02
    unit: "s"
    source: >-
      assumption: published first-order motor time constants range 5-70 ms;
      20 ms is about their geometric mean; to be identified by calibration
  angles:
    value: [-45, -135, 135, 45]
    unit: "deg"
    source: >-
      Bitcraze motor numbering, X configuration as in cf2x.urdf: azimuth in body FLU, 0 = forward (x),
      counter-clockwise positive; M1 front-right, M2 back-right, M3 back-left, M4 front-left
  spin:
    value: [1, -1, 1, -1]
    unit: "1"
    source: >-
      Bitcraze: M1 and M3 counter-clockwise, M2 and M4 clockwise seen from above;
      +1 = propeller turns counter-clockwise seen from above
  pwm_to_thrust_cf20:
    value: [2.130295e-11, 1.032633e-6, 5.484560e-4]
    unit: "N"
    source: "Förster 2015 (Crazyflie 2.0): thrust per motor = a PWM^2 + b PWM + c, PWM in 0..65535"
  pwm_to_thrust_cf21:
    value: [1.71479058e-09, 8.80284482e-05, -0.221152097]
    unit: "g"
    source: "Bitcraze system-id deck data (Crazyflie 2.1): thrust = a PWM^2 + b PWM + c, PWM in 0..65535"

aerodynamics:
  ground_effect_coefficient:
    value: 11.37
    unit: "1"
    source: >-
      gym-pybullet-drones cf2x.urdf (gnd_eff_coeff 11.36859), after Shi et al. (Neural Lander);
      extra lift per motor kF w^2 C ((r/4h)^2 - (r/4h_cut)^2) for h < h_cut
  ground_effect_cutoff:
    value: 0.0462
    unit: "m"
    source: >-
      assumption: two propeller radii; the shifted formula is zero there, so lift stays continuous
      when the ground effect switches off
  drag_xy:
    value: 9.18e-7
    unit: "N s/(m rad)"
    source: >-
      gym-pybullet-drones cf2x.urdf (drag_coeff_xy 9.1785e-7): force per (rad/s) of summed rotor
      speed per (m/s) of body velocity
  drag_z:
    value: 1.03e-6
    unit: "N s/(m rad)"
    source: "gym-pybullet-drones cf2x.urdf (drag_coeff_z 10.311e-7), same form as drag_xy"
  downwash_c1:
    value: 2267.18
    unit: "N"
    source: "gym-pybullet-drones cf2x.urdf (dw_coeff_1)"
  downwash_c2:
    value: 0.16
    unit: "1"
    source: "gym-pybullet-drones cf2x.urdf (dw_coeff_2)"
  downwash_c3:
    value: -0.11
    unit: "m"
    source: "gym-pybullet-drones cf2x.urdf (dw_coeff_3)"
  downwash_max_force:
    value: 0.2
    unit: "N"
    source: >-
      assumption: the empirical fit grows as 1/dz^2 and gives ~1.9 N (7x the weight) 0.2 m below
      another drone; momentum theory bounds it by the drag of the upper drone's wake on the lower one
      (wake ~2 v_hover = 8 m/s, 0.5 rho v^2 Cd A with A ~ 0.005 m^2 and Cd ~ 1 gives ~0.2 N)
  downwash_min_dz:
    value: 0.2
    unit: "m"
    source: >-
      assumption: below this vertical separation the empirical model's (r/4dz)^2 term diverges outside
      the range it was fitted on; the force is evaluated at this separation and faded linearly to zero
      as dz goes to zero (a drone level with another is not in its wake)

# PX4-style cascaded low-level controller: position -> velocity -> attitude -> body rate.
controller:
  max_velocity_xy:
    value: 2.0
    unit: "m/s"
    source: &gains "assumption: tuned in simulation for this profile, PX4 defaults as the starting point (MPC_*, MC_* parameters)"
  max_velocity_z:
    value: 1.0
    unit: "m/s"
    source: *gains
  position_p_z:
    value: 1.5
    unit: "1/s"
    source: *gains
  velocity_p_xy:
    value: 3.0
    unit: "1/s"
    source: *gains
  velocity_i_xy:
    value: 0.5
    unit: "1/s^2"
    source: *gains
  velocity_d_xy:
    value: 0.05
    unit: "1"
    source: *gains
  velocity_p_z:
    value: 5.0
    unit: "1/s"
    source: *gains
  velocity_i_z:
    value: 2.0
    unit: "1/s^2"
    source: *gains
  velocity_d_z:
    value: 0.0
    unit: "1"
    source: *gains
  velocity_i_limit:
    value: 3.0
    unit: "m/s^2"
    source: *gains
  max_tilt:
    value: 35
    unit: "deg"
    source: *gains
  thrust_min:
    value: 0.05
    unit: "1"
    source: "assumption: tuned in simulation for this profile, PX4 defaults as the starting point (MPC_THR_MIN); fraction of maximum collective thrust"
  thrust_max:
    value: 0.95
    unit: "1"
    source: "assumption: tuned in simulation for this profile, PX4 defaults as the starting point (MPC_THR_MAX); fraction of maximum collective thrust, headroom kept for attitude control"
  attitude_p_rp:
    value: 7.0
    unit: "1/s"
    source: *gains
  attitude_p_yaw:
    value: 3.0
    unit: "1/s"
    source: *gains
  max_rate_rp:
    value: 220
    unit: "deg/s"
    source: *gains
  max_rate_yaw:
    value: 200
    unit: "deg/s"
    source: *gains
  rate_p_rp:
    value: 25.0
    unit: "1/s"
    source: *gains
  rate_i_rp:
    value: 20.0
    unit: "1/s^2"
    source: *gains
  rate_d_rp:
    value: 0.0
    unit: "1"
    source: *gains
  rate_p_yaw:
    value: 10.0
    unit: "1/s"
    source: *gains
  rate_i_yaw:
    value: 5.0
    unit: "1/s^2"
    source: *gains
  rate_i_limit:
    value: 30.0
    unit: "rad/s^2"
    source: *gains

sensors:
  imu:
    rate_hz:
      value: 500
      unit: "Hz"
      source: "assumption: output rate of the simulated IMU"
    gyro_noise_density:
      value: 2.44e-4
      unit: "rad/s/sqrt(Hz)"
      source: "Bosch BMI088 datasheet: 0.014 deg/s/sqrt(Hz)"
    gyro_bias_random_walk:
      value: 1.0e-5
      unit: "rad/s^2/sqrt(Hz)"
      source: "assumption: not in the BMI088 datasheet; order of magnitude of MEMS gyros of this class"
    accel_noise_density:
      value: 1.72e-3
      unit: "m/s^2/sqrt(Hz)"
      source: "Bosch BMI088 datasheet: 175 ug/sqrt(Hz)"
    accel_bias_random_walk:
      value: 1.0e-4
      unit: "m/s^3/sqrt(Hz)"
      source: "assumption: not in the BMI088 datasheet; order of magnitude of MEMS accelerometers"
  # External pose, e.g. Lighthouse deck or motion capture.
  pose:
    rate_hz:
      value: 100
      unit: "Hz"
      source: "assumption: external pose update rate, Lighthouse deck order of magnitude"
    sigma_position:
      value: 0.005
      unit: "m"
      source: "assumption: external pose position noise (1 sigma), Lighthouse deck order of magnitude"
    sigma_yaw:
      value: 0.01
      unit: "rad"
      source: "assumption: external pose yaw noise (1 sigma), Lighthouse deck order of magnitude"
    latency:
      value: 0.01
      unit: "s"
      source: "assumption: measurement to estimator delay, Lighthouse deck order of magnitude"
    dropout_probability:
      value: 0.01
      unit: "1"
      source: "assumption: probability that one pose update is lost, Lighthouse deck order of magnitude"
  # Downward range: Flow deck v2, VL53L1x time-of-flight sensor.
  range_down:
    max_range:
      value: 4.0
      unit: "m"
      source: "ST VL53L1x datasheet, long distance mode"
    sigma:
      value: 0.01
      unit: "m"
      source: "assumption: range noise (1 sigma) indoors, VL53L1x order of magnitude"
  # Horizontal ranging, Multi-ranger deck style, generalised to N evenly spaced rays.
  rays:
    count:
      value: 12
      unit: "1"
      source: >-
        assumption: the reward design's 12 obstacle rays (docs/reward-design.md; the Multi-ranger deck itself
        has 4 horizontal sensors)
    max_range:
      value: 4.0
      unit: "m"
      source: "ST VL53L1x datasheet, long distance mode (Multi-ranger deck sensor)"
    sigma:
      value: 0.01
      unit: "m"
      source: "assumption: range noise (1 sigma) indoors, VL53L1x order of magnitude"
  # Loco Positioning, DWM1000 two-way ranging.
  uwb:
    max_range:
      value: 10.0
      unit: "m"
      source: "assumption: indoor range of Loco Positioning (DWM1000) two-way ranging"
    sigma:
      value: 0.10
      unit: "m"
      source: "assumption: two-way ranging noise (1 sigma), DWM1000 order of magnitude"

battery:
  cells:
    value: 1
    unit: "1"
    source: "Bitcraze: single-cell (1S) LiPo"
  capacity:
    value: 250
    unit: "mAh"
    source: "Bitcraze 250 mAh LiPo shipped with the Crazyflie 2.1"
  full_voltage:
    value: 4.2
    unit: "V"
    source: "LiPo full-charge voltage per cell; Bitcraze Crazyflie 2.1 datasheet (1S LiPo, charged to 4.2 V)"
  nominal_voltage:
    value: 3.7
    unit: "V"
    source: "Bitcraze Crazyflie 2.1 datasheet: 250 mAh LiPo, 3.7 V nominal"
  warning_voltage:
    value: 3.8
    unit: "V"
    source: "Crazyswarm2 defaults (per cell)"
  critical_voltage:
    value: 3.7
    unit: "V"
    source: "Crazyswarm2 defaults (per cell)"
  empty_voltage:
    value: 3.0
    unit: "V"
    source: "LiPo discharge cut-off per cell (manufacturers' 3.0 V minimum); the end of the simulated curve"
  hover_current:
    value: 2.1
    unit: "A"
    source: >-
      derived: Bitcraze Crazyflie 2.1 datasheet gives 7 min flight time on the 250 mAh battery;
      0.25 Ah / (7/60 h) = 2.1 A average in hover
  electronics_current:
    value: 0.05
    unit: "A"
    source: "assumption: MCUs and radio with motors off, order of magnitude of the nRF51 + STM32F4 draw"
  internal_resistance:
    value: 0.1
    unit: "ohm"
    source: "assumption: small 1S LiPo cell order of magnitude (gives ~0.2 V sag in hover)"
