# One drone, two targets, no obstacles: the smallest useful mission, for fast
# tests and examples (all geometry invented). Frame: local ENU [m].
#
# Feasibility: a rest-to-rest flight home -> T1 -> T2 -> home at the limits,
# hovering at the box centres, takes about 4.7 s of the 6 s horizon (3.3 s
# when entering each box at its nearest point).
name: single_drone
description: One drone inspects two neighbouring areas and returns home.
timing: {dt: 0.1, horizon: 6.0, inspect_time: 0.5}
workspace: {min: [0, 0, 0], max: [4, 4, 3]}

targets:
  - {name: T1, min: [1.2, 1.2, 0.6], max: [2.2, 2.2, 1.6], yaw: 0.0}
  - {name: T2, min: [1.2, 2.2, 0.6], max: [2.2, 3.2, 1.6]}      # any heading

vehicles:
  - name: uav1
    home: [1.7, 2.2, 0.5]
    max_velocity: 1.0
    max_acceleration: 2.0
    replan_max_velocity: 2.0
    replan_max_acceleration: 4.0
    mavlink: {system_id: 1}

safety: {min_separation: 1.0, robustness_margin: 0.1}
