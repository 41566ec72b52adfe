"""``gcs fly SCENARIO.yaml PLAN.json --sim | --connect NAME=URL ... | --manifest M``.

Flies the plan: pre-flight checks, take-off, every vehicle on one mission
clock, replanning a vehicle that drifts further than ``replan.threshold``,
landing at the end (or at once on Ctrl-C or a lost link), then the
post-flight verdict from the recorded telemetry.
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.commands.connect import add_connect_arguments, add_estimate_timeout, vehicle_urls
from gcs.inputs import load_or_refuse
from gcs.plan_file import check_writable
from planning.plan import Plan
from planning.scenario import Autopilot, Scenario

HELP = "Fly a plan (in-process simulator or real vehicles), replan on deviation, record, and judge the flight."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("plan", help="plan JSON file (stl-fleet-plan/1)")
    where = parser.add_argument_group("vehicles")
    where.add_argument("--sim", action="store_true", help="fly the in-process simulator (one vehicle per scenario vehicle)")
    add_connect_arguments(where)
    where.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes, raw or hex) for every link")
    sim = parser.add_argument_group("simulator (with --sim)")
    sim.add_argument("--speed", type=float, default=1.0, help="fly this many times faster than real time (default 1)")
    sim.add_argument("--autopilot", choices=["px4", "ardupilot"], help="simulate every vehicle as this autopilot")
    sim.add_argument("--gust", action="append", default=[], metavar="VEH:T:E,N,U:DUR",
                     help=f"a gust on VEH at mission time T [s]: extra acceleration E,N,U [m/s^2, at most {MAX_GUST_MPS2:g}] for DUR [s]")
    sim.add_argument("--impulse", action="append", default=[], metavar="VEH:T:E,N,U",
                     help=f"a sharp gust: velocity change E,N,U [m/s, at most {MAX_IMPULSE_MPS:g}] on VEH at mission time T")
    sim.add_argument("--blackout", action="append", default=[], metavar="VEH:T:DUR",
                     help="no packets to or from VEH for DUR [s] from mission time T")
    sim.add_argument("--packet-loss", action="append", default=[], metavar="VEH:IN,OUT",
                     help="probability of losing each packet to (IN) and from (OUT) VEH")
    sim.add_argument("--estimate-error", action="append", default=[], metavar="[VEH:]SIGMA_H,SIGMA_V,TAU",
                     help="an error in the position estimate of VEH (default every vehicle), as GPS gives PX4 SIH's EKF2: "
                          f"a Gauss-Markov process, 1 sigma SIGMA_H [m] north/east and SIGMA_V [m] down (at most "
                          f"{MAX_ESTIMATE_SIGMA_M:g}), correlation time TAU [s]; the vehicle flies on it and reports the sigmas")
    sim.add_argument("--wind", metavar="E,N,U", help=f"steady wind [m/s; ENU, at most {MAX_WIND_MPS:g}] on every vehicle (--wind -2,0,0 or --wind=-2,0,0)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the simulator's random faults")
    sim.add_argument("--airframe", choices=["default", "sih"], default="default",
                     help="physics: our point mass (default) or PX4 SIH's quadrotor, drag SIH_KDV/SIH_MASS (PX4 only)")
    parser.add_argument("--record", help="recording FLIGHT.rrd (default: next to the plan, PLAN-stem.flight.rrd)")
    parser.add_argument("--no-record", action="store_true", help="no rerun recording (the flight log is always kept)")
    parser.add_argument("--no-replan", action="store_true", help="never replan (follow the plan whatever happens)")
    parser.add_argument("--rate", type=float, default=20.0, help="setpoint rate [Hz] (default 20)")
    parser.add_argument("--takeoff-height", type=float, default=1.5, metavar="M",
                        help="climb to at least this height above the ground before flying to the plan's start "
                             "[m] (default 1.5: well above GPS height noise)")
    parser.add_argument("--replan-threshold", type=float, metavar="M",
                        help="replan when a vehicle is this far from its reference [m] (default: the scenario's "
                             "replan.threshold)")
    parser.add_argument("--threshold-sigmas", type=float, default=1.0, metavar="K",
                        help="replan threshold at least K x the vehicle's reported position accuracy "
                             "(default 1; 0: the scenario's replan.threshold as given)")
    add_estimate_timeout(parser, "pre-flight: wait")
    parser.add_argument("--accept-violations", action="store_true",
                        help="fly a plan whose only violations are task requirements (target:*, blade:*; each is listed); "
                             "a plan breaking safety, dynamics or limits is never flown")


@dataclass(frozen=True)
class _Fault:
    kind: str
    vehicle: str
    t_s: float
    vector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration_s: float = 0.0


MAX_GUST_MPS2 = 50.0
"""Largest gust acceleration magnitude accepted [m/s^2] (5 g: beyond any multirotor's authority)."""
MAX_IMPULSE_MPS = 30.0
"""Largest velocity impulse magnitude accepted [m/s]."""
MAX_WIND_MPS = 30.0
"""Largest steady wind speed accepted [m/s] (a storm; multirotors are rated for about 10-15)."""
MAX_FAULT_DURATION_S = 3600.0
"""Longest gust or blackout accepted [s]; also the longest estimate-error correlation time."""
MAX_ESTIMATE_SIGMA_M = 10.0
"""Largest estimate-error 1 sigma accepted [m] (a GPS without corrections is 2-5 m)."""

_FAULT_OPTIONS = ("--gust", "--impulse", "--blackout", "--packet-loss", "--wind", "--estimate-error")


def prepare_argv(argv: list[str]) -> list[str]:
    """Join a fault option with a value that starts with a minus sign (``--wind -2,0,0``).

    argparse takes ``-2,0,0`` for an option name and refuses ``--wind -2,0,0``
    ("expected one argument"); as ``--wind=-2,0,0`` it is a value.
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if arg in _FAULT_OPTIONS and len(nxt) > 1 and nxt[0] == "-" and (nxt[1].isdigit() or nxt[1] == "."):
            out.append(f"{arg}={nxt}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def _float(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{what}: expected a finite number, got {text!r}")
    return value


def _vec3(text: str, what: str, max_norm: float | None = None, unit: str = "") -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"{what}: expected three numbers E,N,U, got {text!r}")
    vals = tuple(_float(p, what) for p in parts)
    vec = (vals[0], vals[1], vals[2])
    if max_norm is not None and math.hypot(*vec) > max_norm:
        raise ValueError(f"{what}: magnitude {math.hypot(*vec):.3g} {unit} is above the accepted {max_norm:g} {unit}, got {text!r}")
    return vec


def parse_wind(text: str) -> tuple[float, float, float]:
    """``--wind E,N,U`` [m/s; ENU], finite and at most :data:`MAX_WIND_MPS`; ValueError naming the option."""
    return _vec3(text, "--wind", MAX_WIND_MPS, "m/s")


def _vehicle(scenario: Scenario, v: str, opt: str) -> str:
    """``v`` if the scenario has that vehicle; else ValueError naming the option ``opt``."""
    if v not in scenario.vehicle_names:
        raise ValueError(f"{opt}: no vehicle {v!r} in the scenario (vehicles: {', '.join(scenario.vehicle_names)})")
    return v


def parse_faults(args: argparse.Namespace, scenario: Scenario) -> list[_Fault]:
    """The fault options as data, range-checked; ValueError naming the bad option."""
    horizon = scenario.timing.horizon_s
    out: list[_Fault] = []

    def vehicle(v: str, opt: str) -> str:
        return _vehicle(scenario, v, opt)

    def when(text: str, opt: str) -> float:
        t = _float(text, f"{opt} T")
        if not 0 <= t < horizon:
            raise ValueError(f"{opt} T: mission time {t:g} s is not in [0, {horizon:g}) s (the mission's horizon); it would never happen")
        return t

    def duration(text: str, opt: str, most: float) -> float:
        d = _float(text, f"{opt} DUR")
        if not 0 < d <= most:
            raise ValueError(f"{opt} DUR: {d:g} s is not in (0, {most:g}] s")
        return d

    for g in args.gust:
        p = g.split(":")
        if len(p) != 4:
            raise ValueError(f"--gust {g!r}: expected VEH:T:E,N,U:DUR")
        out.append(_Fault("gust", vehicle(p[0], "--gust"), when(p[1], "--gust"),
                          _vec3(p[2], "--gust E,N,U", MAX_GUST_MPS2, "m/s^2"), duration(p[3], "--gust", MAX_FAULT_DURATION_S)))
    for g in args.impulse:
        p = g.split(":")
        if len(p) != 3:
            raise ValueError(f"--impulse {g!r}: expected VEH:T:E,N,U")
        out.append(_Fault("impulse", vehicle(p[0], "--impulse"), when(p[1], "--impulse"),
                          _vec3(p[2], "--impulse E,N,U", MAX_IMPULSE_MPS, "m/s")))
    for b in args.blackout:
        p = b.split(":")
        if len(p) != 3:
            raise ValueError(f"--blackout {b!r}: expected VEH:T:DUR")
        out.append(_Fault("blackout", vehicle(p[0], "--blackout"), when(p[1], "--blackout"),
                          duration_s=duration(p[2], "--blackout", MAX_FAULT_DURATION_S)))
    for pl in args.packet_loss:
        p = pl.split(":")
        if len(p) != 2 or len(p[1].split(",")) != 2:
            raise ValueError(f"--packet-loss {pl!r}: expected VEH:IN,OUT")
        i, o = (_float(x, "--packet-loss") for x in p[1].split(","))
        if not (0 <= i <= 1 and 0 <= o <= 1):
            raise ValueError(f"--packet-loss {pl!r}: probabilities must be in [0, 1]")
        out.append(_Fault("loss", vehicle(p[0], "--packet-loss"), 0.0, (i, o, 0.0)))
    out += _estimate_errors(getattr(args, "estimate_error", []), scenario)
    return out


def _estimate_errors(values: list[str], scenario: Scenario) -> list[_Fault]:
    """``--estimate-error [VEH:]SIGMA_H,SIGMA_V,TAU``: one fault per vehicle it names (none: every one)."""
    out: dict[str, _Fault] = {}
    for text in values:
        veh, _, numbers = text.rpartition(":")
        parts = numbers.split(",")
        if len(parts) != 3:
            raise ValueError(f"--estimate-error {text!r}: expected [VEH:]SIGMA_H,SIGMA_V,TAU")
        if veh:
            _vehicle(scenario, veh, "--estimate-error")
        sh, sv = (_float(x, f"--estimate-error {name}") for x, name in zip(parts[:2], ("SIGMA_H", "SIGMA_V"), strict=True))
        tau = _float(parts[2], "--estimate-error TAU")
        for name, sigma in (("SIGMA_H", sh), ("SIGMA_V", sv)):
            if not 0 <= sigma <= MAX_ESTIMATE_SIGMA_M:
                raise ValueError(f"--estimate-error {name}: {sigma:g} m is not in [0, {MAX_ESTIMATE_SIGMA_M:g}] m")
        if not 0 < tau <= MAX_FAULT_DURATION_S:
            raise ValueError(f"--estimate-error TAU: {tau:g} s is not in (0, {MAX_FAULT_DURATION_S:g}] s")
        for v in [veh] if veh else scenario.vehicle_names:
            if v in out:
                raise ValueError(f"--estimate-error: {v} is given an estimate error twice")
            out[v] = _Fault("estimate_error", v, 0.0, (sh, sv, tau))
    return list(out.values())


def run(args: argparse.Namespace) -> int:
    inputs = load_or_refuse("fly", args.scenario, args.plan)
    if inputs is None:
        return 2
    scenario, plan = inputs.scenario, inputs.plan
    from planning.mission import evaluate

    if not (args.rate > 2.0 and args.rate <= 100.0):
        print(f"gcs fly: --rate must be in (2, 100] Hz (PX4 needs more than 2 Hz), got {args.rate}", file=sys.stderr)
        return 2
    if not (args.speed > 0 and math.isfinite(args.speed)):
        print(f"gcs fly: --speed must be positive, got {args.speed}", file=sys.stderr)
        return 2
    for opt, val, lo in (("--takeoff-height", args.takeoff_height, 0.3), ("--threshold-sigmas", args.threshold_sigmas, 0.0),
                         ("--estimate-timeout", args.estimate_timeout, 0.1)):
        if not (math.isfinite(val) and val >= lo):
            print(f"gcs fly: {opt} must be a number >= {lo:g}, got {val}", file=sys.stderr)
            return 2
    if args.replan_threshold is not None and not (math.isfinite(args.replan_threshold) and args.replan_threshold > 0):
        print(f"gcs fly: --replan-threshold must be a positive number of metres, got {args.replan_threshold}",
              file=sys.stderr)
        return 2
    if args.sim and (args.connect or args.manifest):
        print("gcs fly: --sim flies the simulator; it cannot be combined with --connect or --manifest", file=sys.stderr)
        return 2
    if args.sim == bool(args.connect or args.manifest):
        print("gcs fly: say where the vehicles are: --sim, or --connect NAME=URL / --manifest FILE", file=sys.stderr)
        return 2
    try:
        faults = parse_faults(args, scenario)
        if args.wind:
            wind = parse_wind(args.wind)
    except ValueError as exc:
        print(f"gcs fly: {exc}", file=sys.stderr)
        return 2
    if faults and not args.sim:
        print("gcs fly: fault injection (--gust, --blackout, ...) needs --sim", file=sys.stderr)
        return 2
    refusal = flight_refusal(scenario, plan, accept_violations=args.accept_violations)
    if refusal is not None:
        print(f"gcs fly: {refusal}", file=sys.stderr)
        return 1
    rob = evaluate(scenario, plan.trajectories())
    for k, v in rob.violated().items():
        print(f"gcs fly: plan VIOLATES {k}: robustness {v:+.3f} m (accepted: --accept-violations)", file=sys.stderr)
    return _fly(args, scenario, plan, faults, wind if args.wind else None)


def flight_refusal(scenario: Scenario, plan: Plan, *, accept_violations: bool) -> str | None:
    """Why a plan must not be flown (one line naming the requirement and its margin), or None.

    A plan that breaks a safety requirement (workspace, obstacles, separation,
    return home), the dynamics or a vehicle limit is never flown. A plan
    whose only violations are task requirements (``target:*``, ``blade:*``)
    is flown with ``accept_violations``.
    """
    from planning.mission import evaluate
    from planning.plan_checks import margin_unit, plan_admissibility
    from planning.requirements import is_task_requirement

    adm = plan_admissibility(scenario, plan)
    fails = adm.failures()
    if fails:
        name, margin = next(iter(fails.items()))
        unit = margin_unit(name)
        more = f" (and {len(fails) - 1} more: {', '.join(list(fails)[1:4])})" if len(fails) > 1 else ""
        return (f"refusing to fly: the plan violates {name} by {-margin:.3f} {unit}{more}; "
                "a plan that breaks safety, dynamics or limits is never flown (re-plan it)")
    rob = evaluate(scenario, plan.trajectories())
    tasks = {k: v for k, v in rob.violated().items() if is_task_requirement(k)}
    if tasks and not accept_violations:
        worst, value = next(iter(tasks.items()))
        more = f" (and {len(tasks) - 1} more)" if len(tasks) > 1 else ""
        return (f"refusing to fly: the plan violates {worst}: robustness {value:+.3f} m{more} "
                "(--accept-violations flies a plan whose only violations are tasks)")
    return None


class _StickyInterrupt:
    """Ctrl-C that is remembered: CasADi swallows a KeyboardInterrupt inside IPOPT."""

    def __init__(self) -> None:
        self.pending = False

    def handler(self, _signum: int, _frame: object) -> None:
        self.pending = True
        raise KeyboardInterrupt


_INTERRUPT = _StickyInterrupt()


def _flight_files(args: argparse.Namespace) -> Any:
    """Where this flight's files go; never over an earlier flight's.

    Default: beside the plan, ``PLAN-stem.flight.*``. ``--record DIR`` puts
    them inside DIR. If a flight is already recorded there, this one gets the
    next free number (``.flight-2.*``, ...), so no earlier flight is lost.
    """
    from gcs.postflight import FlightFiles

    plan_stem = Path(args.plan).name.removesuffix(".json").removesuffix(".plan")
    if args.record:
        record = Path(args.record)
        if record.is_dir():
            record = record / f"{plan_stem}.flight.rrd"
    else:
        record = Path(args.plan).with_name(f"{plan_stem}.flight.rrd")
    files = FlightFiles.for_path(record)

    def taken(f: FlightFiles) -> bool:
        return f.log.exists() or f.recording.exists()

    if taken(files):
        k = 2
        while taken(FlightFiles(files.stem.with_name(f"{files.stem.name}-{k}"))):
            k += 1
        newer = FlightFiles(files.stem.with_name(f"{files.stem.name}-{k}"))
        print(f"gcs fly: {files.log} holds an earlier flight; this one is recorded as {newer.stem}.*", file=sys.stderr)
        files = newer
    return files


def _fly(args: argparse.Namespace, scenario: Scenario, plan: Any, faults: list[_Fault], wind: tuple[float, float, float] | None) -> int:
    import signal
    import threading

    in_main = threading.current_thread() is threading.main_thread()
    _INTERRUPT.pending = False
    previous = signal.signal(signal.SIGINT, _INTERRUPT.handler) if in_main else None
    try:
        return _fly_inner(args, scenario, plan, faults, wind)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


class _Refusal(Exception):
    """Bad input found while setting the flight up: the one line to print (exit code 2)."""


@dataclass
class _Flight:
    """What one ``gcs fly`` run builds before anything flies."""

    files: Any
    clock: Any
    signing: Any
    fleet: Any
    urls: dict[str, str]
    replanners: dict[str, Any]
    log: Any = None
    recorder: Any = None


def _fly_inner(args: argparse.Namespace, scenario: Scenario, plan: Any, faults: list[_Fault], wind: tuple[float, float, float] | None) -> int:
    """Set the flight up (files, clock, vehicles, replanners), fly it, judge it: the exit code."""
    from mavlink_bridge.clock import MonotonicClock

    files = _flight_files(args)
    try:  # refuse an unwritable destination before anything is built or flies
        check_writable(files.log)
    except OSError as exc:
        print(f"gcs fly: cannot write the flight log {files.log}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    clock = MonotonicClock(args.speed if args.sim else 1.0)
    try:
        signing = _signing(args)
        fleet, urls = _vehicles(args, scenario, clock, signing)
    except _Refusal as exc:
        print(f"gcs fly: {exc}", file=sys.stderr)
        return 2
    try:
        replanners = _replanners(args, scenario, plan)
    except KeyboardInterrupt:
        print("gcs fly: interrupted before the flight started; nothing was armed", file=sys.stderr)
        return 130
    flight = _Flight(files, clock, signing, fleet, urls, replanners)
    return _fly_and_judge(args, scenario, plan, faults, wind, flight)


def _signing(args: argparse.Namespace) -> Any:
    """The ``--signing-key`` configuration (None without one); _Refusal for a bad key file."""
    from mavlink_bridge.signing import SigningConfig, SigningKeyError

    if not args.signing_key:
        return None
    try:
        return SigningConfig.from_key_file(args.signing_key)
    except (SigningKeyError, OSError) as exc:
        raise _Refusal(f"--signing-key: {exc}") from None


def _vehicles(args: argparse.Namespace, scenario: Scenario, clock: Any, signing: Any) -> tuple[Any, dict[str, str]]:
    """(the simulated fleet or None, vehicle name -> link URL); _Refusal naming what is missing or wrong."""
    if args.sim:
        from gcs.sim_vehicles import sim_vehicle_specs
        from mavlink_bridge.ports import free_udp_base
        from mavlink_bridge.sim.fleet import DEFAULT_BASE_PORT, SimFleet

        base = free_udp_base(len(scenario.vehicles), preferred=DEFAULT_BASE_PORT)
        autopilot = Autopilot(args.autopilot) if args.autopilot else None
        # With --signing-key the simulated vehicles sign too and drop unsigned frames, as a
        # vehicle configured with the same key does (it used to fail pre-flight: no heartbeat).
        from mavlink_bridge.sim.vehicle import AirframeModel

        try:
            specs = sim_vehicle_specs(scenario, autopilot, AirframeModel(args.airframe))
        except ValueError as exc:
            raise _Refusal(f"--airframe {args.airframe}: {exc}") from None
        fleet = SimFleet(specs, clock, base_port=base, gcs_port=None, seed=args.seed, signing=signing)
        return fleet, {v.name: f"udpin:127.0.0.1:{base + i}" for i, v in enumerate(scenario.vehicles)}
    try:
        return None, vehicle_urls(args, scenario, scenario.vehicle_names)
    except ValueError as exc:  # a ManifestError too
        raise _Refusal(str(exc)) from None


def _replanners(args: argparse.Namespace, scenario: Scenario, plan: Any) -> dict[str, Any]:
    """One replanner per vehicle, built before anything flies (their build time never lands mid-flight).

    None with ``--no-replan``; a replanner that cannot be built disables replanning (said so), it does
    not stop the flight. KeyboardInterrupt when Ctrl-C came while building.
    """
    replanners: dict[str, Any] = {}
    if args.no_replan:
        return replanners
    t0 = time.perf_counter()
    try:
        from planning.replanner import Replanner

        for name in scenario.vehicle_names:
            replanners[name] = Replanner(scenario, plan, name)
            if _INTERRUPT.pending:
                raise KeyboardInterrupt
        print(f"gcs fly: replanners built in {time.perf_counter() - t0:.2f} s", file=sys.stderr)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # no replanner is a degraded mode, not a reason to crash
        print(f"gcs fly: warning: replanning disabled ({type(exc).__name__}: {exc})", file=sys.stderr)
        return {}
    return replanners


def _fly_and_judge(args: argparse.Namespace, scenario: Scenario, plan: Any, faults: list[_Fault],
                   wind: tuple[float, float, float] | None, flight: _Flight) -> int:
    """Open the flight log and recording, fly, then the verdict and the exit code."""
    from gcs.executor import FlightEnd
    from gcs.flight_log import FlightLog
    from gcs.recording import FlightRecorder

    header = {
        "scenario": str(Path(args.scenario).resolve()),
        "plan": str(Path(args.plan).resolve()),
        "vehicles": list(scenario.vehicle_names),
        "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "sim": bool(args.sim),
        "speed": args.speed if args.sim else 1.0,
        "faults": [f.__dict__ for f in faults],
    }
    flight.log = FlightLog(flight.files.log, header)
    flight.recorder = None if args.no_record else FlightRecorder(flight.files.recording, scenario)
    if flight.recorder is not None:
        flight.recorder.log_plan(plan.trajectories())
    try:
        outcome, executor, code = _fly_fleet(args, scenario, plan, faults, wind, flight)
    except BaseException:
        if flight.recorder is not None:
            flight.recorder.close()
        raise
    # Ctrl-C before the mission started: there is nothing to judge, so no verdict
    # (it used to write a VIOLATED -inf verdict from zero samples).
    grounded = (
        outcome is not None and outcome.end is FlightEnd.INTERRUPTED
        and executor is not None and not math.isfinite(executor.mission_time())
    )
    if (outcome is None or outcome.end is FlightEnd.PREFLIGHT_FAILED or grounded) and flight.recorder is not None:
        flight.recorder.close()
    if code is not None:
        return code
    if outcome is None:
        return 130
    if grounded:
        print(f"gcs fly: interrupted before the mission started; no verdict; flight log {flight.files.log}",
              file=sys.stderr)
        return 130
    if outcome.end is FlightEnd.PREFLIGHT_FAILED:
        print(f"gcs fly: refusing to fly: {outcome.message}", file=sys.stderr)
        return 1
    return _judge(scenario, plan, flight, outcome)


def _fly_fleet(args: argparse.Namespace, scenario: Scenario, plan: Any, faults: list[_Fault],
               wind: tuple[float, float, float] | None, flight: _Flight) -> tuple[Any, Any, int | None]:
    """Start the simulator (with --sim), open the links, fly: (outcome or None, executor or None, an early
    exit code or None). The log is closed, the links and the simulator stopped, whatever happens."""
    import numpy as np

    from gcs.console import ConsoleView
    from gcs.executor import FlyOptions, MissionExecutor
    from gcs.flight_log import MissionClock
    from mavlink_bridge.frames import enu_to_ned
    from mavlink_bridge.link import VehicleLink

    clock, fleet, log = flight.clock, flight.fleet, flight.log
    links: dict[str, VehicleLink] = {}
    outcome = None
    executor = None
    try:
        if fleet is not None:
            _start_simulator(fleet, faults, wind)
        if not _open_links(args, scenario, flight, links):
            return None, None, 1

        def on_mission_start(t0_clock: float) -> None:
            # Mission time 0 on the machine's clocks: other logs (SIH ground truth, the autopilot's) line up with it.
            log.clock(MissionClock.locate(t0_clock, clock.now(), clock.speed))
            schedule_faults(t0_clock)

        def schedule_faults(t0_clock: float) -> None:
            if fleet is None:
                return
            now = clock.now()
            for f in faults:
                start_in = max(0.0, t0_clock + f.t_s - now)
                if f.kind == "gust":
                    fleet.gust(f.vehicle, enu_to_ned(np.asarray(f.vector)).tolist(), f.duration_s, start_in_s=start_in)
                elif f.kind == "impulse":
                    fleet.velocity_impulse(f.vehicle, enu_to_ned(np.asarray(f.vector)).tolist(), start_in_s=start_in)
                elif f.kind == "blackout":
                    fleet.blackout(f.vehicle, f.duration_s, start_in_s=start_in)

        with ConsoleView(sys.stderr, threshold_m=scenario.replan.threshold_m) as console:
            executor = MissionExecutor(
                scenario, plan, links, clock, log, recorder=flight.recorder, console=console,
                replanners=flight.replanners, options=FlyOptions(
                    rate_hz=args.rate, replan=not args.no_replan, takeoff_height_m=args.takeoff_height,
                    threshold_sigmas=args.threshold_sigmas, position_timeout_s=args.estimate_timeout,
                    replan_threshold_m=args.replan_threshold,
                ),
                on_mission_start=on_mission_start,
            )
            executor.interrupt_pending = lambda: _INTERRUPT.pending
            outcome = executor.run()
        print(f"gcs fly: flight ended: {outcome.message}", file=sys.stderr)
    except KeyboardInterrupt:  # outside the executor (before take-off): nothing is flying yet
        print("gcs fly: interrupted before the flight started", file=sys.stderr)
    finally:
        t_end = executor.mission_time() if executor is not None else 0.0
        log.close(t_end if math.isfinite(t_end) else 0.0, outcome.message if outcome is not None else "aborted before take-off")
        for link in links.values():
            link.close()
        if fleet is not None:
            fleet.stop()
    return outcome, executor, None


def _start_simulator(fleet: Any, faults: list[_Fault], wind: tuple[float, float, float] | None) -> None:
    """Start the simulated fleet with its steady faults (wind, packet loss, estimate errors: before pre-flight
    reads the accuracy); the timed ones start with the mission."""
    fleet.start(background=True)
    if wind is not None:
        fleet.set_wind_enu(None, wind)
    for f in faults:
        if f.kind == "loss":
            fleet.set_packet_loss(f.vehicle, f.vector[0], f.vector[1])
        elif f.kind == "estimate_error":
            fleet.estimate_error(f.vehicle, *f.vector)


def _open_links(args: argparse.Namespace, scenario: Scenario, flight: _Flight, links: dict[str, Any]) -> bool:
    """Open and start one link per vehicle into ``links``; False (said and logged) when one cannot be opened."""
    from mavlink_bridge.link import Dialect, LinkError, VehicleLink

    for v in scenario.vehicles:
        dialect = Dialect.ARDUPILOTMEGA if (args.autopilot or v.mavlink.autopilot.value) == "ardupilot" else Dialect.COMMON
        url = flight.urls[v.name]
        try:
            links[v.name] = VehicleLink(url, clock=flight.clock, target_system=v.mavlink.system_id, name=v.name,
                                        dialect=dialect, signing=flight.signing).start()
        except (OSError, LinkError, ValueError) as exc:
            print(f"gcs fly: {v.name}: cannot open {url}: {exc}", file=sys.stderr)
            flight.log.event(0.0, f"{v.name}: cannot open {url}: {exc}", "ERROR")
            return False
    return True


def _judge(scenario: Scenario, plan: Any, flight: _Flight, outcome: Any) -> int:
    """The post-flight verdict from the flight log, its files, and the exit code (docs/flying.md)."""
    from gcs.commands.report import print_summary
    from gcs.executor import FlightEnd
    from gcs.postflight import analyse_flight, record_robustness

    files, recorder = flight.files, flight.recorder
    try:
        result = analyse_flight(files, scenario, plan)
    except (ValueError, KeyError) as exc:
        print(f"gcs fly: no verdict: {exc}", file=sys.stderr)
        if recorder is not None:
            recorder.close()
        return 1
    if recorder is not None:
        try:
            record_robustness(recorder, scenario, result)
        finally:
            recorder.close()
    print_summary(result, sys.stderr)
    if recorder is not None:
        print(f"gcs fly: recording {files.recording} (open it with: gcs view {files.recording})", file=sys.stderr)
    print(f"gcs fly: flight log {files.log}", file=sys.stderr)
    unconfirmed = outcome.unconfirmed_landings()
    for rep in unconfirmed:
        print(f"gcs fly: {rep.describe()}", file=sys.stderr)
    if outcome.end is FlightEnd.INTERRUPTED:
        return 130
    if unconfirmed:
        return 1
    return 0 if (result.verdict.satisfied and outcome.end is FlightEnd.COMPLETED) else 1
