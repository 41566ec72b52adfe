"""Reading a command's scenario and plan, with the one-line refusal every command prints."""

from __future__ import annotations

import sys
from dataclasses import dataclass

from gcs.plan_file import read_plan
from gcs.scenario_file import load_scenario
from planning.errors import PlanFormatError, ScenarioError
from planning.plan import Plan
from planning.plan_checks import consistency_errors
from planning.scenario import Scenario


class InputError(Exception):
    """Bad input; ``str(exc)`` is the one line to show (exit code 2)."""


@dataclass(frozen=True)
class Inputs:
    """A scenario and a plan that belongs to it."""

    scenario: Scenario
    plan: Plan


def load_inputs(scenario_path: str, plan_path: str) -> Inputs:
    """Load both files and check the plan is this scenario's; InputError names what is wrong."""
    try:
        scenario = load_scenario(scenario_path)
        plan = read_plan(plan_path)
    except ScenarioError as exc:
        raise InputError(exc.one_line()) from None
    except PlanFormatError as exc:
        raise InputError(str(exc)) from None
    errors = consistency_errors(scenario, plan)
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise InputError(f"{plan_path} does not match {scenario_path}: {errors[0]}{more}")
    return Inputs(scenario, plan)


def refuse(command: str, message: object, code: int = 2) -> int:
    """Print the one-line refusal ``gcs COMMAND: MESSAGE`` on stderr; returns the exit code (2: bad input)."""
    print(f"gcs {command}: {message}", file=sys.stderr)
    return code


def input_error_line(exc: Exception, scenario_path: str) -> str:
    """The one line for an error raised while turning a scenario and plan into something (a
    ScenarioError raised after loading, e.g. no origin, is named after ``scenario_path``)."""
    if isinstance(exc, ScenarioError):
        return (exc.with_source(scenario_path) if exc.source is None and scenario_path else exc).one_line()
    return str(exc)


def load_or_refuse(command: str, scenario_path: str, plan_path: str) -> Inputs | None:
    """:func:`load_inputs`, or None once the one-line refusal ``gcs COMMAND: ...`` is printed (exit code 2)."""
    try:
        return load_inputs(scenario_path, plan_path)
    except InputError as exc:
        refuse(command, exc)
        return None
