"""Tasks (what must be inspected) and task windows (who does it, when).

A task is one pylon target or one blade side. Its identity is a
:class:`~planning.requirements.RequirementId` of kind TARGET or BLADE; its
name is that identifier's text, used everywhere: ``target:T3``,
``blade:blade1_front``.
"""

from __future__ import annotations

from dataclasses import dataclass

from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Box, Scenario


@dataclass(frozen=True)
class Task:
    """One inspection task.

    Attributes:
        requirement: the task's requirement (kind TARGET or BLADE, subject the target or side name).
        region: the box to stay in while doing it [m; ENU].
        duration_s: how long to stay (T_ins or T_bla) [s].
        vehicles: who may do it.
        blade: for a blade side, the blade's name; else None.
    """

    requirement: RequirementId
    region: Box
    duration_s: float
    vehicles: tuple[str, ...]
    blade: str | None = None

    @property
    def name(self) -> str:
        """The requirement name, ``target:<name>`` or ``blade:<side name>``."""
        return str(self.requirement)

    @property
    def kind(self) -> RequirementKind:
        """TARGET or BLADE (a blade side)."""
        return self.requirement.kind


@dataclass(frozen=True)
class TaskWindow:
    """A task assigned to a vehicle over [start_s, end_s] mission time [s]."""

    task: str
    vehicle: str
    start_s: float
    end_s: float


def scenario_tasks(scenario: Scenario) -> tuple[Task, ...]:
    """Every task of the scenario: targets first, then blade sides, in file order."""
    tasks: list[Task] = []
    for t in scenario.targets:
        tasks.append(Task(RequirementId(RequirementKind.TARGET, t.name), t.region,
                          scenario.timing.inspect_time_s, t.vehicles))
    for b in scenario.blades:
        for s in b.sides:
            tasks.append(Task(RequirementId(RequirementKind.BLADE, s.name), s.region,
                              scenario.timing.blade_time_s, b.vehicles, blade=b.name))
    return tuple(tasks)
