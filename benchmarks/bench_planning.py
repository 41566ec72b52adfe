"""Planning benchmark: median stage times and robustness of the bundled scenarios,
and how the plan time grows with vehicles, targets and horizon samples.

Run: ``.venv/bin/python benchmarks/bench_planning.py [--runs 5] [--quick] [--assignment pipeline|greedy]``.

The ``at_size`` section plans generated missions (``tests/mission_families.py``,
family ``field_loose``) up to 6 vehicles x 20 tasks x 600 samples per vehicle,
stage by stage (assignment, seed, optimizer build, solve, evaluate), with
the pipeline's own bounded-time assignment (``--assignment pipeline``, the
default). ``--assignment greedy`` replaces it by a cheapest-insertion
heuristic on the MILP's edge costs (:func:`greedy_assignment`), which is how
the later stages were measured before that assignment was merged. Every
size reports wall and CPU time (medians over ``--runs``) and which stage the
plan came from.

``stage1_options_6x20x600`` (not with ``--quick``) says what stage 1's NLP
holds at 6 x 20 x 600 (variables, separation rows against one per pair and
sample, Jacobian and Hessian nonzeros), where IPOPT's time goes (function
evaluations against IPOPT itself, CasADi's timing statistics) and compares
IPOPT option variants run by run, as ratios to the code's default measured
in the same run. ``--baseline-src DIR`` (a ``git archive main`` copy) times
the whole plan at 6 x 20 x 600 against the old code, interleaved, each in
a fresh subprocess.

Run at size: ``nice -n 15 .venv/bin/python benchmarks/bench_planning.py --only-at-size --runs 3
--baseline-src /tmp/main_src -o benchmarks/results/planning_at_size.json``.
Writes ``benchmarks/results/planning.json`` by default. Stage times come from the plan's
own ``solver`` record (MILP, seed, optimizer build and solve); ``wall_s`` is the
whole ``plan_mission`` call measured here. The machine is shared: medians.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import planning.pipeline  # noqa: E402
from gcs.scenario_file import load_scenario  # noqa: E402
from planning.milp import Assignment, routing_instance  # noqa: E402
from planning.optimizer import SolverOptions, optimize_epigraph  # noqa: E402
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
from planning.seed import seed_plan, separate_seed  # noqa: E402
from planning.visits import FlightModel  # noqa: E402
from tests.mission_families import generate_mission  # noqa: E402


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
    cpus: list[float] = []
    sources: list[str] = []
    violated: list[int] = []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        plan = plan_mission(scenario, **kwargs)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        sources.append(str(plan.solver.get("source")))
        violated.append(len(plan.robustness.violated()))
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
        "cpu_s_median": statistics.median(cpus),
        "sources": sources,
        "violated_max": max(violated),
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


def greedy_assignment(scenario: Scenario, **_: Any) -> Assignment:
    """Cheapest insertion on the MILP's edge costs, balanced (min makespan, then total time).

    A stand-in for the bounded-time assignment of the ``assign`` branch, so
    that the later stages can be measured at sizes the MILP does not reach.
    Each task goes, in turn, where it raises the largest route cost least.
    """
    model = FlightModel(scenario)
    inst = routing_instance(scenario, model)
    first: dict[str, int] = {}
    for i, v in enumerate(inst.visits):
        first.setdefault(v.node, i)
    routes: dict[str, list[int]] = {v.name: [] for v in scenario.vehicles}

    def cost(veh: str, seq: list[int]) -> float:
        c = inst.costs[veh]
        nodes = [0, *[i + 1 for i in seq], 0]
        return float(sum(c[a, b] for a, b in zip(nodes[:-1], nodes[1:], strict=True)))

    todo = list(first.values())
    while todo:
        best: tuple[float, float, int, str, list[int]] | None = None
        span = {v: cost(v, r) for v, r in routes.items()}
        for i in todo:
            for veh in scenario.vehicle_names:
                if veh not in inst.visits[i].vehicles:
                    continue
                for pos in range(len(routes[veh]) + 1):
                    seq = routes[veh][:pos] + [i] + routes[veh][pos:]
                    c = cost(veh, seq)
                    key = (max(c, *(span[o] for o in span if o != veh)), c - span[veh])
                    if best is None or key < best[:2]:
                        best = (*key, i, veh, seq)
        if best is None:
            raise RuntimeError("greedy assignment: a task nobody may do")
        _key, _gain, i, veh, seq = best
        routes[veh] = seq
        todo.remove(i)
    visits = {veh: model.place(scenario.vehicle(veh), [inst.visits[i] for i in seq]) for veh, seq in routes.items()}
    dt = scenario.timing.dt_s
    times = {veh: model.route_steps(scenario.vehicle(veh), vis) * dt for veh, vis in visits.items()}
    return Assignment(
        sequences={veh: tuple(t for x in vis for t in x.tasks) for veh, vis in visits.items()},
        visits=visits, route_times_s=times, objective=max(times.values()), solve_time_s=0.0,
        subtour_iterations=0)


def _stage1_problem(sc: Scenario) -> tuple[Any, dict[str, Any]]:
    """The pipeline's stage-1 start at size (separated seed, stretched) and what its NLP holds."""
    import casadi as ca

    from planning.optimizer import _build_epigraph, _separated_start, _separation_selection

    assignment = planning.pipeline.assign_tasks(sc, time_limit_s=sc.assignment.time_limit_s)
    seed = separate_seed(sc, seed_plan(sc, assignment)).plans
    start = _separated_start(sc, seed)
    selection = _separation_selection(sc, {k: v.trajectory.position_enu_m for k, v in start.items()})
    problem = _build_epigraph(sc, start, selection, None, None)
    x = problem.nlp["x"]
    jac = ca.Function("stage1_jacobian", [x], [ca.jacobian(problem.nlp["g"], x)])
    lag = problem.nlp["f"] + ca.dot(ca.MX.sym("lam", problem.nlp["g"].shape[0]), problem.nlp["g"])
    hess = ca.hessian(lag, x)[0]
    n_pairs = len(sc.vehicles) * (len(sc.vehicles) - 1) // 2
    size = {
        "variables": int(x.numel()),
        "constraint_rows": int(problem.nlp["g"].numel()),
        "separation_rows": int(sum(p.const.size for p in problem.margins.pairs)),
        "separation_rows_if_dense": n_pairs * (sc.timing.n_steps + 1),
        "jacobian_nnz": int(jac.sparsity_out(0).nnz()),
        "hessian_nnz": int(hess.sparsity().nnz()),
        "hessian_dense_entries": int(x.numel()) ** 2,
    }
    return start, size


def _ipopt_timing(sc: Scenario, start: Any, options: SolverOptions) -> dict[str, Any]:
    """One stage-1 solve with CasADi's timing statistics: function evaluations vs IPOPT itself [s]."""
    import casadi as ca

    from planning.optimizer import _build_epigraph, _separation_selection

    selection = _separation_selection(sc, {k: v.trajectory.position_enu_m for k, v in start.items()})
    problem = _build_epigraph(sc, start, selection, None, None)
    solver = ca.nlpsol("stage1_timing", "ipopt", problem.nlp, options.ipopt())
    b = problem.bounds
    w0, c0 = time.perf_counter(), time.process_time()
    solver(x0=b.x0, lbx=b.lbx, ubx=b.ubx, lbg=b.lbg, ubg=b.ubg)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    st = solver.stats()
    evals = {k[len("t_proc_"):]: float(v) for k, v in st.items() if k.startswith("t_proc_nlp_")}
    return {"wall_s": wall, "cpu_s": cpu, "iterations": int(st["iter_count"]), "status": st["return_status"],
            "function_evaluations_cpu_s": evals, "ipopt_cpu_s": float(st.get("t_proc_total", cpu)) - sum(evals.values())}


#: Stage-1 option variants compared at 6 x 20 x 600 (the first is the code's default, the baseline).
OPTION_VARIANTS: dict[str, SolverOptions] = {
    "default (exact Hessian, adaptive, probing)": SolverOptions(),
    "limited-memory Hessian": SolverOptions(limited_memory=True),
    "mu_oracle quality-function": SolverOptions(mu_oracle="quality-function"),
    "mu_strategy monotone": SolverOptions(mu_strategy="monotone"),
    "expand=True (SX evaluation)": SolverOptions(extra=(("expand", True),)),
    "no NLP scaling": SolverOptions(extra=(("ipopt.nlp_scaling_method", "none"),)),
    "constant Jacobian/Hessian flags": SolverOptions(extra=(("ipopt.jac_c_constant", "yes"),
                                                            ("ipopt.jac_d_constant", "yes"))),
}


def stage1_options(runs: int, size: tuple[int, int, int] = (6, 20, 600)) -> dict[str, Any]:
    """Stage 1 at ``size`` under each option variant, interleaved run by run; ratios to the default."""
    sc = generate_mission("field_loose", size[0], size[1], 1, samples_per_vehicle=size[2]).scenario
    start, size = _stage1_problem(sc)
    rows: dict[str, list[dict[str, Any]]] = {k: [] for k in OPTION_VARIANTS}
    for _ in range(runs):
        for name, opts in OPTION_VARIANTS.items():
            w0, c0 = time.perf_counter(), time.process_time()
            _p, rep, *_ = optimize_epigraph(sc, start, options=opts)
            rows[name].append({"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
                               "iterations": rep.iterations, "bound": rep.objective, "status": rep.status})
    base = next(iter(OPTION_VARIANTS))
    out: dict[str, Any] = {"nlp": size, "variants": {}}
    for name, rs in rows.items():
        wall = statistics.median(r["wall_s"] for r in rs)
        cpu = statistics.median(r["cpu_s"] for r in rs)
        out["variants"][name] = {
            "runs": rs, "wall_s_median": wall, "cpu_s_median": cpu,
            "cpu_ratio_to_default": cpu / statistics.median(r["cpu_s"] for r in rows[base]),
            "wall_ratio_to_default": wall / statistics.median(r["wall_s"] for r in rows[base]),
        }
        print(f"stage1 option {name:45s} wall {wall:6.2f} s cpu {cpu:6.2f} s "
              f"it {rs[0]['iterations']} bound {rs[0]['bound']:+.3f} {rs[0]['status']}", flush=True)
    out["timing"] = _ipopt_timing(sc, start, SolverOptions())
    print(f"stage1 timing {out['timing']}", flush=True)
    return out


_WHOLE_PLAN = """
import json, os, sys, time
sys.path.insert(0, os.getcwd())
from tests.mission_families import generate_mission
from planning.pipeline import plan_mission
sc = generate_mission("field_loose", {v}, {t}, 1, samples_per_vehicle={n}).scenario
w0, c0 = time.perf_counter(), time.process_time()
plan = plan_mission(sc)
print(json.dumps({{"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
                  "exact": plan.robustness.exact, "source": plan.solver.get("source"),
                  "violated": sorted(plan.robustness.violated())}}))
"""


def against_baseline(baseline_src: Path, runs: int, size: tuple[int, int, int]) -> dict[str, Any]:
    """The whole ``plan_mission`` at ``size``, this code against the code in ``baseline_src`` (e.g. a
    ``git archive main`` copy), each in a fresh niced subprocess, interleaved run by run."""
    code = _WHOLE_PLAN.format(v=size[0], t=size[1], n=size[2])
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    rows: dict[str, list[dict[str, Any]]] = {"this": [], "baseline": []}
    for _ in range(runs):
        for label, src in (("this", ROOT), ("baseline", baseline_src)):
            done = subprocess.run([sys.executable, "-c", code], cwd=src, env=env, capture_output=True, text=True,
                                  timeout=1800, check=True)
            rows[label].append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(f"whole plan {size} {label}: {rows[label][-1]}", flush=True)
    med = {k: {m: statistics.median(r[m] for r in v) for m in ("wall_s", "cpu_s")} for k, v in rows.items()}
    return {"size": list(size), "runs": rows, "median": med,
            "wall_ratio": med["this"]["wall_s"] / med["baseline"]["wall_s"],
            "cpu_ratio": med["this"]["cpu_s"] / med["baseline"]["cpu_s"],
            "load_average_at_end": list(os.getloadavg())}


def at_size(runs: int, quick: bool) -> dict[str, Any]:
    """Stage times of generated missions growing in vehicles, tasks and samples (medians over ``runs``)."""
    families = {
        "vehicles": [(v, 20, 600) for v in (2, 4, 6)],
        "tasks": [(6, t, 600) for t in (8, 14, 20)],
        "samples": [(6, 20, n) for n in (150, 300, 600)],
    }
    if quick:
        families = {k: v[:2] for k, v in families.items()}
    cache: dict[tuple[int, int, int], dict[str, Any]] = {}
    out: dict[str, Any] = {"family": "field_loose", "seed": 1, "scaling": {}}
    for name, sizes in families.items():
        rows = []
        for size in sizes:
            if size not in cache:
                sc = generate_mission("field_loose", size[0], size[1], 1, samples_per_vehicle=size[2]).scenario
                cache[size] = {"vehicles": size[0], "tasks": size[1], "samples_per_vehicle": size[2] + 1,
                               **measure(sc, runs)}
                r = cache[size]
                print(f"at_size {size}: wall {r['wall_s_median']:.2f} s cpu {r['cpu_s_median']:.2f} s "
                      f"exact {r['exact_median']:+.3f} sources {r['sources']} stages {r['stages_median_s']}",
                      flush=True)
            rows.append(cache[size])
        out["scaling"][name] = rows
    out["load_average_at_end"] = list(os.getloadavg())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="fewer runs and sizes (a smoke run)")
    ap.add_argument("-o", "--output", default=str(ROOT / "benchmarks" / "results" / "planning.json"))
    ap.add_argument("--assignment", choices=("pipeline", "greedy"), default="pipeline",
                    help="assignment of the at-size missions (greedy: stand-in, see the module docstring)")
    ap.add_argument("--only-at-size", action="store_true", help="only the at-size sections")
    ap.add_argument("--baseline-src", type=Path, default=None,
                    help="a source tree of the old code (git archive main | tar -x -C DIR): whole plan at "
                         "6 x 20 x 600 against it, interleaved")
    args = ap.parse_args()
    runs = 2 if args.quick else args.runs
    result: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine()},
        "scenarios": {},
        "scaling": {},
    }
    for path in [] if args.only_at_size else sorted((ROOT / "scenarios").glob("*.yaml")):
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
    for family, scs in families.items() if not args.only_at_size else ():
        rows = []
        for sc in scs if not args.quick else scs[:2]:
            r = measure(sc, max(1, runs // 2) if not args.quick else 1)
            rows.append({"scenario": sc.name, **r})
            print(f"{family:20s} {sc.name:30s} wall {r['wall_s_median']:.3f} s exact {r['exact_median']:+.3f}", flush=True)
        result["scaling"][family] = rows
    if args.assignment == "greedy":
        real = planning.pipeline.assign_tasks
        planning.pipeline.assign_tasks = greedy_assignment  # type: ignore[assignment]
    try:
        result["at_size"] = at_size(runs if not args.quick else 1, args.quick)
        result["at_size"]["assignment"] = args.assignment
        _write(Path(args.output), result)
        if not args.quick:
            result["at_size"]["stage1_options_6x20x600"] = stage1_options(runs)
            _write(Path(args.output), result)
        if args.baseline_src is not None:
            result["at_size"]["whole_plan_vs_baseline"] = against_baseline(args.baseline_src, runs, (6, 20, 600))
    finally:
        if args.assignment == "greedy":
            planning.pipeline.assign_tasks = real
    _write(Path(args.output), result)
    return 0


def _write(out: Path, result: dict[str, Any]) -> None:
    """Write the results so far (a long run keeps its finished sections)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
