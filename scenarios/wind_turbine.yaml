# Wind-turbine inspection mock-up: paper section 5.1 and Table 2.
#
# From the paper (kept exactly):
#   - timing Ts 0.05 s, T_N 13 s, T_ins 1 s, T_bla 1.5 s; 8 m x 20 m x 14 m area;
#   - three heterogeneous drones, max velocity {1, 0.7, 1} m/s and max acceleration
#     {1, 0.7, 1} m/s^2 (symmetric bounds), replanner limits 2 m/s and 5 m/s^2;
#   - Gamma_dis 1 m, zeta 0.2, lambda 10, eta 1 m, Gamma_bla 2.5 m, epsilon 1 m,
#     weights ws 2, obs 4, dis 3, tr 1, bla 1, hm 1;
#   - nine pylon targets, one blade with two sides; the turbine is 12 m tall and
#     12 m wide, its blade 7 m from rotor shaft to leading edge.
#
# Invented (the figures are not available), chosen so that the mission is
# physically doable in 13 s at the drones' limits:
#   - the layout: the rotor faces west (-x), so its 12 m span lies along y;
#     hub at 8.5 m on a 1 m square tower at x 4.6..5.6, y 9.5..10.5; the
#     inspected blade points straight down (tip 1.5 m above ground), the two
#     others point up at +-60 degrees (tips at 12 m, y 3.9 and 16.1);
#   - all obstacle boxes (blade boxes are conservative bounding boxes);
#   - the nine targets: in 13 s at 1 m/s (0.7 m/s for uav2) with 1 s dwell per
#     target and a return home, a drone cannot climb to the nacelle (8.5 m) and
#     back, so all inspection areas are 1 m boxes 0.6..2.6 m above ground: on
#     the tower's lower faces (0.4..0.5 m off them) and around the blade tip.
#     They form three clusters of adjacent boxes, one beside each home; a
#     rest-to-rest flight at the drones' limits (uav1: T8 T7 T9 front; uav2:
#     T1 T2 T3; uav3: back T5 T4 T6), entering each box at its nearest point
#     (0.25 m inside), takes 12.2, 10.4 and 12.5 s. Hovering at every box
#     centre instead would take about 14.6, 13.1 and 14.1 s (too long), which
#     is why the seed enters each box at a point near its edge and counts the
#     braking inside the box towards the dwell (routes 10.5, 9.5 and 10.8 s;
#     docs/milp_seed.md). Boxes of different clusters are at least 1 m apart;
#   - the blade sides: 1 m boxes beside the leading edge, upwind (front) and
#     downwind beside the tower (back), inside the 2.5 +- 1 m band;
#   - the homes (0.5 m above ground, near the turbine), the capabilities
#     (who may do what), the targets' inspection headings, the geodetic origin
#     (an open field near Prague) and the MAVLink system ids.
#
# Frame: local ENU (x east, y north, z up) [m]; yaw [rad, ENU: 0 = east, CCW].
name: wind_turbine_mockup
description: >-
  Paper section 5.1: three heterogeneous drones inspect nine pylon areas and
  both sides of one blade of a 12 m wind-turbine mock-up in 13 s.
origin: {lat: 50.1023, lon: 14.3924, alt: 250.0}
timing: {dt: 0.05, horizon: 13.0, inspect_time: 1.0, blade_time: 1.5}
workspace: {min: [0, 0, 0], max: [8, 20, 14]}

obstacles:
  - {name: tower,   min: [4.6, 9.5, 0.0], max: [5.6, 10.5, 8.0]}
  - {name: nacelle, min: [2.7, 9.4, 8.0], max: [6.4, 10.6, 9.0]}   # with hub and spinner
  - {name: blade1,  min: [2.8, 9.7, 1.5], max: [3.2, 10.3, 8.5]}   # the inspected blade, pointing down
  - {name: blade2,  min: [2.8, 10.3, 8.5], max: [3.2, 16.1, 12.0]} # pointing up-north
  - {name: blade3,  min: [2.8, 3.9, 8.5], max: [3.2, 9.7, 12.0]}   # pointing up-south

targets:
  # Three clusters of 1 m boxes 0.6..2.6 m above ground, one near each home.
  # South face of the tower (door, lower section, south-east corner).
  - {name: T1, min: [4.6, 8.0, 0.6], max: [5.6, 9.0, 1.6], yaw: 1.5708, vehicles: [uav2, uav1]}   # heading north
  - {name: T2, min: [4.6, 8.0, 1.6], max: [5.6, 9.0, 2.6], yaw: 1.5708, vehicles: [uav2]}         # heading north
  - {name: T3, min: [5.6, 8.0, 0.6], max: [6.6, 9.0, 1.6], yaw: 2.3562, vehicles: [uav2, uav3]}   # heading north-west
  # East face, north face and north-east corner of the tower.
  - {name: T4, min: [6.0, 10.0, 0.6], max: [7.0, 11.0, 1.6], yaw: 3.1416, vehicles: [uav3, uav2]} # heading west
  - {name: T5, min: [5.0, 11.0, 0.6], max: [6.0, 12.0, 1.6], yaw: -1.5708, vehicles: [uav3]}      # heading south
  - {name: T6, min: [6.0, 11.0, 0.6], max: [7.0, 12.0, 1.6], yaw: -2.3562, vehicles: [uav3, uav1]} # heading south-west
  # Around the blade tip (leading edge), upwind.
  - {name: T7, min: [1.1, 9.5, 0.6], max: [2.1, 10.5, 1.6], yaw: 0.0, vehicles: [uav1, uav3]}     # heading east
  - {name: T8, min: [1.1, 8.5, 0.6], max: [2.1, 9.5, 1.6], yaw: 0.7854, vehicles: [uav1]}         # heading north-east
  - {name: T9, min: [1.1, 10.5, 0.6], max: [2.1, 11.5, 1.6], yaw: -0.7854, vehicles: [uav1, uav2]} # heading south-east

blades:
  - name: blade1
    rotor_shaft: [3.0, 10.0, 8.5]
    leading_edge: [3.0, 10.0, 1.5]   # 7 m blade, pointing down
    distance: 2.5
    margin: 1.0
    vehicles: [uav1, uav3]
    sides:
      # Both covering regions lie beside the leading edge, in the 1.5..3.5 m band.
      - {name: blade1_front, min: [0.1, 9.5, 0.6], max: [1.1, 10.5, 1.6]}   # upwind face
      - {name: blade1_back,  min: [4.0, 11.0, 0.6], max: [5.0, 12.0, 1.6]}  # downwind face, beside the tower

vehicles:
  - name: uav1
    home: [0.6, 9.0, 0.5]
    max_velocity: 1.0
    max_acceleration: 1.0
    replan_max_velocity: 2.0
    replan_max_acceleration: 5.0
    mavlink: {system_id: 1, autopilot: px4}
  - name: uav2
    home: [5.6, 7.4, 0.5]
    max_velocity: 0.7
    max_acceleration: 0.7
    replan_max_velocity: 2.0
    replan_max_acceleration: 5.0
    mavlink: {system_id: 2, autopilot: px4}
  - name: uav3
    home: [5.5, 12.5, 0.5]
    max_velocity: 1.0
    max_acceleration: 1.0
    replan_max_velocity: 2.0
    replan_max_acceleration: 5.0
    mavlink: {system_id: 3, autopilot: px4}

safety: {min_separation: 1.0, robustness_margin: 0.2}
smoothing: 10
weights: {workspace: 2, obstacles: 4, separation: 3, targets: 1, blades: 1, home: 1}
replan: {threshold: 1.0}
