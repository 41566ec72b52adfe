"""After a flight: files of a flight, and the verdict computed from its log.

A flight recorded as ``FLIGHT.rrd`` keeps its other files beside it, with the
same stem: ``FLIGHT.jsonl`` (the flight log, the source of truth),
``FLIGHT.verdict.json``, ``FLIGHT.verdict.md`` and ``FLIGHT.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gcs.flight_log import FlightData, read_flight_log
from gcs.plan_file import read_plan
from gcs.recording import FlightRecorder
from gcs.report import ReportFiles, write_report
from gcs.scenario_file import load_scenario
from planning.plan import Plan
from planning.scenario import Scenario
from planning.trajectory import Trajectory
from planning.verdict import Verdict, flight_verdict, requirement_signals, resample_track


@dataclass(frozen=True)
class FlightFiles:
    """The files of one flight, all sharing ``stem``."""

    stem: Path

    @classmethod
    def for_path(cls, path: str | Path) -> FlightFiles:
        """From any of the flight's files (``.rrd``, ``.jsonl``, ...) or its stem."""
        p = Path(path)
        name = p.name
        for suffix in (".verdict.json", ".verdict.md", ".rrd", ".jsonl", ".png"):
            if name.endswith(suffix):
                return cls(p.with_name(name[: -len(suffix)]))
        return cls(p)

    def _with(self, suffix: str) -> Path:
        return self.stem.with_name(self.stem.name + suffix)

    @property
    def recording(self) -> Path:
        return self._with(".rrd")

    @property
    def log(self) -> Path:
        return self._with(".jsonl")


def spliced_reference(plan: Plan, data: FlightData) -> dict[str, Trajectory]:
    """The reference each vehicle flew: the plan with every accepted replan window spliced in, in order."""
    out: dict[str, Trajectory] = {}
    for name, vp in plan.vehicles.items():
        traj = vp.trajectory
        for window in data.windows.get(name, ()):
            traj = splice_window(traj, window, vp.trajectory)
        out[name] = traj
    return out


def splice_window(current: Trajectory, window: Trajectory, plan: Trajectory) -> Trajectory:
    """What a vehicle flies after a replan: ``current`` before ``window``, the window, then ``plan``.

    A replan window rejoins the *original* plan (not an earlier replan that
    may still run past the new window's end), so the part after it is the
    plan's; before it, the reference in force until then.
    """
    import numpy as np

    before = current.t_s < window.t0_s - 1e-9
    after = plan.t_s > window.t_end_s + 1e-9
    t = [current.t_s[before]]
    p = [current.position_enu_m[before]]
    v = [current.velocity_enu_mps[before]]
    a = [current.acceleration_enu_mps2[before]]
    y = [current.yaw_enu_rad[before]]
    edge = window.t0_s - 2 * _EDGE_S
    if np.any(before) and current.t_s[before][-1] < edge - _EDGE_S:
        # The old reference right up to the switch, then the window's start
        # state from just before it: the step to where the vehicle is happens
        # inside (t0 - 2 EDGE, t0 - EDGE), not spread over a sampling interval
        # as a fake fast move, and a setpoint sampled a float rounding before
        # t0 is already the window's.
        s = current.sample(edge)
        t.append(np.array([edge, window.t0_s - _EDGE_S]))
        p.append(np.array([s.position_enu_m, window.position_enu_m[0]]))
        v.append(np.array([s.velocity_enu_mps, window.velocity_enu_mps[0]]))
        a.append(np.array([s.acceleration_enu_mps2, window.acceleration_enu_mps2[0]]))
        y.append(np.array([s.yaw_enu_rad, window.yaw_enu_rad[0]]))
    return Trajectory(
        np.concatenate(t + [window.t_s, plan.t_s[after]]),
        np.concatenate(p + [window.position_enu_m, plan.position_enu_m[after]]),
        np.concatenate(v + [window.velocity_enu_mps, plan.velocity_enu_mps[after]]),
        np.concatenate(a + [window.acceleration_enu_mps2, plan.acceleration_enu_mps2[after]]),
        np.concatenate(y + [window.yaw_enu_rad, plan.yaw_enu_rad[after]]),
    )


#: How long before a replan window's start the spliced reference still follows the old one [s].
_EDGE_S = 1e-6


def splice(base: Trajectory, window: Trajectory) -> Trajectory:
    """``base`` with the samples inside ``window``'s time span replaced by ``window``'s."""
    import numpy as np

    t = base.t_s
    before = t < window.t0_s - 1e-9
    after = t > window.t_end_s + 1e-9
    return Trajectory(
        np.concatenate([t[before], window.t_s, t[after]]),
        np.concatenate([base.position_enu_m[before], window.position_enu_m, base.position_enu_m[after]]),
        np.concatenate([base.velocity_enu_mps[before], window.velocity_enu_mps, base.velocity_enu_mps[after]]),
        np.concatenate([base.acceleration_enu_mps2[before], window.acceleration_enu_mps2, base.acceleration_enu_mps2[after]]),
        np.concatenate([base.yaw_enu_rad[before], window.yaw_enu_rad, base.yaw_enu_rad[after]]),
    )


@dataclass(frozen=True)
class PostFlight:
    """The verdict of a flight and where its report went."""

    verdict: Verdict
    files: ReportFiles
    data: FlightData


def analyse_flight(
    files: FlightFiles, scenario: Scenario | None = None, plan: Plan | None = None
) -> PostFlight:
    """Read the flight log, compute the verdict from it, write the report files.

    The scenario and plan are read from the paths in the log's header unless given.
    """
    data = read_flight_log(files.log)
    if scenario is None:
        scenario = load_scenario(data.header["scenario"])
    if plan is None:
        plan = read_plan(data.header["plan"])
    reference = spliced_reference(plan, data)
    verdict = flight_verdict(scenario, data.tracks, reference, data.replans, data.end_reason)
    dt, horizon = scenario.timing.dt_s, scenario.timing.horizon_s
    flown = {n: resample_track(tr, dt, horizon) for n, tr in data.tracks.items()}
    report = write_report(files.stem, scenario, flown, verdict, reference)
    return PostFlight(verdict, report, data)


def record_robustness(recorder: FlightRecorder, scenario: Scenario, result: PostFlight) -> None:
    """Log every requirement's robustness over the flown tracks (``robustness/<requirement>``)."""
    dt, horizon = scenario.timing.dt_s, scenario.timing.horizon_s
    flown = {n: resample_track(tr, dt, horizon) for n, tr in result.data.tracks.items()}
    if set(flown) != set(scenario.vehicle_names):
        return  # a vehicle without telemetry: the verdict already says so
    for name, (t, values) in requirement_signals(scenario, flown).items():
        recorder.log_robustness_series(t, name, values)
