"""``gcs export SCENARIO.yaml PLAN.json --format plan|waypoints|sitl -o DIR``.

Writes per vehicle a QGroundControl ``<vehicle>.plan`` and/or a ``QGC WPL 110``
``<vehicle>.waypoints`` file, or (``sitl``) a fleet manifest for PX4/ArduPilot
SITL (see sitl_configs/README.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gcs.mission_files import missions_for, qgc_plan_document, wpl_text
from gcs.plan_file import read_plan
from gcs.scenario_file import load_scenario
from mavlink_bridge.mission_items import MissionEnd
from planning.errors import PlanFormatError, PlanningError, ScenarioError

HELP = "Write the plan as QGroundControl .plan / QGC WPL 110 mission files (or a SITL fleet manifest)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("plan", help="plan JSON file (stl-fleet-plan/1)")
    parser.add_argument("--format", action="append", choices=["plan", "waypoints", "sitl"],
                        help="what to write (repeatable; default: plan and waypoints)")
    parser.add_argument("-o", "--output", required=True, help="output directory")
    parser.add_argument("--tolerance", type=float, default=0.3,
                        help="max distance of the waypoint path from the plan [m] (default 0.3)")
    parser.add_argument("--end", choices=[e.value for e in MissionEnd], default="land",
                        help="land at home (default) or return to launch")


def run(args: argparse.Namespace) -> int:
    formats = args.format or ["plan", "waypoints"]
    try:
        if not args.tolerance > 0:
            raise ValueError(f"--tolerance must be positive, got {args.tolerance}")
        scenario = load_scenario(args.scenario)
        out = Path(args.output)
        if "sitl" in formats:
            from gcs.sitl_manifest import manifest_document, write_manifest

            write_manifest(manifest_document(scenario), out / f"{scenario.name}.fleet.yaml")
            print(f"{scenario.name}: SITL fleet manifest -> {out / (scenario.name + '.fleet.yaml')}")
            formats = [f for f in formats if f != "sitl"]
            if not formats:
                return 0
        plan = read_plan(args.plan)
        missions = missions_for(scenario, plan, tolerance_m=args.tolerance, end=MissionEnd(args.end),
                                plan_name=args.plan, scenario_name=args.scenario)
        out.mkdir(parents=True, exist_ok=True)
        for name, m in missions.items():
            written = []
            if "plan" in formats:
                p = out / f"{name}.plan"
                p.write_text(json.dumps(qgc_plan_document(m), indent=2) + "\n")
                written.append(p.name)
            if "waypoints" in formats:
                p = out / f"{name}.waypoints"
                p.write_text(wpl_text(m))
                written.append(p.name)
            f = m.fidelity
            print(f"{name} ({m.autopilot.value}): {len(m.items)} items, {f.n_waypoints} waypoints, "
                  f"path within {f.path_bound_m:.3f} m of the plan (tolerance {f.tolerance_m} m), "
                  f"timing deviation <= {f.max_time_deviation_s:.2f} s -> {', '.join(written)}")
    except ScenarioError as exc:
        if exc.source is None:  # raised after loading (e.g. no origin): name the file
            exc = exc.with_source(args.scenario)
        print(f"gcs export: {exc.one_line()}", file=sys.stderr)
        return 2
    except (PlanFormatError, PlanningError, ValueError) as exc:
        print(f"gcs export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"gcs export: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0
