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
from gcs.report import FlownMission, ReportFiles, write_report
from gcs.scenario_file import load_scenario
from planning.plan import Plan
from planning.scenario import Scenario
from planning.trajectory import Trajectory, splice, splice_window  # noqa: F401  (splice: public here too)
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
    verdict = flight_verdict(scenario, data.tracks, reference, data.end_reason, data.accuracy_m,
                             landings=data.landings, untrusted=data.untrusted)
    dt, horizon = scenario.timing.dt_s, scenario.timing.horizon_s
    flown = {n: resample_track(tr, dt, horizon) for n, tr in data.tracks.items()}
    report = write_report(files.stem, FlownMission(scenario, flown, verdict, reference, data.replans))
    return PostFlight(verdict, report, data)


def record_robustness(recorder: FlightRecorder, scenario: Scenario, result: PostFlight) -> None:
    """Log every requirement's robustness over the flown tracks (``robustness/<requirement>``)."""
    dt, horizon = scenario.timing.dt_s, scenario.timing.horizon_s
    flown = {n: resample_track(tr, dt, horizon) for n, tr in result.data.tracks.items()}
    if set(flown) != set(scenario.vehicle_names):
        return  # a vehicle without telemetry: the verdict already says so
    for name, (t, values) in requirement_signals(scenario, flown).items():
        recorder.log_robustness_series(t, name, values)
