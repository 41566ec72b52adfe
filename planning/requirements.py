"""Requirement identifiers: what formula (2) requires, of whom, as one small value type.

A requirement is named by its kind and its subject: ``target:T1`` (the target
T1 is inspected), ``blade:B1_side0``, ``workspace:uav1``, ``obstacles:uav1``,
``home:uav1``, ``separation`` (every pair of vehicles) or
``separation:uav1-uav2`` (one pair, as the replanner and the fleet checks
report it), ``telemetry:uav1`` (a flight without telemetry from that vehicle).
:class:`RequirementId` is the only place that writes or reads that text: the
planning core builds identifiers (``RequirementId(kind, subject)``) and asks them
their kind; the text form (``str(rid)``) is what plan files, flight logs,
tables and recordings carry, and :meth:`RequirementId.parse` reads it back.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class RequirementKind(enum.Enum):
    """The groups of formula (2) (and ``telemetry``, which only a flight verdict has)."""

    WORKSPACE = "workspace"
    OBSTACLES = "obstacles"
    SEPARATION = "separation"
    HOME = "home"
    TARGET = "target"
    BLADE = "blade"
    TELEMETRY = "telemetry"

    @property
    def is_safety(self) -> bool:
        """Safety requirements: a written plan must satisfy every one."""
        return self in _SAFETY

    @property
    def is_task(self) -> bool:
        """Tasks (targets, blade sides): the only requirements a flown plan may violate."""
        return self in (RequirementKind.TARGET, RequirementKind.BLADE)


_SAFETY = frozenset({RequirementKind.WORKSPACE, RequirementKind.OBSTACLES, RequirementKind.SEPARATION,
                     RequirementKind.HOME})


@dataclass(frozen=True, order=True)
class RequirementId:
    """One requirement: its kind and its subject (a vehicle, a target, a blade side, a pair, or '').

    For ``SEPARATION`` the subject is ``''`` (the whole fleet) or ``"a-b"`` (one pair).
    """

    kind: RequirementKind
    subject: str = ""

    def __str__(self) -> str:
        return self.kind.value if not self.subject else f"{self.kind.value}:{self.subject}"

    @classmethod
    def parse(cls, text: str) -> RequirementId:
        """The identifier written as ``text`` (``kind`` or ``kind:subject``); ValueError naming it otherwise."""
        head, _, subject = str(text).partition(":")
        try:
            kind = RequirementKind(head)
        except ValueError:
            known = ", ".join(k.value for k in RequirementKind)
            raise ValueError(f"unknown requirement {text!r} (kinds: {known})") from None
        return cls(kind, subject)

    @classmethod
    def separation(cls, a: str | None = None, b: str | None = None) -> RequirementId:
        """The fleet's separation (no arguments) or the pair ``a``-``b``'s."""
        return cls(RequirementKind.SEPARATION, "" if a is None or b is None else f"{a}-{b}")


def requirement_kind(text: str) -> RequirementKind | None:
    """The kind of the requirement written ``text``, or None when it names none (a limit margin, say)."""
    try:
        return RequirementId.parse(text).kind
    except ValueError:
        return None


def is_safety_requirement(text: str) -> bool:
    """Whether the requirement written ``text`` (``workspace:uav1``, ``separation``, ...) is a safety requirement."""
    kind = requirement_kind(text)
    return kind is not None and kind.is_safety


def is_task_requirement(text: str) -> bool:
    """Whether the requirement written ``text`` is a task (``target:*`` or ``blade:*``)."""
    kind = requirement_kind(text)
    return kind is not None and kind.is_task
