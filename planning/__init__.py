"""Pure planning core: scenario model, STL robustness, MILP seeding, optimizer, replanner.

Nothing in this package reads files, opens sockets, reads a clock or prints.
All coordinates are in the scenario's local ENU frame [m], times in seconds
from mission start, angles in radians (ENU yaw: 0 = facing east, CCW positive).
"""
