"""rerun-sdk recordings of plans and flights.

Entity layout (all positions in the scenario's ENU frame, metres; the
``mission`` timeline is mission time in seconds):

- ``scenario/workspace``, ``scenario/obstacles``, ``scenario/targets``,
  ``scenario/blades/<blade>`` (sides as boxes, the blade as a segment): static.
- ``plan/<vehicle>``: the planned path (line strip), static.
- ``replan/<vehicle>/<k>``: the k-th replanned window, logged when it is made.
- ``vehicles/<vehicle>/position`` and ``.../heading`` (arrow): live.
- ``setpoints/<vehicle>``: the setpoint sent, live.
- ``events``: text log (deviations, replans, failsafes).
- ``robustness/<requirement>``: per-requirement robustness over time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import rerun as rr

from planning.scenario import Box, Scenario
from planning.trajectory import Trajectory

_PALETTE = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240)]


def _boxes(boxes: list[Box], color: tuple[int, int, int]) -> rr.Boxes3D:
    return rr.Boxes3D(
        centers=[b.center for b in boxes],
        half_sizes=[b.half_size for b in boxes],
        labels=[b.name for b in boxes],
        colors=[color] * len(boxes),
    )


class FlightRecorder:
    """Writes one ``.rrd`` file; every method is cheap enough for the flight loop.

    The file is written incrementally by rerun's file sink, so a crash or a
    Ctrl-C loses at most what rerun still buffers; :meth:`close` flushes it.
    """

    def __init__(self, path: str | Path, scenario: Scenario, application_id: str = "stl_fleet_gcs") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self._rec = rr.RecordingStream(application_id)
        self._rec.save(str(self.path))
        self._colors = {v: _PALETTE[i % len(_PALETTE)] for i, v in enumerate(scenario.vehicle_names)}
        self._replans: dict[str, int] = {}
        self._log_scenario()

    def _log_scenario(self) -> None:
        sc, rec = self.scenario, self._rec
        rec.log("scenario/workspace", _boxes([sc.workspace], (128, 128, 128)), static=True)
        if sc.obstacles:
            rec.log("scenario/obstacles", _boxes(list(sc.obstacles), (90, 90, 90)), static=True)
        if sc.targets:
            rec.log("scenario/targets", _boxes([t.region for t in sc.targets], (255, 200, 0)), static=True)
        for blade in sc.blades:
            rec.log(f"scenario/blades/{blade.name}/sides", _boxes([s.region for s in blade.sides], (0, 200, 255)), static=True)
            rec.log(
                f"scenario/blades/{blade.name}/segment",
                rr.LineStrips3D([[blade.rotor_shaft, blade.leading_edge]], colors=[(255, 255, 255)]),
                static=True,
            )
        rec.log(
            "scenario/homes",
            _boxes([v.home_region for v in sc.vehicles], (200, 200, 200)),
            static=True,
        )

    def log_plan(self, trajectories: Mapping[str, Trajectory]) -> None:
        """The original plan of every vehicle, as static line strips."""
        for name, tr in trajectories.items():
            self._rec.log(
                f"plan/{name}",
                rr.LineStrips3D([tr.position_enu_m], colors=[self._colors.get(name, (255, 255, 255))]),
                static=True,
            )

    def log_replan(self, t_s: float, vehicle: str, window: Trajectory) -> None:
        """A replanned window of ``vehicle``, logged at mission time ``t_s``."""
        k = self._replans.get(vehicle, 0)
        self._replans[vehicle] = k + 1
        self._rec.set_time("mission", duration=t_s)
        self._rec.log(f"replan/{vehicle}/{k}", rr.LineStrips3D([window.position_enu_m], colors=[(255, 0, 255)]))

    def log_state(self, t_s: float, vehicle: str, pos_enu_m: np.ndarray, yaw_enu_rad: float) -> None:
        """Live position and heading of ``vehicle`` at mission time ``t_s``."""
        rec = self._rec
        rec.set_time("mission", duration=t_s)
        color = self._colors.get(vehicle, (255, 255, 255))
        rec.log(f"vehicles/{vehicle}/position", rr.Points3D([pos_enu_m], colors=[color], radii=[0.15]))
        if math.isfinite(yaw_enu_rad):
            head = [0.6 * math.cos(yaw_enu_rad), 0.6 * math.sin(yaw_enu_rad), 0.0]
            rec.log(f"vehicles/{vehicle}/heading", rr.Arrows3D(origins=[pos_enu_m], vectors=[head], colors=[color]))

    def log_setpoint(self, t_s: float, vehicle: str, pos_enu_m: np.ndarray) -> None:
        """The setpoint sent to ``vehicle`` at mission time ``t_s``."""
        self._rec.set_time("mission", duration=t_s)
        self._rec.log(f"setpoints/{vehicle}", rr.Points3D([pos_enu_m], radii=[0.05], colors=[(255, 255, 255)]))

    def log_event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """A line in the event log (deviation, replan, failsafe...)."""
        self._rec.set_time("mission", duration=max(0.0, t_s))
        self._rec.log("events", rr.TextLog(text, level=level))

    def log_robustness(self, t_s: float, requirements: Mapping[str, float]) -> None:
        """Per-requirement robustness [m] at mission time ``t_s``."""
        self._rec.set_time("mission", duration=t_s)
        for name, value in requirements.items():
            if math.isfinite(value):
                self._rec.log(f"robustness/{name.replace(':', '/')}", rr.Scalars(float(value)))

    def log_robustness_series(self, t_s: np.ndarray, name: str, values: np.ndarray) -> None:
        """A whole robustness signal at once (columnar, for post-flight logging)."""
        self._rec.send_columns(
            f"robustness/{name.replace(':', '/')}",
            indexes=[rr.TimeColumn("mission", duration=np.asarray(t_s, dtype=float))],
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)),
        )

    def close(self) -> None:
        """Flush everything to the file."""
        self._rec.flush()
        self._rec.disconnect()


def recorded_entities(path: str | Path) -> set[str]:
    """Entity paths present in a ``.rrd`` file (without the leading slash)."""
    from rerun.chunk import RrdReader

    return {c.entity_path.lstrip("/") for c in RrdReader(str(path)).stream()}


def record_plan(path: str | Path, scenario: Scenario, trajectories: Mapping[str, Trajectory]) -> Path:
    """A recording of a plan alone (for ``gcs view PLAN.json``): scenario, paths, motion."""
    rec = FlightRecorder(path, scenario)
    rec.log_plan(trajectories)
    for name, tr in trajectories.items():
        step = max(1, int(round(0.1 / max(tr.dt_s, 1e-9))))
        for k in range(0, len(tr.t_s), step):
            rec.log_state(float(tr.t_s[k]), name, tr.position_enu_m[k], float(tr.yaw_enu_rad[k]))
    rec.close()
    return Path(path)
