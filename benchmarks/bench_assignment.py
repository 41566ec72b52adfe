"""Task-assignment benchmark: solvers against proven optima, scaling, and the issue's table cases.

Run: ``.venv/bin/python benchmarks/bench_assignment.py [--runs 3] [--quick]``.
Writes ``benchmarks/results/assignment.json`` and (once, or with ``--prove``)
``benchmarks/results/assignment_optima.json``.

Instances come from ``tests/mission_families.py`` (fixed seeds). For each one
the routing problem (edge costs, :func:`planning.milp.routing_instance`) is
built once (its time is reported as ``build_s``); the solvers then run on the
same problem under the default time limit
(:func:`planning.milp.default_time_limit_s`):

* ``routing``: the default assigner (the exact DP of :mod:`planning.routing_exact`
  for <= 12 nodes, proven optimal unless out of time; else the regret
  construction + ruin-and-recreate search with its pairwise polish);
* ``ortools``: OR-Tools routing with guided local search (``--assigner ortools``);
* ``search``: the search alone, also on <= 12 nodes;
* ``milp``: the paper's MILP in cvxpy/HiGHS with the same time limit (the
  baseline; "none" when HiGHS has no incumbent by then).

Optima (instances of at most 12 tasks): the stored ones were proven by the
exact DP as it was on main 43e7d58 (a plain implementation: Held-Karp per
vehicle, the split over every makespan cap from the smallest; 4-16 s per
12-task instance), so the default's ratio of 1.0000 is a check of the
vectorised DP against an independent implementation. ``--prove`` recomputes
them with the current DP, cross-checked on 8 tasks by a long MILP run
(HiGHS, mip_rel_gap 1e-6, up to ``--milp-proof-s`` seconds). Times are
medians over ``--runs`` runs on a shared 2-core machine; the load average
is recorded.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.scenario_file import load_scenario  # noqa: E402
from planning.errors import InfeasibleError  # noqa: E402
from planning.milp import (  # noqa: E402
    Assigner,
    _restrict,
    _solve,
    default_time_limit_s,
    routing_instance,
    solve_routing,
)
from planning.routing import RoutingProblem, lower_bound, screen_nodes, solve_ortools  # noqa: E402
from planning.routing_exact import solve_exact  # noqa: E402
from planning.routing_search import search  # noqa: E402
from planning.scenario_schema import parse_scenario, scenario_to_mapping  # noqa: E402
from tests.mission_families import generate_mission  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
SMALL_FAMILIES = ("field_loose", "field_tight", "restricted_loose", "restricted_tight", "turbine_loose",
                  "turbine_tight")
LARGE_FAMILIES = ("field_loose", "restricted_tight", "turbine_tight")


def _problem(scenario: Any) -> tuple[RoutingProblem, list[int], float]:
    t0 = time.perf_counter()
    inst = routing_instance(scenario)
    build = time.perf_counter() - t0
    horizon = scenario.timing.n_steps * scenario.timing.dt_s
    p = RoutingProblem(inst.costs, inst.visit_node, inst.node_names, dict.fromkeys(scenario.vehicle_names, horizon))
    return p, list(screen_nodes(p).kept), build


def _milp(p: RoutingProblem, nodes: list[int], limit: float, gap: float = 1e-4) -> dict[str, Any]:
    sub = _restrict(p, nodes)
    t0 = time.perf_counter()
    try:
        sol = solve_routing(sub.costs, sub.visit_node, sub.node_names, route_limits_s=p.limits_s,
                            objective=p.objective, total_time_weight=p.total_time_weight, time_limit_s=limit,
                            mip_rel_gap=gap)
    except InfeasibleError:
        return {"time_s": time.perf_counter() - t0, "objective_s": None, "dropped": None, "proven": False}
    routes = {d: tuple(sub.visits[k] for k in r) for d, r in sol.routes.items()}
    value = p.value({d: p.route_cost(d, r) for d, r in routes.items()})
    return {"time_s": time.perf_counter() - t0, "objective_s": value, "dropped": 0, "proven": sol.proven}


def _run(kind: str, p: RoutingProblem, nodes: list[int], limit: float) -> dict[str, Any]:
    t0 = time.perf_counter()
    if kind == "routing":
        r = _solve(p, nodes, Assigner.ROUTING, limit, None, time.perf_counter, 30)
    elif kind == "ortools":
        r = solve_ortools(p, nodes, time_limit_s=limit)
    elif kind == "search":
        r = search(p, nodes, time_limit_s=limit, clock=time.perf_counter, bound_s=lower_bound(p, nodes))
    else:
        return _milp(p, nodes, limit)
    return {"time_s": time.perf_counter() - t0, "objective_s": r.objective, "dropped": len(r.dropped_nodes),
            "bound_s": r.lower_bound, "gap": r.gap, "proven": r.optimal}


def _median_runs(kind: str, p: RoutingProblem, nodes: list[int], limit: float, runs: int) -> dict[str, Any]:
    rows = [_run(kind, p, nodes, limit) for _ in range(runs)]
    out = dict(rows[len(rows) // 2])
    out["time_s"] = statistics.median(r["time_s"] for r in rows)
    objs = [r["objective_s"] for r in rows if r["objective_s"] is not None]
    out["objective_s"] = statistics.median(objs) if objs else None
    out["worst_objective_s"] = max(objs) if objs else None
    return out


def _key(family: str, nv: int, nt: int, seed: int) -> str:
    return f"{family}/{nv}x{nt}/s{seed}"


def optimality(runs: int, quick: bool, prove: bool, milp_proof_s: float) -> dict[str, Any]:
    optima_path = RESULTS / "assignment_optima.json"
    optima: dict[str, Any] = json.loads(optima_path.read_text()) if optima_path.exists() and not prove else {}
    sizes = [(4, 8), (4, 12)] if not quick else [(4, 12)]
    seeds = range(3) if not quick else range(1)
    rows = []
    for family in SMALL_FAMILIES:
        for nv, nt in sizes:
            for seed in seeds:
                key = _key(family, nv, nt, seed)
                sc = generate_mission(family, nv, nt, seed).scenario
                p, nodes, build = _problem(sc)
                if key not in optima:
                    t0 = time.perf_counter()
                    ex = solve_exact(p, nodes)
                    entry = {"objective_s": ex.objective, "dropped": len(ex.dropped_nodes),
                             "method": "exact DP (planning/routing_exact.py: Held-Karp per vehicle, exact split "
                                       "over makespan caps)", "time_s": time.perf_counter() - t0}
                    if not ex.dropped_nodes and milp_proof_s > 0 and nt <= 8:
                        m = _milp(p, nodes, milp_proof_s, gap=1e-6)
                        entry["milp_check"] = {"objective_s": m["objective_s"], "proven": m["proven"],
                                               "time_s": m["time_s"], "time_limit_s": milp_proof_s}
                    optima[key] = entry
                    RESULTS.mkdir(exist_ok=True)
                    optima_path.write_text(json.dumps(optima, indent=1, sort_keys=True) + "\n")
                    print(f"  proved {key}: {entry['objective_s']:.3f} s in {entry['time_s']:.2f} s", flush=True)
                opt = optima[key]
                limit = default_time_limit_s(len(nodes), nv)
                row: dict[str, Any] = {"instance": key, "family": family, "vehicles": nv, "tasks": nt,
                                       "build_s": build, "time_limit_s": limit, "optimum_s": opt["objective_s"],
                                       "optimum_dropped": opt["dropped"]}
                for kind in ("routing", "ortools", "search", "milp"):
                    res = _median_runs(kind, p, nodes, limit, runs if kind == "routing" else 1)
                    ok = res["objective_s"] is not None and res["dropped"] == opt["dropped"]
                    res["ratio"] = res["objective_s"] / opt["objective_s"] if ok else None
                    row[kind] = res
                rows.append(row)
                print(f"  {key}: routing x{row['routing']['ratio'] or math.nan:.4f} in "
                      f"{row['routing']['time_s']:.2f} s (milp x{row['milp']['ratio'] or math.nan:.4f})", flush=True)
    RESULTS.mkdir(exist_ok=True)
    optima_path.write_text(json.dumps(optima, indent=1, sort_keys=True) + "\n")
    return {"rows": rows, "summary": _summary(rows)}


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for kind in ("routing", "ortools", "search", "milp"):
        ratios = [r[kind]["ratio"] for r in rows]
        found = [x for x in ratios if x is not None]
        out[kind] = {
            "median_ratio": statistics.median(found) if found else None,
            "worst_ratio": max(found) if found else None,
            "within_2pct": sum(1 for x in found if x <= 1.02 + 1e-9),
            "proven_optimal": sum(1 for r in rows if r[kind].get("proven")),
            "worst_time_s": max(r[kind]["time_s"] for r in rows),
            "no_answer_or_fewer_tasks": len(ratios) - len(found),
            "instances": len(ratios),
            "median_time_s": statistics.median(r[kind]["time_s"] for r in rows),
        }
    return out


def scaling(quick: bool, runs: int = 3, milp: bool = True) -> list[dict[str, Any]]:
    """Larger missions: the edge-cost build (median over ``runs`` fresh builds) and each solver once.

    ``total_s`` = median build + the default assigner's solve: the whole assignment's time.
    """
    sizes = [(6, 20), (10, 50)] if not quick else [(6, 20)]
    seeds = range(2)
    rows = []
    for nv, nt in sizes:
        for family in LARGE_FAMILIES:
            for seed in (seeds if nt <= 20 else range(1)):
                sc = generate_mission(family, nv, nt, seed).scenario
                builds = []
                for _ in range(max(1, runs)):
                    p, nodes, build = _problem(sc)
                    builds.append(build)
                build = statistics.median(builds)
                limit = default_time_limit_s(len(nodes), nv)
                row: dict[str, Any] = {"instance": _key(family, nv, nt, seed), "vehicles": nv, "tasks": nt,
                                       "build_s": build, "build_runs_s": builds, "time_limit_s": limit,
                                       "bound_s": lower_bound(p, nodes)}
                for kind in ("routing", "ortools", "search"):
                    row[kind] = _run(kind, p, nodes, limit)
                row["total_s"] = build + row["routing"]["time_s"]
                row["milp"] = _milp(p, nodes, 10.0) if milp else {"objective_s": None, "skipped": True}
                rows.append(row)
                print(f"  {row['instance']}: routing {row['routing']['objective_s']:.2f} s (gap "
                      f"{row['routing']['gap']:.3f}) in {row['routing']['time_s']:.2f} s, build {build:.2f} s "
                      f"(median of {len(builds)}), total {row['total_s']:.2f} s; "
                      f"ortools {row['ortools']['objective_s']:.2f}, milp {row['milp']['objective_s']}", flush=True)
    return rows


def _with_horizon(sc: Any, horizon: float, dt: float | None = None) -> Any:
    m = scenario_to_mapping(sc)
    m["timing"]["horizon"] = horizon
    if dt is not None:
        m["timing"]["dt"] = dt
    return parse_scenario(m, "<bench>")


def issue_table(milp_cap_s: float) -> list[dict[str, Any]]:
    """The issue's table, on similar missions: the old MILP (no time limit, capped here) vs the default."""
    turbine = load_scenario(ROOT / "scenarios" / "wind_turbine.yaml")
    m = scenario_to_mapping(turbine)
    # Paper-like: 45 s horizon, one slower vehicle, some targets restricted to two vehicles.
    m["timing"]["horizon"] = 45.0
    m["vehicles"][1]["max_velocity"] = 0.5
    m["vehicles"][1]["max_acceleration"] = 0.5
    paper_like = parse_scenario(m, "<paper-like turbine>")
    cases = [
        ("bundled wind_turbine 3/11/13 s", turbine),
        ("paper-like turbine 3/11/45 s", paper_like),
        ("field 2/6/68 s", _with_horizon(generate_mission("field_loose", 2, 6, 0).scenario, 68.0)),
        ("field 3/9/67 s", _with_horizon(generate_mission("field_loose", 3, 9, 0).scenario, 67.0)),
        ("field 3/12/64 s", _with_horizon(generate_mission("field_loose", 3, 12, 0).scenario, 64.0)),
        ("field 4/12/51 s", _with_horizon(generate_mission("field_loose", 4, 12, 0).scenario, 51.0)),
    ]
    rows = []
    for name, sc in cases:
        p, nodes, build = _problem(sc)
        limit = default_time_limit_s(len(nodes), len(sc.vehicles))
        new = _run("routing", p, nodes, limit)
        old = _milp(p, nodes, milp_cap_s)
        rows.append({"case": name, "build_s": build, "time_limit_s": limit, "routing": new, "milp_no_limit": old})
        print(f"  {name}: routing {new['objective_s']:.2f} in {new['time_s']:.2f} s; MILP {old['objective_s']} in "
              f"{old['time_s']:.1f} s (proven {old['proven']}, cap {milp_cap_s:g} s)", flush=True)
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--prove", action="store_true", help="recompute the stored optima")
    ap.add_argument("--milp-proof-s", type=float, default=20.0, help="MILP cross-check time per optimum [s]")
    ap.add_argument("--milp-cap-s", type=float, default=30.0, help="cap of the no-limit MILP in the issue table")
    ap.add_argument("--part", choices=("all", "optimality", "scaling", "issue_table"), default="all",
                    help="run one part only (the other parts of assignment.json are kept)")
    ap.add_argument("--no-milp", action="store_true", help="scaling: skip the 10 s MILP baseline")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    load_at_start = list(os.getloadavg())
    out = RESULTS / "assignment.json"
    doc: dict[str, Any] = json.loads(out.read_text()) if args.part != "all" and out.exists() else {}
    if args.part in ("all", "optimality"):
        print("optimality (<= 12 tasks x 4 vehicles):", flush=True)
        doc["optimality"] = optimality(args.runs, args.quick, args.prove, args.milp_proof_s)
        print(json.dumps(doc["optimality"]["summary"], indent=1))
    if args.part in ("all", "scaling"):
        print("scaling:", flush=True)
        doc["scaling"] = scaling(args.quick, args.runs, milp=not args.no_milp)
    if args.part in ("all", "issue_table"):
        print("issue table:", flush=True)
        doc["issue_table"] = issue_table(args.milp_cap_s if not args.quick else 10.0)
    doc.update({"machine": platform.platform(), "python": platform.python_version(), "runs": args.runs,
                "quick": args.quick, "load_average_at_start": load_at_start, "load_average_at_end": list(os.getloadavg()), "wall_s": time.perf_counter() - t0})
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "assignment.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {RESULTS / 'assignment.json'} in {doc['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
