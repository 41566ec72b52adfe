"""Reading a command's scenario and plan, with the one-line refusal every command prints."""

from __future__ import annotations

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
