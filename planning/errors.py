"""The planning error hierarchy. Every message names what is wrong and where."""

from __future__ import annotations


class PlanningError(Exception):
    """Base class of every error raised by :mod:`planning`."""


class ScenarioError(PlanningError):
    """A scenario is invalid.

    Attributes:
        key_path: dotted path of the offending key, e.g. ``vehicles[1].max_velocity``.
        reason: what is wrong with it, in words a user can act on.
        source: the file (or other origin) the scenario came from, if known.
    """

    def __init__(self, key_path: str, reason: str, source: str | None = None) -> None:
        self.key_path = key_path
        self.reason = reason
        self.source = source
        super().__init__(self.one_line())

    def one_line(self) -> str:
        """``FILE: KEY.PATH: reason`` on one line."""
        where = f"{self.source}: " if self.source else ""
        key = f"{self.key_path}: " if self.key_path else ""
        return f"{where}{key}{self.reason}"

    def with_source(self, source: str) -> ScenarioError:
        """The same error, attributed to ``source``."""
        return ScenarioError(self.key_path, self.reason, source)


class PlanFormatError(PlanningError):
    """A plan document does not follow the ``stl-fleet-plan/1`` format."""


class InfeasibleError(PlanningError):
    """A stage found no solution (the MILP, the optimizer, a replan)."""
