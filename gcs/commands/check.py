"""``gcs check SCENARIO.yaml PLAN.json``: recompute every requirement independently."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TextIO

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from gcs.inputs import load_or_refuse
from gcs.requirements_table import print_requirements, violation_lines
from planning.plan_checks import (
    DYNAMICS_TOLERANCE_MPS,
    LIMIT_TOLERANCE,
    LimitMargins,
    margin_unit,
)
from planning.requirements import is_safety_requirement

HELP = ("Recompute the exact robustness of every requirement of a plan and its dynamics and limits; "
        "exit 1 if one is violated.")


def print_dynamics(limits: LimitMargins, stream: TextIO) -> None:
    """Per vehicle, in physical units: position/velocity disagreement, finite-difference speed and acceleration."""
    table = Table(title="dynamics per vehicle (finite differences of the positions)", title_justify="left")
    for col in ("vehicle", "|dp/dt - v| [m/s]", "speed [m/s]", "limit [m/s]", "accel [m/s^2]",
                "limit [m/s^2]", "status"):
        table.add_column(escape(col), justify="left" if col in ("vehicle", "status") else "right")
    for name, d in limits.vehicles.items():
        bad = [k for k in limits.violated() if k.endswith(f":{name}")]
        table.add_row(name, f"{d.position_velocity_mps:.4f}", f"{d.speed_fd_mps:.3f}", f"{d.speed_fd_limit_mps:.3f}",
                      f"{d.acceleration_fd_mps2:.3f}", f"{d.acceleration_fd_limit_mps2:.3f}",
                      "[bold red]VIOLATED[/bold red]" if bad else "[green]ok[/green]")
    Console(file=stream, highlight=False).print(table)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("plan", help="plan JSON file (stl-fleet-plan/1)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


def run(args: argparse.Namespace) -> int:
    from planning.mission import evaluate
    from planning.plan_checks import limit_margins  # noqa: PLC0415 (numpy-heavy only when checking)

    inputs = load_or_refuse("check", args.scenario, args.plan)
    if inputs is None:
        return 2
    scenario, plan = inputs.scenario, inputs.plan
    rob = evaluate(scenario, plan.trajectories())
    limits = limit_margins(scenario, plan)
    stored = plan.robustness.exact
    mismatch = math.isfinite(stored) and abs(stored - rob.exact) > 1e-3
    ok = rob.exact > 0 and not rob.violated() and not limits.violated()
    safety_ok = all(v > 0 for k, v in rob.requirements.items() if is_safety_requirement(k))
    flyable = safety_ok and not limits.violated()
    margin = scenario.safety.robustness_margin
    if args.json:
        json.dump(
            {
                "scenario": scenario.name,
                "plan": str(args.plan),
                "satisfied": bool(ok),
                "flyable": bool(flyable),
                "exact": rob.exact,
                "stored_exact": stored if math.isfinite(stored) else None,
                "requirements": dict(rob.requirements),
                "limits": limits.margins,
                "dynamics": {name: d.as_dict() for name, d in limits.vehicles.items()},
                "dynamics_tolerance_mps": DYNAMICS_TOLERANCE_MPS,
                "robustness_margin": margin,
            },
            sys.stdout,
            indent=2,
        )
        sys.stdout.write("\n")
    else:
        print_requirements(rob.requirements, margin, sys.stdout, title=f"check {args.plan}")
        # A limit ridden exactly (-0.000 to rounding) is "at limit", not VIOLATED: the same
        # tolerance decides the table, the error lines and the exit code.
        tolerances = {k: limits.tolerances.get(k, LIMIT_TOLERANCE) for k in limits.margins}
        print_requirements(limits.margins, 0.0, sys.stdout, title="vehicle limits (margin)", tolerances=tolerances)
        print_dynamics(limits, sys.stdout)
        print(f"mission robustness (exact): {rob.exact:+.3f} m")
    for line in violation_lines(rob.requirements):
        print(f"gcs check: {line}", file=sys.stderr)
    for name, value in limits.violated().items():
        print(f"gcs check: VIOLATED {name}: exceeded by {-value:.4f} {margin_unit(name)}", file=sys.stderr)
    for name, d in limits.vehicles.items():
        if any(k.endswith(f":{name}") for k in limits.violated()):
            print(f"gcs check: {name}: consecutive positions disagree with the velocities by up to "
                  f"{d.position_velocity_mps:.3f} m/s; speed from positions {d.speed_fd_mps:.3f} m/s "
                  f"(limit {d.speed_fd_limit_mps:g}), acceleration {d.acceleration_fd_mps2:.3f} m/s^2 "
                  f"(limit {d.acceleration_fd_limit_mps2:g})", file=sys.stderr)
    if mismatch:
        print(
            f"gcs check: warning: the plan file says robustness {stored:+.4f} m, "
            f"recomputed {rob.exact:+.4f} m",
            file=sys.stderr,
        )
    return 0 if ok else 1
