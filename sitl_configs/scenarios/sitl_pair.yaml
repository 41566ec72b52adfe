# Two drones, two targets each: geometry sized for real autopilot estimators
# (SITL: PX4 SIH reports ~0.3 m 1-sigma per axis, ArduCopter's GPS 0.3 m), so
# that every requirement's margin can exceed the estimate's accuracy and a
# flight can be verified, not only "not violated". tests/test_sitl.py flies it
# on 1 (uav1 alone) and 2 vehicles of each firmware, changing only the
# autopilot and system ids. The origin is SIH's and ArduCopter SITL's default
# home. Frame: local ENU [m].
#
# Feasibility: each drone's rest-to-rest route home -> its two boxes -> home at
# 1.5 m/s takes about 14 s of the 24 s horizon.
name: sitl_pair
description: Two drones inspect two wide areas each, 6 m apart, at a safe height.
origin: {lat: 47.397742, lon: 8.545594, alt: 488.0}
timing: {dt: 0.1, horizon: 24.0, inspect_time: 2.0}
workspace: {min: [-4, -4, 0], max: [16, 14, 6]}

targets:
  - {name: A1, min: [-1.5, 4.0, 1.8], max: [1.5, 7.0, 4.2], vehicles: [uav1]}
  - {name: A2, min: [2.5, 4.0, 1.8], max: [5.5, 7.0, 4.2], vehicles: [uav1]}
  - {name: B1, min: [6.5, 4.0, 1.8], max: [9.5, 7.0, 4.2], vehicles: [uav2]}
  - {name: B2, min: [10.5, 4.0, 1.8], max: [13.5, 7.0, 4.2], vehicles: [uav2]}

vehicles:
  - name: uav1
    home: [0.0, 0.0, 1.5]
    home_radius: 1.5
    max_velocity: 1.5
    max_acceleration: 1.0
    replan_max_velocity: 2.5
    replan_max_acceleration: 2.5
    mavlink: {system_id: 1, autopilot: px4, setpoint_lead: 0.8}  # PX4 SIH lags ~0.8 s (sitl_configs/README.md)
  - name: uav2
    home: [12.0, 0.0, 1.5]
    home_radius: 1.5
    max_velocity: 1.5
    max_acceleration: 1.0
    replan_max_velocity: 2.5
    replan_max_acceleration: 2.5
    mavlink: {system_id: 2, autopilot: px4, setpoint_lead: 0.8}

safety: {min_separation: 2.0, robustness_margin: 0.5}
smoothing: 10
replan: {threshold: 1.0}
