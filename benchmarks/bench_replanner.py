"""Replanner benchmark: compute time of one event-triggered replan (paper section 4.3).

Plans the bundled wind-turbine scenario (``--plan PLAN.json`` to use a saved
plan instead; by default the MILP seed plan, ``--full`` for the optimised
one), builds one :class:`planning.replanner.Replanner` per vehicle (build time
reported apart: it happens before take-off), then replans ``--events`` random
disturbances: a vehicle picked at random, an event time uniform over the
horizon (leaving at least 1 s), the planned state displaced by ``--offset``
metres in a random direction (redrawn until the point is inside the
workspace and outside the obstacles: a gust does not push a drone into the
ground) with the planned velocity plus up to 0.5 m/s of random velocity error.

Per replan: wall time of ``replan()`` (perf_counter), CPU time of this process
(process_time; less disturbed by other load on a shared machine), IPOPT's own
time, attempts, status. Target: median wall time < 100 ms.

Run: ``.venv/bin/python benchmarks/bench_replanner.py [--events 50] [--seed 0] [--quick]``.
Writes ``benchmarks/results/replanner.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.scenario_file import load_scenario  # noqa: E402
from planning.plan import Plan, plan_from_document  # noqa: E402
from planning.replanner import Replanner, ReplanOptions, ReplanStatus  # noqa: E402

TARGET_MEDIAN_MS = 100.0


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    a = np.asarray(values) * 1000.0
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean())}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "wind_turbine.yaml"))
    ap.add_argument("--plan", help="a saved stl-fleet-plan/1 JSON (default: plan the scenario now)")
    ap.add_argument("--full", action="store_true", help="plan with the optimizer, not only the MILP seed")
    ap.add_argument("--events", type=int, default=50)
    ap.add_argument("--offset", type=float, default=1.5, help="displacement from the plan [m]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--knot-spacing", type=float, default=ReplanOptions().knot_spacing_s,
                    help="optimisation knot spacing [s] (ReplanOptions.knot_spacing_s)")
    ap.add_argument("--quick", action="store_true", help="10 events (a smoke run)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "replanner.json"))
    args = ap.parse_args(argv)
    n_events = 10 if args.quick else args.events

    scenario = load_scenario(args.scenario)
    t0 = time.perf_counter()
    plan: Plan
    if args.plan:
        plan = plan_from_document(json.loads(Path(args.plan).read_text()))
        plan_source = args.plan
    else:
        from planning.pipeline import plan_mission

        plan = plan_mission(scenario, seed_only=not args.full)
        plan_source = "plan_mission(full)" if args.full else "plan_mission(seed_only)"
    plan_s = time.perf_counter() - t0
    print(f"plan ({plan_source}) in {plan_s:.1f} s, exact robustness {plan.robustness.exact:.3f}", flush=True)

    build: dict[str, float] = {}
    replanners: dict[str, Replanner] = {}
    for name in scenario.vehicle_names:
        t0 = time.perf_counter()
        replanners[name] = Replanner(scenario, plan, name, options=ReplanOptions(knot_spacing_s=args.knot_spacing))
        build[name] = time.perf_counter() - t0
    print("build [s]: " + ", ".join(f"{k} {v:.2f} ({replanners[k].build_count} problems)" for k, v in build.items()))

    rng = np.random.default_rng(args.seed)
    horizon = scenario.timing.horizon_s
    rows: list[dict[str, Any]] = []
    for _ in range(n_events):
        name = str(rng.choice(scenario.vehicle_names))
        traj = plan.vehicles[name].trajectory
        t_event = float(rng.uniform(0.2, horizon - 1.0))
        s = traj.sample(t_event)
        # A gust pushes the vehicle somewhere it can physically be: inside the
        # workspace, outside every obstacle (redraw the direction otherwise).
        for _ in range(100):
            d = rng.normal(size=3)
            d *= args.offset / np.linalg.norm(d)
            p = np.asarray(s.position_enu_m) + d
            if scenario.workspace.contains(p) and not any(b.contains(p) for b in scenario.obstacles):
                break
        dv = rng.normal(size=3)
        dv *= rng.uniform(0.0, 0.5) / np.linalg.norm(dv)
        pos = np.asarray(s.position_enu_m) + d
        vel = np.asarray(s.velocity_enu_mps) + dv
        w0, c0 = time.perf_counter(), time.process_time()
        r = replanners[name].replan(t_event, pos, vel)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        rows.append({
            "vehicle": name, "t_event_s": t_event, "status": r.status.value, "wall_s": wall, "cpu_s": cpu,
            "ipopt_s": r.solve_time_s, "attempts": r.attempts, "rejoin_s": r.rejoin_time_s,
            "margin_m": None if not r.ok else r.margin_m,
            "min_safety_margin_m": min(r.margins.values()) if r.margins else None,
            "message": r.message,
        })
        print(f"{name} t={t_event:5.2f} {r.status.name:10s} {wall * 1000:6.1f} ms ({r.attempts} solves) "
              f"{r.message[:110]}", flush=True)

    walls = [r["wall_s"] for r in rows]
    ok = [r for r in rows if r["status"] == ReplanStatus.OK.value]
    summary = {
        "wall": _stats(walls),
        "cpu": _stats([r["cpu_s"] for r in rows]),
        "ipopt": _stats([r["ipopt_s"] for r in rows]),
        "wall_ok_only": _stats([r["wall_s"] for r in ok]),
        "status_counts": {s.value: sum(r["status"] == s.value for r in rows) for s in ReplanStatus},
        "target_median_ms": TARGET_MEDIAN_MS,
        "meets_target": bool(np.median(walls) * 1000 < TARGET_MEDIAN_MS),
    }
    result = {
        "benchmark": "replanner",
        "scenario": scenario.name,
        "plan_source": plan_source,
        "plan_time_s": plan_s,
        "events": n_events,
        "offset_m": args.offset,
        "knot_spacing_s": args.knot_spacing,
        "seed": args.seed,
        "build_s": build,
        "buckets": {k: list(v.bucket_sizes) for k, v in replanners.items()},
        "summary": summary,
        "runs": rows,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "loadavg": list(os.getloadavg())},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    w = summary["wall"]
    print(f"replan wall median {w['median_ms']:.1f} ms, p90 {w['p90_ms']:.1f} ms; "
          f"cpu median {summary['cpu']['median_ms']:.1f} ms; status {summary['status_counts']}; -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
