"""Seeded generator of random fleet missions (scenario files) for tests and benchmarks.

A *family* names the kind of mission; ``generate(family, n_vehicles, n_tasks,
seed)`` builds one member as a scenario mapping (the YAML file format), parses
it through the real schema (:func:`planning.scenario_schema.parse_scenario`)
and returns both, so a generated mission is a valid scenario file.

Families (``<layout>_<horizon>``):

* layouts
    - ``field``: pillars (boxes from the ground) scattered over a rectangular
      field, 1 m target cubes beside the pillars or in the open, vehicles with
      random speed and acceleration limits, every vehicle allowed everywhere;
    - ``restricted``: as ``field``, but each target allowed to a random subset
      of the vehicles (1 up to all of them);
    - ``turbine``: as ``restricted`` plus a tower with one blade pointing down
      and its two sides (front and back) as blade tasks, like the bundled
      ``wind_turbine`` scenario; ``n_tasks`` counts both blade sides;
    - ``unreachable``: as ``restricted``, but the last target lies in the far
      corner and may only be done by the slowest vehicle, which cannot get
      there and back within the horizon (a mission that cannot be fully done);
* horizons
    - ``loose``: 2.5 times a rough estimate of the balanced mission time
      (about three times the optimal makespan);
    - ``tight``: 0.9 times that estimate (about 1.1 to 1.2 times the optimal
      makespan; some members cannot do every task; never
      below what the hardest single task needs there and back).

Guarantees: every target box is clear of every pillar by at least
:data:`CLEARANCE_M` (so no target lies inside an obstacle), every home is
clear of every pillar and target, homes are at least two separation distances
apart, everything lies inside the workspace. The same arguments always give
the same mission (``numpy.random.default_rng(seed)``).

All positions [m; scenario ENU], times [s], speeds [m/s], accelerations [m/s^2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from planning.scenario import Scenario
from planning.scenario_schema import parse_scenario

#: Layouts and horizons that make up the family names.
LAYOUTS = ("field", "restricted", "turbine", "unreachable")
HORIZONS = ("loose", "tight")
FAMILIES = tuple(f"{lay}_{hor}" for lay in LAYOUTS for hor in HORIZONS)

#: Minimum gap [m] between a target box and a pillar, and between a home and any box.
CLEARANCE_M = 0.6
#: Edge length [m] of a target cube.
TARGET_SIZE_M = 1.0
#: Minimum separation [m] (safety.min_separation) of generated missions.
MIN_SEPARATION_M = 1.0
#: Default sampling period [s] when ``samples_per_vehicle`` is not given.
DEFAULT_DT_S = 0.1
_HORIZON_FACTOR = {"loose": 2.5, "tight": 0.9}


@dataclass(frozen=True)
class GeneratedMission:
    """A generated mission: the file mapping and its parsed scenario.

    Attributes:
        family: family name (``field_loose``, ...).
        seed: the generator seed.
        mapping: the scenario as plain data (write it with ``yaml.safe_dump``).
        scenario: ``parse_scenario(mapping)``.
        estimated_mission_s: the rough balanced mission time the horizon was scaled from [s].
    """

    family: str
    seed: int
    mapping: dict[str, Any]
    scenario: Scenario
    estimated_mission_s: float


def _rest_to_rest_s(distance_m: float, vmax: float, amax: float) -> float:
    """Time [s] of a straight rest-to-rest flight at the limits (trapezoid or triangle profile)."""
    if distance_m <= vmax * vmax / amax:
        return 2.0 * math.sqrt(distance_m / amax)
    return distance_m / vmax + vmax / amax


def _box(lo: np.ndarray, size: np.ndarray) -> tuple[list[float], list[float]]:
    lo_r = [round(float(x), 2) for x in lo]
    return lo_r, [round(lo_r[k] + float(size[k]), 2) for k in range(3)]


def _gap(alo: list[float], ahi: list[float], blo: list[float], bhi: list[float]) -> float:
    """Largest per-axis gap [m] between two boxes (negative: they overlap on every axis)."""
    return max(max(blo[k] - ahi[k], alo[k] - bhi[k]) for k in range(3))


def _point_gap(p: list[float], lo: list[float], hi: list[float]) -> float:
    return max(max(lo[k] - p[k], p[k] - hi[k]) for k in range(3))


def generate_mission(family: str, n_vehicles: int, n_tasks: int, seed: int,
                     samples_per_vehicle: int | None = None) -> GeneratedMission:
    """One member of ``family`` with ``n_vehicles`` vehicles and ``n_tasks`` tasks.

    Args:
        family: one of :data:`FAMILIES`.
        n_vehicles: number of vehicles (>= 1; ``unreachable`` needs >= 2).
        n_tasks: number of tasks (targets, plus 2 blade sides for ``turbine``; >= 1, >= 3 for ``turbine``).
        seed: generator seed.
        samples_per_vehicle: sampling intervals over the horizon (sets dt = horizon / samples);
            default dt = :data:`DEFAULT_DT_S`.

    Raises:
        ValueError: an unknown family or an impossible size, naming it.
    """
    layout, _, horizon_kind = family.rpartition("_")
    if layout not in LAYOUTS or horizon_kind not in HORIZONS:
        raise ValueError(f"unknown mission family {family!r}; known: {', '.join(FAMILIES)}")
    if n_vehicles < 1 or n_tasks < 1:
        raise ValueError(f"family {family}: need n_vehicles >= 1 and n_tasks >= 1, got {n_vehicles}, {n_tasks}")
    if layout == "turbine" and n_tasks < 3:
        raise ValueError(f"family {family}: n_tasks counts the 2 blade sides, so it must be >= 3, got {n_tasks}")
    if layout == "unreachable" and n_vehicles < 2:
        raise ValueError(f"family {family}: needs n_vehicles >= 2 (a slow one and a fast one), got {n_vehicles}")
    if samples_per_vehicle is not None and samples_per_vehicle < 10:
        raise ValueError(f"samples_per_vehicle must be >= 10, got {samples_per_vehicle}")
    rng = np.random.default_rng(seed)
    n_targets = n_tasks - 2 if layout == "turbine" else n_tasks

    # Field: grows with the number of tasks so that density stays similar.
    side = max(12.0, 4.5 * math.sqrt(n_targets + 4))
    width, depth, height = round(side, 1), round(side * rng.uniform(0.8, 1.2), 1), 8.0
    obstacles: list[dict[str, Any]] = []
    boxes: list[tuple[list[float], list[float]]] = []  # pillars (and turbine parts), for clearances

    def free(lo: list[float], hi: list[float], gap: float) -> bool:
        return all(_gap(lo, hi, blo, bhi) >= gap for blo, bhi in boxes)

    blade_map: dict[str, Any] | None = None
    if layout == "turbine":
        # A tower in the middle, the hub on top, one blade pointing down towards the ground (like the bundled one).
        cx, cy = width / 2, depth / 2
        tower = ([round(cx - 0.5, 2), round(cy - 0.5, 2), 0.0], [round(cx + 0.5, 2), round(cy + 0.5, 2), 7.0])
        blade_x = round(cx - 2.0, 2)
        blade = ([round(blade_x - 0.2, 2), round(cy - 0.3, 2), 1.5], [round(blade_x + 0.2, 2), round(cy + 0.3, 2), 7.0])
        for name, (olo, ohi) in (("tower", tower), ("blade1", blade)):
            obstacles.append({"name": name, "min": olo, "max": ohi})
            boxes.append((olo, ohi))
        tip = [blade_x, round(cy, 2), 1.5]
        blade_map = {
            "name": "blade1", "rotor_shaft": [blade_x, round(cy, 2), 7.0], "leading_edge": tip,
            "distance": 2.5, "margin": 1.0,
            "sides": [
                {"name": "blade1_front", "min": [round(blade_x - 3.0, 2), round(cy - 0.5, 2), 0.6],
                 "max": [round(blade_x - 2.0, 2), round(cy + 0.5, 2), 1.6]},
                {"name": "blade1_back", "min": [round(blade_x + 1.0, 2), round(cy + 1.2, 2), 0.6],
                 "max": [round(blade_x + 2.0, 2), round(cy + 2.2, 2), 1.6]},
            ],
        }
        for s in blade_map["sides"]:
            boxes_side = (s["min"], s["max"])
            boxes.append(boxes_side)  # keep targets and homes away from the blade sides too
    n_pillars = int(rng.integers(2, 3 + n_targets // 3))
    for k in range(n_pillars):
        for _ in range(50):
            size = np.array([rng.uniform(0.6, 1.6), rng.uniform(0.6, 1.6), rng.uniform(3.0, height - 1.0)])
            lo = np.array([rng.uniform(2.0, width - 2.0 - size[0]), rng.uniform(2.0, depth - 2.0 - size[1]), 0.0])
            blo, bhi = _box(lo, size)
            if free(blo, bhi, 2.0 * CLEARANCE_M + TARGET_SIZE_M):
                obstacles.append({"name": f"pillar{k + 1}", "min": blo, "max": bhi})
                boxes.append((blo, bhi))
                break
    pillars = list(boxes)

    # Homes: along the south edge (y ~ 1), spread out, 0.5 m above ground.
    homes: list[list[float]] = []
    for _ in range(200 * n_vehicles):
        if len(homes) == n_vehicles:
            break
        p = [round(float(rng.uniform(1.0, width - 1.0)), 2), round(float(rng.uniform(0.8, 2.0)), 2), 0.5]
        if all(math.dist(p, q) >= 2.0 * MIN_SEPARATION_M for q in homes) and all(
                _point_gap(p, lo, hi) >= CLEARANCE_M for lo, hi in boxes):
            homes.append(p)
    if len(homes) < n_vehicles:
        raise ValueError(f"family {family}: could not place {n_vehicles} homes in a {width} m wide field")

    # Vehicles: random limits; the first is the slowest in ``unreachable``.
    vehicles: list[dict[str, Any]] = []
    for k in range(n_vehicles):
        vmax = round(float(rng.uniform(0.7, 1.5)), 2)
        amax = round(float(rng.uniform(0.7, 1.5)), 2)
        if layout == "unreachable" and k == 0:
            vmax, amax = 0.3, 0.5
        vehicles.append({"name": f"uav{k + 1}", "home": homes[k], "max_velocity": vmax,
                         "max_acceleration": amax, "replan_max_velocity": round(2 * vmax, 2),
                         "replan_max_acceleration": round(2 * amax, 2), "mavlink": {"system_id": k + 1}})
    names = [v["name"] for v in vehicles]

    # Targets: half beside a pillar (0.6..1.2 m off one face), the rest in the open.
    targets: list[dict[str, Any]] = []
    tsize = np.full(3, TARGET_SIZE_M)
    home_pts = list(homes)
    for k in range(n_targets):
        far = layout == "unreachable" and k == n_targets - 1
        for attempt in range(500):
            if far:
                lo = np.array([width - 1.0 - TARGET_SIZE_M - 0.05 * attempt, depth - 1.0 - TARGET_SIZE_M, 1.0])
            elif pillars and rng.uniform() < 0.5:
                plo, phi = pillars[int(rng.integers(len(pillars)))]
                axis, sign = int(rng.integers(2)), int(rng.choice([-1, 1]))
                off = rng.uniform(CLEARANCE_M, CLEARANCE_M + 0.6)
                lo = np.array([rng.uniform(plo[0] - 0.5, phi[0] - 0.5), rng.uniform(plo[1] - 0.5, phi[1] - 0.5),
                               rng.uniform(0.5, min(phi[2], height - 1.5))])
                lo[axis] = phi[axis] + off if sign > 0 else plo[axis] - off - TARGET_SIZE_M
            else:
                lo = np.array([rng.uniform(0.5, width - 1.5), rng.uniform(3.0, depth - 1.5), rng.uniform(0.5, 3.0)])
            tlo, thi = _box(lo, tsize)
            inside = all(0.2 <= tlo[j] and thi[j] <= (width, depth, height)[j] - 0.2 for j in range(3))
            clear = all(_gap(tlo, thi, plo, phi) >= CLEARANCE_M for plo, phi in boxes)
            apart = all(_gap(tlo, thi, t["min"], t["max"]) >= 0.0 for t in targets)  # no overlap
            homes_ok = all(_point_gap(p, tlo, thi) >= CLEARANCE_M for p in home_pts)
            if inside and clear and apart and homes_ok:
                break
        else:
            raise ValueError(f"family {family}: could not place target {k + 1} clear of the pillars")
        entry: dict[str, Any] = {"name": f"T{k + 1}", "min": tlo, "max": thi}
        if rng.uniform() < 0.5:
            entry["yaw"] = round(float(rng.uniform(-math.pi, math.pi)), 3)
        if far:
            entry["vehicles"] = [names[0]]
        elif layout == "unreachable":
            # The slow vehicle never does a task alone (only the far one), so the rest stays doable.
            m = int(rng.integers(1, n_vehicles))
            pick = rng.choice(names[1:], size=m, replace=False).tolist()
            if rng.uniform() < 0.5:
                pick.append(names[0])
            entry["vehicles"] = sorted(pick, key=names.index)
        elif layout != "field" and n_vehicles > 1:
            m = int(rng.integers(1, n_vehicles + 1))
            entry["vehicles"] = sorted(rng.choice(names, size=m, replace=False).tolist(),
                                       key=names.index)
        targets.append(entry)
    if blade_map is not None and n_vehicles > 1:
        m = int(rng.integers(1, n_vehicles + 1))
        blade_map["vehicles"] = sorted(rng.choice(names, size=m, replace=False).tolist(), key=names.index)

    estimate, hardest = _estimate_mission_s(vehicles, targets, blade_map, exclude_far=layout == "unreachable")
    horizon = max(_HORIZON_FACTOR[horizon_kind] * estimate, 1.1 * hardest)
    if layout == "unreachable":
        slow = vehicles[0]
        far_t = targets[-1]
        there = _rest_to_rest_s(math.dist(slow["home"], far_t["min"]), slow["max_velocity"], slow["max_acceleration"])
        # Keep the far target out of reach: the slow vehicle needs > 2 * there (+ dwell) for it.
        horizon = min(horizon, 1.5 * there)
        horizon = max(horizon, 1.1 * hardest)
        if 2 * there + 1.0 <= horizon:
            raise ValueError(f"family {family}: seed {seed} gives a reachable far target; use another seed")
    horizon = float(math.ceil(horizon))
    if samples_per_vehicle is None:
        dt = DEFAULT_DT_S
    else:
        dt = horizon / samples_per_vehicle
    mapping: dict[str, Any] = {
        "name": f"{family}_{n_vehicles}x{n_tasks}_s{seed}",
        "description": f"generated: family {family}, {n_vehicles} vehicles, {n_tasks} tasks, seed {seed}",
        "timing": {"dt": dt, "horizon": horizon, "inspect_time": 1.0, "blade_time": 1.5},
        "workspace": {"min": [0.0, 0.0, 0.0], "max": [width, depth, height]},
        "obstacles": obstacles,
        "targets": targets,
        "vehicles": vehicles,
        "safety": {"min_separation": MIN_SEPARATION_M, "robustness_margin": 0.1},
        "replan": {"threshold": 1.0},
    }
    if blade_map is not None:
        mapping["blades"] = [blade_map]
    scenario = parse_scenario(mapping, f"<generated {mapping['name']}>")
    return GeneratedMission(family, seed, mapping, scenario, estimate)


def generate(family: str, n_vehicles: int, n_tasks: int, seed: int,
             samples_per_vehicle: int | None = None) -> Scenario:
    """The parsed scenario of :func:`generate_mission` (see there)."""
    return generate_mission(family, n_vehicles, n_tasks, seed, samples_per_vehicle).scenario


def _estimate_mission_s(vehicles: list[dict[str, Any]], targets: list[dict[str, Any]],
                        blade: dict[str, Any] | None, *, exclude_far: bool) -> tuple[float, float]:
    """A rough balanced mission time [s] and the hardest single task's there-and-back time [s].

    Balanced time: a nearest-neighbour tour through every task centre from the
    fleet's mean home, at the fleet's mean limits, plus the dwells, split over
    the vehicles, plus the mean home-to-task flight.
    """
    centres = [np.add(t["min"], t["max"]) / 2 for t in (targets[:-1] if exclude_far else targets)]
    dwell = [1.0] * len(centres)
    allowed = [t.get("vehicles") for t in (targets[:-1] if exclude_far else targets)]
    if blade is not None:
        for s in blade["sides"]:
            centres.append(np.add(s["min"], s["max"]) / 2)
            dwell.append(1.5)
            allowed.append(blade.get("vehicles"))
    v = float(np.mean([x["max_velocity"] for x in vehicles]))
    a = float(np.mean([x["max_acceleration"] for x in vehicles]))
    home = np.mean([x["home"] for x in vehicles], axis=0)
    left = list(range(len(centres)))
    here = home
    tour = 0.0
    while left:
        k = min(left, key=lambda i: float(np.linalg.norm(centres[i] - here)))
        tour += _rest_to_rest_s(float(np.linalg.norm(centres[k] - here)), v, a) + dwell[k]
        here = centres[k]
        left.remove(k)
    reach = float(np.mean([_rest_to_rest_s(float(np.linalg.norm(c - home)), v, a) for c in centres])) if centres else 0
    balanced = tour / len(vehicles) + 2 * reach
    by_name = {x["name"]: x for x in vehicles}
    hardest = 0.0
    for c, d, allow in zip(centres, dwell, allowed, strict=True):
        best = math.inf
        for name in allow or list(by_name):
            x = by_name[name]
            t = 2 * _rest_to_rest_s(float(np.linalg.norm(c - np.asarray(x["home"]))), x["max_velocity"],
                                    x["max_acceleration"]) + d
            best = min(best, t)
        hardest = max(hardest, best)
    return balanced, hardest
