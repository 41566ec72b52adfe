"""``gcs check SCENARIO.yaml PLAN.json``: recompute every requirement independently."""

from __future__ import annotations

import argparse
import json
import math
import sys

from gcs.inputs import InputError, load_inputs
from gcs.requirements_table import print_requirements, violation_lines

HELP = "Recompute the exact robustness of every requirement of a plan; exit 1 if one is violated."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("plan", help="plan JSON file (stl-fleet-plan/1)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


def run(args: argparse.Namespace) -> int:
    from planning.mission import evaluate
    from planning.plan_checks import limit_margins

    try:
        inputs = load_inputs(args.scenario, args.plan)
    except InputError as exc:
        print(f"gcs check: {exc}", file=sys.stderr)
        return 2
    scenario, plan = inputs.scenario, inputs.plan
    rob = evaluate(scenario, plan.trajectories())
    limits = limit_margins(scenario, plan)
    stored = plan.robustness.exact
    mismatch = math.isfinite(stored) and abs(stored - rob.exact) > 1e-3
    ok = rob.exact > 0 and not rob.violated() and not limits.violated()
    margin = scenario.safety.robustness_margin
    if args.json:
        json.dump(
            {
                "scenario": scenario.name,
                "plan": str(args.plan),
                "satisfied": bool(ok),
                "exact": rob.exact,
                "stored_exact": stored if math.isfinite(stored) else None,
                "requirements": dict(rob.requirements),
                "limits": limits.margins,
                "robustness_margin": margin,
            },
            sys.stdout,
            indent=2,
        )
        sys.stdout.write("\n")
    else:
        print_requirements(rob.requirements, margin, sys.stdout, title=f"check {args.plan}")
        print_requirements(limits.margins, 0.0, sys.stdout, title="vehicle limits (margin)")
        print(f"mission robustness (exact): {rob.exact:+.3f} m")
    for line in violation_lines(rob.requirements):
        print(f"gcs check: {line}", file=sys.stderr)
    for name, value in limits.violated().items():
        print(f"gcs check: VIOLATED {name}: exceeded by {-value:.4f}", file=sys.stderr)
    if mismatch:
        print(
            f"gcs check: warning: the plan file says robustness {stored:+.4f} m, "
            f"recomputed {rob.exact:+.4f} m",
            file=sys.stderr,
        )
    return 0 if ok else 1
