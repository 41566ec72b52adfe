"""A fleet plan and its JSON document, format ``stl-fleet-plan/1``.

The document is one JSON object (see docs/plan_format.md)::

    {"format": "stl-fleet-plan/1", "scenario": NAME, "frame": "ENU",
     "dt": Ts, "horizon": T_N,
     "robustness": {"exact": r, "smooth": r~, "requirements": {name: rho}},
     "solver": {...stage timings [s], iterations, status...},
     "vehicles": {NAME: {"t": [...], "position": [[x, y, z], ...],
                         "velocity": [...], "acceleration": [...], "yaw": [...],
                         "tasks": [{"task", "start", "end"}]}}}

Conversion to and from the document is pure (dicts); reading and writing the
file is the shell's job.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planning.errors import PlanFormatError
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory

PLAN_FORMAT = "stl-fleet-plan/1"


@dataclass(frozen=True)
class Robustness:
    """Robustness of a plan [m].

    Attributes:
        exact: exact robustness of the whole mission formula (2).
        smooth: smooth (or weighted smooth) robustness the optimizer maximised,
            NaN when no optimizer ran.
        requirements: exact robustness of every named requirement.
    """

    exact: float
    smooth: float
    requirements: Mapping[str, float]

    def violated(self) -> dict[str, float]:
        """Requirements whose robustness is not positive, worst first."""
        bad = {k: v for k, v in self.requirements.items() if not v > 0}
        return dict(sorted(bad.items(), key=lambda kv: kv[1]))


@dataclass(frozen=True)
class VehiclePlan:
    """One vehicle's planned trajectory and its task windows."""

    trajectory: Trajectory
    tasks: tuple[TaskWindow, ...] = ()


@dataclass(frozen=True)
class Plan:
    """A whole fleet plan on the scenario's sampling grid."""

    scenario: str
    dt_s: float
    horizon_s: float
    vehicles: Mapping[str, VehiclePlan]
    robustness: Robustness
    solver: Mapping[str, Any] = field(default_factory=dict)

    def trajectories(self) -> dict[str, Trajectory]:
        """Vehicle name -> trajectory."""
        return {name: vp.trajectory for name, vp in self.vehicles.items()}


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def plan_to_document(plan: Plan) -> dict[str, Any]:
    """The plan as a JSON-ready dict (non-finite numbers become null)."""
    vehicles: dict[str, Any] = {}
    for name, vp in plan.vehicles.items():
        tr = vp.trajectory
        vehicles[name] = {
            "t": [round(float(x), 6) for x in tr.t_s],
            "position": np.round(tr.position_enu_m, 6).tolist(),
            "velocity": np.round(tr.velocity_enu_mps, 6).tolist(),
            "acceleration": np.round(tr.acceleration_enu_mps2, 6).tolist(),
            "yaw": np.round(tr.yaw_enu_rad, 6).tolist(),
            "tasks": [{"task": w.task, "start": w.start_s, "end": w.end_s} for w in vp.tasks],
        }
    return {
        "format": PLAN_FORMAT,
        "scenario": plan.scenario,
        "frame": "ENU",
        "dt": plan.dt_s,
        "horizon": plan.horizon_s,
        "robustness": {
            "exact": _num(plan.robustness.exact),
            "smooth": _num(plan.robustness.smooth),
            "requirements": {k: _num(v) for k, v in plan.robustness.requirements.items()},
        },
        "solver": dict(plan.solver),
        "vehicles": vehicles,
    }


def _get(doc: Mapping[str, Any], key: str, path: str) -> Any:
    if key not in doc:
        raise PlanFormatError(f"{path}{key}: missing")
    return doc[key]


def _array(value: Any, shape_tail: tuple[int, ...], path: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise PlanFormatError(f"{path}: not an array of numbers ({exc})") from None
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise PlanFormatError(f"{path}: expected shape (n, {', '.join(map(str, shape_tail))}), got {arr.shape}".replace("(n, )", "(n,)"))
    if not np.all(np.isfinite(arr)):
        raise PlanFormatError(f"{path}: contains NaN or infinite values")
    return arr


def _opt_float(value: Any, path: str) -> float:
    """A number, or NaN for JSON null; anything else is a format error."""
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PlanFormatError(f"{path}: expected a number, got {value!r}")
    return float(value)


def plan_from_document(doc: Any) -> Plan:
    """Parse a plan document; :class:`PlanFormatError` names the bad key."""
    if not isinstance(doc, Mapping):
        raise PlanFormatError("plan: the document must be a JSON object")
    fmt = _get(doc, "format", "")
    if fmt != PLAN_FORMAT:
        raise PlanFormatError(f"format: expected {PLAN_FORMAT!r}, got {fmt!r}")
    if _get(doc, "frame", "") != "ENU":
        raise PlanFormatError("frame: only 'ENU' plans are supported")
    robustness = _robustness_from_document(_get(doc, "robustness", ""))
    vdoc = _get(doc, "vehicles", "")
    if not isinstance(vdoc, Mapping) or not vdoc:
        raise PlanFormatError("vehicles: must be a non-empty object")
    vehicles = {str(name): _vehicle_plan_from_document(str(name), v) for name, v in vdoc.items()}
    dt = _opt_float(_get(doc, "dt", ""), "dt")
    horizon = _opt_float(_get(doc, "horizon", ""), "horizon")
    if not (dt > 0 and horizon > 0):
        raise PlanFormatError(f"dt, horizon: must be positive numbers, got {dt}, {horizon}")
    return Plan(
        scenario=str(_get(doc, "scenario", "")),
        dt_s=dt,
        horizon_s=horizon,
        vehicles=vehicles,
        robustness=robustness,
        solver=dict(doc.get("solver", {})),
    )


def _robustness_from_document(rob: Any) -> Robustness:
    if not isinstance(rob, Mapping):
        raise PlanFormatError("robustness: must be an object")
    req_doc = rob.get("requirements", {})
    if not isinstance(req_doc, Mapping):
        raise PlanFormatError("robustness.requirements: must be an object")
    reqs = {str(k): _opt_float(v, f"robustness.requirements.{k}") for k, v in req_doc.items()}
    return Robustness(
        exact=_opt_float(rob.get("exact"), "robustness.exact"),
        smooth=_opt_float(rob.get("smooth"), "robustness.smooth"),
        requirements=reqs,
    )


def _vehicle_plan_from_document(name: str, v: Any) -> VehiclePlan:
    p = f"vehicles.{name}."
    if not isinstance(v, Mapping):
        raise PlanFormatError(f"vehicles.{name}: must be an object")
    t = _array(_get(v, "t", p), (), p + "t")
    arrays = {
        "position": _array(_get(v, "position", p), (3,), p + "position"),
        "velocity": _array(_get(v, "velocity", p), (3,), p + "velocity"),
        "acceleration": _array(_get(v, "acceleration", p), (3,), p + "acceleration"),
        "yaw": _array(_get(v, "yaw", p), (), p + "yaw"),
    }
    for key, arr in arrays.items():
        if arr.shape[0] != t.shape[0]:
            raise PlanFormatError(f"{p}{key}: {arr.shape[0]} samples, but {p}t has {t.shape[0]}")
    try:
        traj = Trajectory(t, arrays["position"], arrays["velocity"], arrays["acceleration"], arrays["yaw"])
    except ValueError as exc:
        raise PlanFormatError(f"vehicles.{name}: {exc}") from None
    tasks_doc = v.get("tasks", [])
    if not isinstance(tasks_doc, list):
        raise PlanFormatError(f"{p}tasks: must be a list")
    windows = []
    for i, w in enumerate(tasks_doc):
        wp = f"{p}tasks[{i}]."
        if not isinstance(w, Mapping):
            raise PlanFormatError(f"{p}tasks[{i}]: must be an object")
        start = _opt_float(_get(w, "start", wp), wp + "start")
        end = _opt_float(_get(w, "end", wp), wp + "end")
        if not (math.isfinite(start) and math.isfinite(end) and start <= end):
            raise PlanFormatError(f"{p}tasks[{i}]: needs finite start <= end, got {start}, {end}")
        windows.append(TaskWindow(str(_get(w, "task", wp)), name, start, end))
    return VehiclePlan(traj, tuple(windows))
