# Two drones, three targets, one pillar: a small mission for fast tests and
# examples (all geometry invented). Frame: local ENU (x east, y north, z up) [m].
#
# Feasibility: a rest-to-rest flight at the limits (uav1: T1 T2; uav2: T3)
# hovering at the box centres, takes about 6.7 s and 5.2 s of the 8 s horizon
# (5.2 s and 4.2 s entering each box at its nearest point); boxes visited by different
# drones are at least 1.6 m apart.
name: two_drones
description: Two drones (one PX4, one ArduPilot) inspect three areas beside a pillar.
origin: {lat: 47.3977, lon: 8.5456, alt: 488.0}
timing: {dt: 0.1, horizon: 8.0, inspect_time: 1.0}
workspace: {min: [0, 0, 0], max: [6, 6, 4]}

obstacles:
  - {name: pillar, min: [2.6, 2.6, 0.0], max: [3.4, 3.4, 3.0]}

targets:
  - {name: T1, min: [1.0, 2.2, 0.6], max: [2.0, 3.2, 1.6], yaw: 0.0}                 # west of the pillar, heading east
  - {name: T2, min: [2.2, 1.0, 0.6], max: [3.2, 2.0, 1.6], yaw: 1.5708, vehicles: [uav1]} # south of it, heading north
  - {name: T3, min: [3.6, 3.6, 1.0], max: [4.6, 4.6, 2.0], yaw: -2.3562}             # north-east corner, heading south-west

vehicles:
  - name: uav1
    home: [2.0, 2.0, 0.5]
    max_velocity: 1.0
    max_acceleration: 1.5
    replan_max_velocity: 2.0
    replan_max_acceleration: 4.0
    mavlink: {system_id: 1, autopilot: px4}
  - name: uav2
    home: [4.5, 4.5, 0.5]
    max_velocity: [1.0, 1.0, 0.8]    # per axis: a slower climb
    max_acceleration: 1.0
    replan_max_velocity: [2.0, 2.0, 1.5]
    replan_max_acceleration: 4.0
    mavlink: {system_id: 2, autopilot: ardupilot}

safety: {min_separation: 1.0, robustness_margin: 0.1}
smoothing: 10
replan: {threshold: 0.8}
