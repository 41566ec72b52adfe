"""Planning benchmark: median stage times and robustness of the bundled scenarios,
and how the plan time grows with vehicles, targets and horizon samples.

Run: ``.venv/bin/python benchmarks/bench_planning.py [--runs 5] [--quick]``.
Writes ``benchmarks/results/planning.json``. Stage times come from the plan's
own ``solver`` record (MILP, seed, optimizer build and solve); ``wall_s`` is the
whole ``plan_mission`` call measured here. The machine is shared: medians.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.scenario_file import load_scenario  # noqa: E402
from planning.pipeline import plan_mission  # noqa: E402
from planning.scenario import (  # noqa: E402
    Box,
    MavlinkConfig,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
    Weights,
)


def _flatten_stages(solver: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key, value in solver.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key.endswith("_s"):
            out[key] = float(value)
        elif isinstance(value, dict):
            for k2, v2 in _flatten_stages(value).items():
                out[f"{key}.{k2}"] = v2
    return out


def measure(scenario: Scenario, runs: int, **kwargs: Any) -> dict[str, Any]:
    """Plan ``scenario`` ``runs`` times; medians of every stage time and robustness."""
    walls: list[float] = []
    stages: dict[str, list[float]] = {}
    exact: list[float] = []
    smooth: list[float] = []
    iterations: list[float] = []
    for _ in range(runs):
        t0 = time.perf_counter()
        plan = plan_mission(scenario, **kwargs)
        walls.append(time.perf_counter() - t0)
        for k, v in _flatten_stages(dict(plan.solver)).items():
            stages.setdefault(k, []).append(v)
        exact.append(plan.robustness.exact)
        smooth.append(plan.robustness.smooth)
        it = plan.solver.get("iterations")
        if isinstance(it, (int, float)):
            iterations.append(float(it))
    return {
        "runs": runs,
        "wall_s_median": statistics.median(walls),
        "wall_s_all": walls,
        "stages_median_s": {k: statistics.median(v) for k, v in sorted(stages.items())},
        "iterations_median": statistics.median(iterations) if iterations else None,
        "exact_median": statistics.median(exact),
        "exact_min": min(exact),
        "smooth_median": statistics.median(smooth),
        "robustness_margin": scenario.safety.robustness_margin,
        "samples": scenario.timing.n_steps + 1,
        "vehicles": len(scenario.vehicles),
        "tasks": len(scenario.targets) + sum(len(b.sides) for b in scenario.blades),
    }


def synthetic_fleet(n_vehicles: int, targets_per_vehicle: int, horizon_s: float, dt_s: float) -> Scenario:
    """A row of vehicles, each with targets ahead of it: a scaling family with no tricks."""
    spacing = 3.0
    vehicles = []
    targets = []
    for i in range(n_vehicles):
        x = 1.5 + spacing * i
        vehicles.append(
            Vehicle(
                name=f"uav{i + 1}",
                home_enu_m=(x, 1.0, 0.5),
                home_radius_m=0.5,
                max_velocity_mps=(1.0, 1.0, 1.0),
                max_acceleration_mps2=(1.0, 1.0, 1.0),
                replan_max_velocity_mps=(2.0, 2.0, 2.0),
                replan_max_acceleration_mps2=(5.0, 5.0, 5.0),
                mavlink=MavlinkConfig(system_id=i + 1),
            )
        )
        for j in range(targets_per_vehicle):
            c = (x, 3.0 + 2.0 * j, 1.5)
            targets.append(
                Target(
                    name=f"T{i + 1}_{j + 1}",
                    region=Box(f"T{i + 1}_{j + 1}", (c[0] - 0.5, c[1] - 0.5, c[2] - 0.5), (c[0] + 0.5, c[1] + 0.5, c[2] + 0.5)),
                    yaw_enu_rad=None,
                    vehicles=(f"uav{i + 1}",),
                )
            )
    width = 1.5 + spacing * n_vehicles
    return Scenario(
        name=f"synthetic_{n_vehicles}v_{targets_per_vehicle}t_{int(round(horizon_s / dt_s))}n",
        timing=Timing(dt_s=dt_s, horizon_s=horizon_s, inspect_time_s=1.0, blade_time_s=1.5),
        workspace=Box("workspace", (0.0, 0.0, 0.0), (width, 4.0 + 2.0 * targets_per_vehicle, 4.0)),
        vehicles=tuple(vehicles),
        safety=Safety(min_separation_m=1.0, robustness_margin=0.2),
        replan=ReplanConfig(threshold_m=1.0),
        smoothing=10.0,
        weights=Weights(),
        targets=tuple(targets),
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="fewer runs and sizes (a smoke run)")
    ap.add_argument("-o", "--output", default=str(ROOT / "benchmarks" / "results" / "planning.json"))
    args = ap.parse_args()
    runs = 2 if args.quick else args.runs
    result: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine()},
        "scenarios": {},
        "scaling": {},
    }
    for path in sorted((ROOT / "scenarios").glob("*.yaml")):
        sc = load_scenario(path)
        for label, kwargs in (("plan", {}), ("seed_only", {"seed_only": True}), ("weighted", {"weighted": True})):
            if args.quick and label == "weighted":
                continue
            key = f"{path.stem}:{label}"
            result["scenarios"][key] = measure(sc, runs, **kwargs)
            r = result["scenarios"][key]
            print(f"{key:34s} wall {r['wall_s_median']:.3f} s  exact {r['exact_median']:+.3f}  stages {r['stages_median_s']}", flush=True)
    families = {
        # Horizons leave each vehicle about 40 % slack over its rest-to-rest route,
        # so every size is feasible and the figures compare like with like.
        "vehicles": [synthetic_fleet(n, 2, 12.0, 0.05) for n in (1, 2, 4, 6)],
        "targets_per_vehicle": [synthetic_fleet(2, k, 4.0 + 4.5 * k, 0.05) for k in (1, 2, 3)],
        "horizon_samples": [synthetic_fleet(2, 2, 12.0, dt) for dt in (0.1, 0.05, 0.025)],
    }
    for family, scs in families.items():
        rows = []
        for sc in scs if not args.quick else scs[:2]:
            r = measure(sc, max(1, runs // 2) if not args.quick else 1)
            rows.append({"scenario": sc.name, **r})
            print(f"{family:20s} {sc.name:30s} wall {r['wall_s_median']:.3f} s exact {r['exact_median']:+.3f}", flush=True)
        result["scaling"][family] = rows
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
