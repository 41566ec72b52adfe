"""Flying a planned mission on the in-process simulator from tests and benchmarks.

:func:`fly` wires a :class:`~gcs.executor.MissionExecutor` to a fresh
:class:`~mavlink_bridge.sim.fleet.SimFleet` the way ``gcs fly --sim`` does,
injects gusts and blackouts on the mission clock, and returns what was flown
(the flight log read back, the verdict) and what the simulator itself saw
(modes, armed state, counters).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs.executor import FlightOutcome, FlyOptions, MissionExecutor
from gcs.flight_log import FlightData, FlightLog, ReplanRecord, read_flight_log
from gcs.plan_file import write_plan
from gcs.plausibility import PlausibilityLimits
from gcs.postflight import FlightFiles, PostFlight, analyse_flight, record_robustness
from gcs.recording import FlightRecorder
from gcs.scenario_file import load_scenario
from gcs.sim_vehicles import sim_vehicle_specs
from mavlink_bridge.clock import Clock, MonotonicClock
from mavlink_bridge.frames import enu_to_ned
from mavlink_bridge.link import Dialect, VehicleLink
from mavlink_bridge.sim.fleet import SimFleet
from mavlink_bridge.sim.vehicle import AirframeModel
from planning.pipeline import plan_mission
from planning.plan import Plan
from planning.replanner import Replanner
from planning.scenario import Autopilot, Scenario
from tests.sim_support import free_udp_base

ROOT = Path(__file__).resolve().parents[1]
#: Default clock speed of the simulated flights (times real time).
SPEED = 4.0
#: A flight kept its clock when neither the simulator nor the ground station fell behind it by more
#: than this [s, clock]: the plausibility gate's own allowance for a receive stall
#: (``PlausibilityLimits.stall_s``), beyond which the ground station itself calls timing suspect.
KEPT_CLOCK_S = PlausibilityLimits().stall_s


@dataclasses.dataclass
class Mission:
    scenario: Scenario
    plan: Plan
    plan_path: Path
    scenario_path: Path
    replanners: dict[str, Replanner]


def mission(name: str, tmp: Path) -> Mission:
    """Plan the bundled scenario ``name``, write the plan under ``tmp``, build the replanners."""
    return mission_from(ROOT / "scenarios" / f"{name}.yaml", tmp)


def mission_from(path: Path, tmp: Path) -> Mission:
    """Plan the scenario file ``path``, write the plan under ``tmp``, build the replanners."""
    name = path.stem
    scenario = load_scenario(path)
    plan = plan_mission(scenario)
    assert plan.robustness.exact > 0, f"{name}: the plan itself must satisfy the mission"
    plan_path = write_plan(plan, tmp / f"{name}.plan.json")
    replanners = {v: Replanner(scenario, plan, v) for v in scenario.vehicle_names}
    return Mission(scenario, plan, plan_path, path, replanners)


@dataclasses.dataclass
class Flown:
    outcome: FlightOutcome
    data: FlightData
    post: PostFlight
    files: FlightFiles
    modes: dict[str, list[str]]
    armed_at_end: dict[str, bool]
    counters: dict[str, dict[str, int]]
    final_z: dict[str, float]
    #: The simulator's ground truth: per vehicle, rows (clock time [s], east, north, up [m; ENU]).
    truth: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    #: Clock time of mission time 0 (None if the mission never started).
    t0_clock: float | None = None
    #: Every LOCAL_POSITION_NED the ground station received: per vehicle, rows (clock time it was
    #: received [s], the vehicle's own time_boot_ms [s]). A gap in the second column is the vehicle's
    #: own silence (blackout, or the simulator behind its clock); a gap only in the first is ours.
    heard: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    #: How the in-process simulator kept its clock: the clock time [s] between consecutive physics
    #: ticks (nominally ``physics_dt_s``; a starved simulator integrates a stale setpoint over longer).
    sim_tick_gaps_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    #: Setpoint ticks the ground station's streamer skipped because it fell behind its clock.
    skipped_ticks: int = 0
    #: The clock speed it was flown at (times real time).
    speed: float = SPEED
    #: The furthest the streamer fell behind its deadlines [s, clock] (the vehicle flew a stale setpoint).
    stream_behind_s: float = 0.0

    def timekeeping(self, horizon_s: float) -> Timekeeping:
        """How far the simulator and the ground station fell behind the clock in mission time [0, horizon]."""
        lag = 0.0
        t0 = self.t0_clock if self.t0_clock is not None else -np.inf
        for rows in self.heard.values():
            if len(rows) == 0:
                continue
            # Received (clock) minus sent (the vehicle's own stamp, on the same clock): the
            # smallest is the loopback latency, anything above it a backlog the receiver read late.
            delay = rows[:, 0] - rows[:, 1]
            during = (rows[:, 0] >= t0) & (rows[:, 0] <= t0 + horizon_s)
            if during.any():
                lag = max(lag, float(np.max(delay[during]) - np.min(delay)))
        stall = float(self.sim_tick_gaps_s.max()) if self.sim_tick_gaps_s.size else 0.0
        return Timekeeping(lag, stall, self.stream_behind_s)


@dataclasses.dataclass(frozen=True)
class Timekeeping:
    """Whether a simulated flight ran on its clock, which the in-process simulator cannot promise.

    The simulator and the ground station share one process and the machine's cores; on a starved
    machine the simulator integrates a stale setpoint over a long step, the streamer sends late, and
    the ground station reads telemetry late (it stamps a sample with the time the vehicle measured
    it, :class:`~gcs.sample_clock.SampleClock`, back-dating by at most ``KEPT_CLOCK_S``). A stale
    setpoint looks like tracking error that a real vehicle flying in real time on its own computer,
    fed by a ground station on its own, does not have.
    """

    #: Worst delay [s, clock] between a vehicle stamping a LOCAL_POSITION_NED and the ground station
    #: reading it, beyond the flight's smallest delay (the loopback latency).
    reception_lag_s: float
    #: Longest clock time [s] between two physics ticks of the simulator (nominally 0.01 s).
    sim_stall_s: float
    #: The furthest the ground station's setpoint streamer fell behind its deadlines [s, clock].
    stream_behind_s: float = 0.0

    @property
    def stale_s(self) -> float:
        """How long [s, clock] the vehicle may have flown a setpoint older than its reference's: the
        simulator's longest stall plus the streamer's, plus any reception lag beyond what the
        ground station back-dates (its samples then look late by the rest)."""
        return self.sim_stall_s + self.stream_behind_s + max(0.0, self.reception_lag_s - KEPT_CLOCK_S)

    def kept(self, limit_s: float = KEPT_CLOCK_S) -> bool:
        """All three below ``limit_s`` [s, clock]."""
        return max(self.reception_lag_s, self.sim_stall_s, self.stream_behind_s) <= limit_s

    def describe(self) -> str:
        return (f"reception lag {self.reception_lag_s:.2f} s, simulator stall {self.sim_stall_s:.2f} s, "
                f"streamer behind {self.stream_behind_s:.2f} s (clock)")


def _watch_modes(fleet: SimFleet, names: Sequence[str], stop: threading.Event, out: dict[str, list[str]],
                 truth: dict[str, list[tuple[float, float, float, float]]] | None = None) -> None:
    """The simulator's own mode of every vehicle, each change once (what the autopilot did),
    and its true position every 10 ms (ground truth, not telemetry)."""
    while not stop.is_set():
        now = fleet.clock.now()
        for n in names:
            m = fleet.mode_name(n)
            if not out[n] or out[n][-1] != m:
                out[n].append(m)
            if truth is not None:
                p = fleet.position_enu_m(n)
                truth[n].append((now, float(p[0]), float(p[1]), float(p[2])))
        time.sleep(0.01)


def _note_heard(rows: list[tuple[float, float]], clock: Clock, msg: Any) -> None:
    """A link listener: when each LOCAL_POSITION_NED arrived and the vehicle's own time in it."""
    if msg.get_type() == "LOCAL_POSITION_NED":
        rows.append((clock.now(), int(msg.time_boot_ms) / 1000.0))


def slow_replans(f: Flown) -> list[ReplanRecord]:
    """The replans of ``f`` that the machine's speed decided: a solve that took longer on the mission
    clock than the lead it was given (1.5 x the recent compute time), so its window had started before
    it was ready and was discarded (``late:``), or one that ran out of the replanner's real-time
    deadline (``timeout``)."""
    return [r for r in f.data.replans
            if (r.status == "discarded" and r.message.startswith("late:")) or r.status == "timeout"]


def fly_replanning_on_time(tmp: Path, m: Mission, *, speed: float = SPEED, **kwargs: Any) -> Flown:
    """:func:`fly_on_time`, also flown again slower while a replan was too slow.

    A replan's lead is measured by the warm-up solve; on a starved machine one solve can take ten
    times that (0.19 s against 0.017 s seen, at 2x real time), so its window is discarded and retried
    from later, with less mission time left, or it runs out of its deadline (:func:`slow_replans`).
    Near the horizon the retry has no time left at all, and the vehicle holds: the flight then tested
    the machine's load, not the replanner. Flown slower, the same solve costs less mission time.
    """
    def too_slow(f: Flown) -> str:
        slow = slow_replans(f)
        return f"{len(slow)} replan(s) too slow ({slow[0].status}: {slow[0].message.split(';')[0]})" if slow else ""

    return fly_on_time(tmp, m, speed=speed, again_if=too_slow, **kwargs)


def fly(
    tmp: Path,
    m: Mission,
    *,
    gusts: Sequence[tuple[str, float, tuple[float, float, float], float]] = (),
    blackouts: Sequence[tuple[str, float, float]] = (),
    impulses: Sequence[tuple[str, float, tuple[float, float, float]]] = (),
    wind_enu_mps: tuple[float, float, float] | None = None,
    seed: int = 0,
    options: FlyOptions | None = None,
    replan: bool = True,
    sim_scenario: Scenario | None = None,
    console: Any = None,
    on_tick: Callable[[float], None] | None = None,
    wait_disarmed_s: float = 0.0,
    speed: float = SPEED,
    packet_loss: Mapping[str, tuple[float, float]] | None = None,
    autopilot: Autopilot | None = None,
    link_hook: Callable[[dict[str, VehicleLink]], None] | None = None,
    at_mission_start: Callable[[dict[str, VehicleLink], float], None] | None = None,
    on_executor: Callable[[MissionExecutor], None] | None = None,
    airframe: AirframeModel = AirframeModel.DEFAULT,
    sim_params: Mapping[str, float] | None = None,
    estimate_error: tuple[float, float, float] | None = None,
) -> Flown:
    """Fly ``m`` on a fresh simulated fleet, the way ``gcs fly --sim`` does, and judge it.

    ``airframe`` is every simulated vehicle's physics; ``sim_params`` are set on every
    vehicle as soon as it has booted, before the ground station connects (as a parameter
    file loaded into the firmware). ``estimate_error`` (sigma_h [m], sigma_v [m], tau [s]) puts that
    error in every vehicle's position estimate from boot (``SimFleet.estimate_error``); ``Flown.truth``
    stays the true track.

    ``link_hook`` sees the links once opened (tests make them lose ACKs);
    ``at_mission_start`` is called with the links and the clock time of
    mission time 0 (tests start forging telemetry from there).
    """
    sc = m.scenario
    clock = MonotonicClock(speed)
    base = free_udp_base(len(sc.vehicles))
    fleet = SimFleet(sim_vehicle_specs(sim_scenario or sc, autopilot, airframe), clock, base_port=base, gcs_port=None,
                     seed=seed)
    files = FlightFiles.for_path(tmp / "f.flight.rrd")
    log = FlightLog(files.log, {"scenario": str(m.scenario_path), "plan": str(m.plan_path)})
    recorder = FlightRecorder(files.recording, sc)
    recorder.log_plan(m.plan.trajectories())
    links: dict[str, VehicleLink] = {}
    modes: dict[str, list[str]] = {n: [] for n in sc.vehicle_names}
    stop = threading.Event()
    truth: dict[str, list[tuple[float, float, float, float]]] = {n: [] for n in sc.vehicle_names}
    heard: dict[str, list[tuple[float, float]]] = {n: [] for n in sc.vehicle_names}
    watcher = threading.Thread(target=_watch_modes, args=(fleet, sc.vehicle_names, stop, modes, truth), daemon=True)
    started: list[float] = []
    executor: MissionExecutor | None = None
    outcome: FlightOutcome | None = None
    tick_times: list[float] = []
    sim_tick = fleet.tick

    def timed_tick() -> None:
        tick_times.append(clock.now())
        sim_tick()

    fleet.tick = timed_tick  # type: ignore[method-assign]
    try:
        fleet.start(background=True)
        for name, value in (sim_params or {}).items():
            fleet.set_param(None, name, value)  # before any ground station is connected
        if estimate_error is not None:
            fleet.estimate_error(None, *estimate_error)
        for veh, (p_in, p_out) in (packet_loss or {}).items():
            fleet.set_packet_loss(veh, p_in, p_out)
        if wind_enu_mps is not None:
            fleet.set_wind_enu(None, wind_enu_mps)
        watcher.start()
        for i, v in enumerate(sc.vehicles):
            dialect = Dialect.ARDUPILOTMEGA if (autopilot or v.mavlink.autopilot) is Autopilot.ARDUPILOT else Dialect.COMMON
            links[v.name] = VehicleLink(
                f"udpin:127.0.0.1:{base + i}", clock=clock, target_system=v.mavlink.system_id, name=v.name, dialect=dialect
            ).start()

        for name, link in links.items():
            link.add_listener(functools.partial(_note_heard, heard[name], clock))
        if link_hook is not None:
            link_hook(links)

        def on_start(t0: float) -> None:
            started.append(t0)
            if at_mission_start is not None:
                at_mission_start(links, t0)
            now = clock.now()
            for veh, t, acc_enu, dur in gusts:
                fleet.gust(veh, enu_to_ned(np.asarray(acc_enu)).tolist(), dur, start_in_s=max(0.0, t0 + t - now))
            for veh, t, dur in blackouts:
                fleet.blackout(veh, dur, start_in_s=max(0.0, t0 + t - now))
            for veh, t, dv_enu in impulses:
                fleet.velocity_impulse(veh, enu_to_ned(np.asarray(dv_enu)).tolist(), start_in_s=max(0.0, t0 + t - now))

        executor = MissionExecutor(
            sc, m.plan, links, clock, log, recorder=recorder, console=console,
            replanners=m.replanners if replan else {}, options=options or FlyOptions(replan=replan),
            on_mission_start=on_start, on_monitor_tick=on_tick,
        )
        if on_executor is not None:
            on_executor(executor)
        outcome = executor.run()
        streamer = executor.stream.streamer
        skipped = streamer.skipped_ticks if streamer is not None else 0
        stream_behind = streamer.max_behind_s if streamer is not None else 0.0
        deadline = clock.now() + wait_disarmed_s
        while clock.now() < deadline and any(fleet.armed(n) for n in sc.vehicle_names):
            time.sleep(0.02)
        armed = {n: fleet.armed(n) for n in sc.vehicle_names}
        counters = {n: dict(fleet.counters(n)) for n in sc.vehicle_names}
        final_z = {n: float(fleet.position_enu_m(n)[2]) for n in sc.vehicle_names}
    finally:
        stop.set()
        t_end = executor.mission_time() if executor is not None else 0.0
        log.close(t_end if np.isfinite(t_end) else 0.0, outcome.message if outcome is not None else "test aborted")
        for link in links.values():
            link.close()
        fleet.stop()
    post = analyse_flight(files, sc, m.plan)
    record_robustness(recorder, sc, post)
    recorder.close()
    assert outcome is not None
    return Flown(outcome, read_flight_log(files.log), post, files, modes, armed, counters, final_z,
                 {n: np.asarray(v, dtype=float).reshape(-1, 4) for n, v in truth.items()},
                 started[0] if started else None,
                 {n: np.asarray(v, dtype=float).reshape(-1, 2) for n, v in heard.items()},
                 np.diff(np.asarray(tick_times, dtype=float)), skipped, speed, stream_behind)


def fly_on_time(tmp: Path, m: Mission, *, speed: float = SPEED, before_attempt: Callable[[], None] | None = None,
                again_if: Callable[[Flown], str] | None = None, **kwargs: Any) -> Flown:
    """:func:`fly`, flown again at half the speed (down to real time) while it did not keep its clock.

    A flight whose simulator or ground station fell behind the clock (:class:`Timekeeping`) tested
    the machine's load, not the ground station: it is flown again slower, and at real time it is
    returned whatever happened, so the caller's assertions still judge every flight they see.
    Only for flights whose arguments hold no state of their own (no hooks that count calls), or
    whose caller resets that state in ``before_attempt``. ``again_if`` names another reason to fly
    again slower ('' when none).
    """
    attempt = 0
    while True:
        attempt += 1
        flight_dir = tmp / f"attempt{attempt}"
        flight_dir.mkdir(parents=True, exist_ok=True)
        if before_attempt is not None:
            before_attempt()
        f = fly(flight_dir, m, speed=speed, **kwargs)
        kept = f.timekeeping(m.scenario.timing.horizon_s)
        why = "" if kept.kept() else f"did not keep its clock ({kept.describe()})"
        why = why or (again_if(f) if again_if is not None else "")
        if not why or speed <= 1.0:
            return f
        warnings.warn(f"flight at {speed:g}x real time: {why}: flying it again at {max(1.0, speed / 2):g}x",
                      stacklevel=2)
        speed = max(1.0, speed / 2)
