"""The stl-fleet-plan/1 document: round trip and refusal of bad documents."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gcs.plan_file import read_plan, write_plan
from planning.errors import PlanFormatError
from planning.plan import (
    PLAN_FORMAT,
    Plan,
    Robustness,
    VehiclePlan,
    plan_from_document,
    plan_to_document,
)
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory


def _plan() -> Plan:
    dt = 0.1
    t = np.arange(0, 21) * dt
    a = np.zeros((21, 3))
    a[:10, 0] = 0.5
    a[10:20, 0] = -0.5
    v = np.zeros((21, 3))
    p = np.zeros((21, 3))
    for k in range(20):
        p[k + 1] = p[k] + v[k] * dt + 0.5 * a[k] * dt**2
        v[k + 1] = v[k] + a[k] * dt
    traj = Trajectory(t, p, v, a, np.zeros(21))
    return Plan(
        scenario="unit",
        dt_s=dt,
        horizon_s=2.0,
        vehicles={"uav1": VehiclePlan(traj, (TaskWindow("target:T1", "uav1", 0.5, 1.5),))},
        robustness=Robustness(0.3, 0.1, {"target:T1": 0.3, "home:uav1": float("nan")}),
        solver={"status": "ok", "total_s": 1.0},
    )


def test_round_trip_through_json(tmp_path: Path) -> None:
    plan = _plan()
    path = write_plan(plan, tmp_path / "p.json")
    doc = json.loads(path.read_text())
    assert doc["format"] == PLAN_FORMAT and doc["frame"] == "ENU"
    assert doc["robustness"]["requirements"]["home:uav1"] is None  # NaN is written as null
    back = read_plan(path)
    tr0, tr1 = plan.vehicles["uav1"].trajectory, back.vehicles["uav1"].trajectory
    np.testing.assert_allclose(tr1.position_enu_m, tr0.position_enu_m, atol=1e-6)
    np.testing.assert_allclose(tr1.velocity_enu_mps, tr0.velocity_enu_mps, atol=1e-6)
    assert back.vehicles["uav1"].tasks == plan.vehicles["uav1"].tasks
    assert back.robustness.exact == 0.3 and math.isnan(back.robustness.requirements["home:uav1"])


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(format="other/2"), "format"),
        (lambda d: d.update(frame="NED"), "frame"),
        (lambda d: d.pop("vehicles"), "vehicles: missing"),
        (lambda d: d["vehicles"]["uav1"].pop("velocity"), "vehicles.uav1.velocity: missing"),
        (lambda d: d["vehicles"]["uav1"]["position"].__setitem__(3, [0, "x", 0]), "vehicles.uav1.position"),
        (lambda d: d["vehicles"]["uav1"]["position"].__setitem__(3, [0, 0]), "vehicles.uav1.position"),
        (lambda d: d["vehicles"]["uav1"]["tasks"].__setitem__(0, {"task": "x"}), "tasks[0].start: missing"),
        (lambda d: d.update(robustness=[1, 2]), "robustness: must be an object"),
        (lambda d: d.update(dt=-1), "dt"),
        (lambda d: d["vehicles"]["uav1"]["t"].reverse(), "vehicles.uav1"),
    ],
)
def test_bad_documents_name_the_key(mutate, message: str) -> None:
    doc = copy.deepcopy(plan_to_document(_plan()))
    mutate(doc)
    with pytest.raises(PlanFormatError, match=message.replace("[", r"\[").replace("]", r"\]")):
        plan_from_document(doc)


def test_unreadable_file_is_a_format_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PlanFormatError, match="bad.json: not JSON"):
        read_plan(bad)
    with pytest.raises(PlanFormatError, match="cannot read"):
        read_plan(tmp_path / "missing.json")


def test_atomic_write_leaves_no_temporary(tmp_path: Path) -> None:
    write_plan(_plan(), tmp_path / "a" / "p.json")
    assert [p.name for p in (tmp_path / "a").iterdir()] == ["p.json"]


def test_a_short_time_array_is_named_against_the_others() -> None:
    doc = copy.deepcopy(plan_to_document(_plan()))
    doc["vehicles"]["uav1"]["t"] = doc["vehicles"]["uav1"]["t"][:5]
    with pytest.raises(PlanFormatError, match=r"vehicles\.uav1\.position: 21 samples, but vehicles\.uav1\.t has 5"):
        plan_from_document(doc)
