"""``gcs plan SCENARIO.yaml -o PLAN.json``: validate, MILP, seed, optimize, write."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from gcs.inputs import refuse
from gcs.plan_file import check_writable, write_json_atomic
from gcs.requirements_table import print_requirements, violation_lines
from gcs.scenario_file import load_scenario
from planning.errors import InfeasibleError, PlanningError, ScenarioError
from planning.plan import Plan, plan_to_document
from planning.scenario import AssignmentSolver, Scenario

HELP = "Plan a fleet mission (validate -> MILP -> seed -> optimize) and write the plan JSON."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument(
        "-o", "--output", help="plan file to write (default: out/<scenario name>.plan.json)"
    )
    parser.add_argument("--seed-only", action="store_true", help="skip the optimizer; write the MILP seed")
    parser.add_argument(
        "--weighted", action="store_true",
        help="attrition-aware planner: maximise the weighted robustness (wSTL, paper 4.4)",
    )
    parser.add_argument(
        "--time-limit", metavar="SECONDS", type=_time_limit, default=None,
        help="task assignment time limit (default: the scenario's assignment.time_limit, else "
             "8 ms per task and vehicle within 0.3..8 s)",
    )
    parser.add_argument(
        "--assigner", choices=["routing", "ortools", "milp"], default=None,
        help="task assignment solver: routing (construction + ruin-and-recreate search, default), "
             "ortools (OR-Tools routing, guided local search) or milp (the paper's MILP, HiGHS)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines, only the result")


def _time_limit(text: str) -> float:
    """--time-limit: a positive, finite number of seconds (argparse prints the message on one line)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive, finite number of seconds, got {text!r}")
    return value


class _Progress:
    """Progress lines on stderr: stage, IPOPT iterations, best robustness so far."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.interrupted = False
        self.t0 = time.perf_counter()
        self._last_iter_print = 0.0

    def on_sigint(self, _signum: int, _frame: object) -> None:
        """Ctrl-C. CasADi catches a KeyboardInterrupt inside IPOPT and returns its iterate as a
        result, so the request is remembered and raised again at every progress call."""
        self.interrupted = True
        raise KeyboardInterrupt

    def __call__(self, stage: str, info: dict[str, Any]) -> None:
        if self.interrupted:
            raise KeyboardInterrupt
        if self.quiet:
            return
        now = time.perf_counter()
        if "iteration" in info and not info.get("final"):
            # IPOPT calls back every iteration; a line every 0.25 s is plenty.
            if now - self._last_iter_print < 0.25:
                return
            self._last_iter_print = now
        parts = []
        for key, value in info.items():
            if key == "final":
                continue
            parts.append(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}")
        print(f"[{now - self.t0:6.2f} s] {stage}: {' '.join(parts)}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        return refuse("plan", exc.one_line())
    if args.output is not None and not args.output.strip():
        return refuse("plan", "-o: empty file name")
    out = Path(args.output) if args.output else Path("out") / f"{scenario.name}.plan.json"
    try:
        check_writable(out)
    except OSError as exc:
        return refuse("plan", f"cannot write {out}: {exc.strerror or exc}")
    plan = _plan(args, scenario, out)
    if isinstance(plan, int):
        return plan
    try:
        doc = plan_to_document(plan)
        # Where the plan came from, so that view/fly/report can find the scenario again.
        doc["scenario_file"] = str(Path(args.scenario).resolve())
        write_json_atomic(doc, out)
    except OSError as exc:
        return refuse("plan", f"cannot write {out}: {exc.strerror or exc}")
    return _report(args, scenario, plan, out)


def _plan(args: argparse.Namespace, scenario: Scenario, out: Path) -> Plan | int:
    """The plan (progress on stderr; Ctrl-C stops it), or the exit code when there is none."""
    from planning.pipeline import plan_mission  # heavy imports (casadi, cvxpy) only when planning

    progress = _Progress(args.quiet)
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, progress.on_sigint) if in_main else None
    try:
        plan = plan_mission(
            scenario, seed_only=args.seed_only, weighted=args.weighted, progress=progress,
            time_limit_s=args.time_limit,
            assigner=AssignmentSolver(args.assigner) if args.assigner else None,
        )
        if progress.interrupted:
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        return refuse("plan", f"interrupted; {out} not written", 130)
    except InfeasibleError as exc:
        return refuse("plan", f"{args.scenario}: no plan: {exc}")
    except PlanningError as exc:
        return refuse("plan", f"{args.scenario}: {exc}")
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return plan


def _report(args: argparse.Namespace, scenario: Scenario, plan: Plan, out: Path) -> int:
    """What the written plan achieves, on stderr; 0 satisfied, 1 a task dropped or a requirement violated."""
    rob = plan.robustness
    margin = scenario.safety.robustness_margin
    if not args.quiet:
        print_requirements(rob.requirements, margin, sys.stderr, title=f"plan {scenario.name}")
    total = plan.solver.get("total_s")
    took = f" in {total:.2f} s" if isinstance(total, (int, float)) else ""
    print(f"gcs plan: wrote {out}{took}: exact robustness {rob.exact:+.3f} m, "
          f"smooth {rob.smooth:+.3f} (margin {margin:g} m)", file=sys.stderr)
    dropped = plan.solver.get("dropped_tasks") or []
    for d in dropped:
        print(f"gcs plan: dropped task {d['task']}: {d['reason']}", file=sys.stderr)
    lines = violation_lines(rob.requirements)
    for line in lines:
        print(f"gcs plan: {line}", file=sys.stderr)
    if dropped or lines or not rob.exact > 0:
        if not lines:
            print(f"gcs plan: VIOLATED mission: robustness {rob.exact:+.3f} m", file=sys.stderr)
        return 1
    if rob.exact < margin:
        print(f"gcs plan: warning: exact robustness {rob.exact:+.3f} m is below the scenario's "
              f"robustness_margin {margin:g} m (satisfied, but with less margin than asked)", file=sys.stderr)
    return 0
