"""planning.requirements: the one writer and reader of requirement names."""

from __future__ import annotations

import pytest

from gcs.scenario_file import load_scenario
from planning.mission import mission_requirements
from planning.requirements import (
    RequirementId,
    RequirementKind,
    is_safety_requirement,
    is_task_requirement,
)
from planning.tasks import scenario_tasks


@pytest.mark.parametrize("rid", [
    RequirementId(RequirementKind.TARGET, "T1"), RequirementId(RequirementKind.BLADE, "B1_s0"), RequirementId(RequirementKind.WORKSPACE, "uav1"),
    RequirementId(RequirementKind.OBSTACLES, "uav2"), RequirementId(RequirementKind.HOME, "uav3"), RequirementId.separation(),
    RequirementId.separation("uav1", "uav2"), RequirementId(RequirementKind.TELEMETRY, "uav1"),
])
def test_text_round_trip(rid: RequirementId) -> None:
    assert RequirementId.parse(str(rid)) == rid


def test_text_forms_are_the_file_formats() -> None:
    # Plan files, flight logs and recordings carry these exact strings.
    assert str(RequirementId(RequirementKind.TARGET, "T1")) == "target:T1"
    assert str(RequirementId.separation()) == "separation"
    assert str(RequirementId.separation("a", "b")) == "separation:a-b"


def test_unknown_kind_is_a_one_line_error_naming_it() -> None:
    with pytest.raises(ValueError, match="'speed:uav1'"):
        RequirementId.parse("speed:uav1")
    assert not is_safety_requirement("velocity:uav1") and not is_task_requirement("velocity:uav1")


def test_every_requirement_of_the_bundled_missions_parses_and_is_classified() -> None:
    for name in ("wind_turbine", "two_drones"):
        scenario = load_scenario(f"scenarios/{name}.yaml")
        reqs = mission_requirements(scenario)
        kinds = {RequirementId.parse(r).kind for r in reqs}
        assert RequirementKind.WORKSPACE in kinds and RequirementKind.HOME in kinds
        for r in reqs:
            rid = RequirementId.parse(r)
            assert rid.kind.is_safety != rid.kind.is_task
            assert is_task_requirement(r) == (rid.kind in (RequirementKind.TARGET, RequirementKind.BLADE))
        assert {t.name for t in scenario_tasks(scenario)} == {r for r in reqs if is_task_requirement(r)}
