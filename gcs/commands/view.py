"""``gcs view PLAN.json | FLIGHT.rrd``: open a plan or a flight in the rerun viewer."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from gcs.inputs import input_error_line, refuse
from planning.errors import PlanFormatError, ScenarioError

HELP = "Open a plan or a recorded flight in the rerun viewer (or write the .rrd and say how to open it)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="a plan JSON file or a flight .rrd recording")
    parser.add_argument("--scenario", help="scenario YAML of a plan (default: the file named in the plan)")
    parser.add_argument("-o", "--output", help="where to write the plan's recording (default: PLAN.rrd)")
    parser.add_argument("--no-spawn", action="store_true", help="only write the recording")


def _viewer() -> str | None:
    """The rerun viewer executable, when a display is there to show it."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform == "darwin"):
        return None
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return exe if Path(exe).exists() else None


def run(args: argparse.Namespace) -> int:
    from gcs.plan_file import read_plan
    from gcs.recording import record_plan
    from gcs.scenario_file import load_scenario

    path = Path(args.path)
    if not path.exists():
        print(f"gcs view: {path}: no such file", file=sys.stderr)
        return 2
    if path.suffix == ".rrd":
        rrd = path
    else:
        try:
            plan = read_plan(path)
            scenario_path = args.scenario
            if scenario_path is None:
                scenario_path = json.loads(path.read_text()).get("scenario_file")
            if not scenario_path:
                return refuse("view", f"{path}: the plan names no scenario file; pass --scenario")
            scenario = load_scenario(scenario_path)
        except (PlanFormatError, ScenarioError) as exc:
            return refuse("view", input_error_line(exc, str(scenario_path or "")))
        from planning.plan_checks import consistency_errors

        errors = consistency_errors(scenario, plan)
        if errors:
            print(f"gcs view: {path} does not match {scenario_path}: {errors[0]}", file=sys.stderr)
            return 2
        rrd = Path(args.output) if args.output else path.with_suffix(".rrd")
        try:
            rrd.parent.mkdir(parents=True, exist_ok=True)
            record_plan(rrd, scenario, plan.trajectories())
        except (OSError, RuntimeError) as exc:  # rerun reports a file it cannot create as RuntimeError
            print(f"gcs view: cannot write {rrd}: {exc}", file=sys.stderr)
            return 2
        print(f"gcs view: wrote {rrd}", file=sys.stderr)
    viewer = None if args.no_spawn else _viewer()
    if viewer is None:
        print(f"gcs view: no display to open a viewer here; open it with: rerun {rrd}", file=sys.stderr)
        return 0
    subprocess.Popen([viewer, str(rrd)], start_new_session=True)
    print(f"gcs view: opened {rrd} in the rerun viewer", file=sys.stderr)
    return 0
