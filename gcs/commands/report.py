"""``gcs report FLIGHT``: regenerate a flight's verdict, Markdown report and figure."""

from __future__ import annotations

import argparse
import math
import sys
from typing import TextIO

from gcs.inputs import input_error_line, refuse
from gcs.postflight import FlightFiles, PostFlight, analyse_flight
from planning.errors import PlanFormatError, ScenarioError

HELP = "Recompute the post-flight verdict of a recorded flight from its flight log."

#: How far [s] a vehicle's own clock may fall behind the ground station's over a flight before the
#: summary says so. A real autopilot keeps time; a SITL build short of CPU paces its own clock and
#: falls behind (PX4 SIH 0.3-0.4 s over a 40 s flight on an idle machine, 0.6-6.3 s in loaded runs):
#: its whole world ran slow, so it flew the plan late.
CLOCK_LAG_NOTE_S = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("flight", help="the flight's .rrd or .jsonl file (or their common stem)")
    parser.add_argument("--scenario", help="scenario YAML (default: the one named in the flight log)")
    parser.add_argument("--plan", help="plan JSON (default: the one named in the flight log)")


def run(args: argparse.Namespace) -> int:
    from gcs.plan_file import read_plan
    from gcs.scenario_file import load_scenario

    files = FlightFiles.for_path(args.flight)
    if not files.log.exists():
        print(f"gcs report: {files.log}: no flight log (expected next to the recording)", file=sys.stderr)
        return 2
    from gcs.flight_log import read_flight_log
    from planning.plan_checks import consistency_errors

    try:
        header = read_flight_log(files.log).header
        scenario = load_scenario(args.scenario or header["scenario"])
        plan = read_plan(args.plan or header["plan"])
        # A scenario or plan of another flight would overwrite this flight's verdict with nonsense.
        errors = consistency_errors(scenario, plan)
        flown = header.get("vehicles")
        if isinstance(flown, list) and sorted(flown) != sorted(scenario.vehicle_names):
            errors.insert(0, f"the flight flew {', '.join(flown)}, the scenario has {', '.join(scenario.vehicle_names)}")
        if errors:
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            return refuse("report", f"{files.log}: scenario {args.scenario or header['scenario']} and plan "
                                    f"{args.plan or header['plan']} do not match this flight: {errors[0]}{more}")
        result = analyse_flight(files, scenario, plan)
    except (ScenarioError, PlanFormatError) as exc:
        return refuse("report", input_error_line(exc, args.scenario or ""))
    except (KeyError, ValueError) as exc:
        return refuse("report", f"{files.log}: unusable flight log ({exc})")
    print_summary(result, sys.stdout)
    return 0 if result.verdict.satisfied else 1


def print_summary(result: PostFlight, stream: TextIO) -> None:
    """A few lines for the operator: verdict, violations, tasks, where the files are."""
    v = result.verdict
    print(f"post-flight verdict: {v.status} (exact robustness of the flown tracks {v.exact:+.3f} m)", file=stream)
    if v.accuracy_m:
        accs = ", ".join(f"{k} {a:.2f} m" for k, a in sorted(v.accuracy_m.items()))
        print(f"  position estimate accuracy (3-D, 1 sigma): {accs}", file=stream)
    for name, rho in v.not_verified.items():
        print(f"  NOT VERIFIED {name}: {rho:+.3f} m, below the estimate's accuracy", file=stream)
    if result.data.end_reason is None:
        print("  INCOMPLETE flight log: no end record (the ground station stopped mid-flight); "
              "judged on what was recorded", file=stream)
    for name, rho in v.violated().items():
        print(f"  VIOLATED {name}: {rho:+.3f} m", file=stream)
    for name in v.landing_unconfirmed:
        detail = result.data.landing_details.get(name, "no landing record in the log")
        print(f"  NOT CONFIRMED landed and disarmed: {name} ({detail})", file=stream)
    for name in sorted(result.data.timing):
        lag = result.data.clock_lag_s(name, 0.0, math.inf)
        if lag > CLOCK_LAG_NOTE_S:
            print(f"  {name}: its own clock fell {lag:.2f} s behind the ground station's during the flight, so it "
                  "ran slow and flew the plan late (a simulator short of CPU?)", file=stream)
    for name, n in sorted(v.untrusted_samples.items()):
        print(f"  {name}: {n} telemetry sample(s) not trusted, left out of the verdict", file=stream)
    done = sum(1 for t in v.tasks if t.vehicle is not None)
    print(f"  tasks done: {done}/{len(v.tasks)}", file=stream)
    if v.min_separation_pair:
        print(f"  min separation: {v.min_separation_m:.2f} m ({'-'.join(v.min_separation_pair)})", file=stream)
    for veh, err in sorted(v.max_tracking_error_m.items()):
        print(f"  max tracking error {veh}: {err:.2f} m", file=stream)
    print(f"  replans: {len(result.data.replans)}", file=stream)
    print(f"  report: {result.files.markdown}  figure: {result.files.figure}  verdict: {result.files.json}", file=stream)
