"""Fault campaign: N seeded flights with random faults, judged from the simulator's ground truth.

Each flight is ``two_drones`` on the in-process simulator (a fast clock),
flown by the real executor exactly as ``gcs fly --sim`` flies it, with a
random mix drawn from its seed: a gust, a velocity impulse, a short
blackout, packet loss both ways and a steady wind. Two classes:

- ``within``: gusts up to 60 % of the airframe's acceleration authority
  (the relaxed replan acceleration the simulated airframe can produce),
  impulses up to 1 m/s, blackouts shorter than the link timeout, loss up
  to 15 %, wind up to 1 m/s. Target: 0 safety losses, 0 self-caused aborts.
- ``beyond``: gusts of 1.2-1.9 x the authority (the issue's 4.8-7.4 m/s^2).
  Target: no separation loss; every vehicle held or landed safely.

Judged from the simulator's *ground truth* (true positions every 10 ms,
armed state and height at the end), not from the flight log:

- ``safety_lost``: true separation below ``safety.min_separation`` or a true
  position inside an obstacle (or outside the workspace) while airborne;
- ``not_landed``: armed or off the ground at the end;
- ``self_aborts``: the ground station ended the flight early (check failed,
  take-off failed, internal error, link lost) when nothing outside it
  explains it: a link loss is explained only when the lost vehicle was
  silent for the link timeout *by its own clock* (the time_boot_ms of the
  positions received on either side of the gap), by the blackout when that
  alone was long enough, else by the simulator falling behind its clock (it
  runs in the flight's process and, on a loaded machine, sometimes does not
  run for a few hundred ms: ``sim_lag_s``, counted apart); a stall of the
  ground station's own reading opens a gap in reception only, and counts
  against it. A blackout of at least 0.8 s explains a vehicle leaving
  OFFBOARD for its own failsafe;
- ``unconfirmed``: the ground station could not confirm a landing that the
  truth shows happened (its bookkeeping, not the vehicle);
- ``crashes``: an exception escaped; ``hangs``: a flight over its wall-time bound.

Run: ``.venv/bin/python benchmarks/bench_campaign.py [--flights 100] [--beyond 20] [--speed 2]``
(``make campaign``); one flight: ``--seed 1045 --flights 1 --beyond 0``. ``--quick``: 6 + 2 flights. Prints one line per flight
(how far it got) and stops starting flights after ``--budget-s`` wall seconds.
Writes ``benchmarks/results/campaign.json``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.executor import FlightEnd, FlyOptions  # noqa: E402
from planning.fleet_check import box_clearance  # noqa: E402
from tests.fly_support import Flown, Mission, fly, mission  # noqa: E402

#: Wall-time bound of one flight [s] (a flight over it is a hang).
FLIGHT_BOUND_S = 180.0
#: A blackout at least this long [s] may trip the simulated PX4's offboard-loss failsafe
#: (COM_OF_LOSS_T 1 s, less the setpoints packet loss takes before and after it).
OFFBOARD_LOSS_S = 0.8


@dataclass(frozen=True)
class Faults:
    """The faults of one flight (ENU, mission seconds)."""

    gust: tuple[str, float, tuple[float, float, float], float]
    impulse: tuple[str, float, tuple[float, float, float]] | None
    blackout: tuple[str, float, float] | None
    loss: dict[str, tuple[float, float]]
    wind: tuple[float, float, float]


def draw(rng: np.random.Generator, m: Mission, beyond: bool) -> Faults:
    """Random faults for one flight from ``rng``."""
    sc = m.scenario
    names = list(sc.vehicle_names)
    horizon = sc.timing.horizon_s

    def horizontal(mag: float) -> tuple[float, float, float]:
        a = rng.uniform(0, 2 * math.pi)
        return (float(mag * math.cos(a)), float(mag * math.sin(a)), 0.0)

    veh = str(rng.choice(names))
    authority = float(min(sc.vehicle(veh).replan_max_acceleration_mps2))
    scale = rng.uniform(1.2, 1.9) if beyond else rng.uniform(0.1, 0.6)
    gust = (veh, float(rng.uniform(0.5, horizon - 1.5)), horizontal(scale * authority), float(rng.uniform(0.3, 1.0)))
    impulse = None
    if rng.random() < 0.5:
        impulse = (str(rng.choice(names)), float(rng.uniform(0.5, horizon - 1.5)), horizontal(rng.uniform(0.2, 1.0)))
    blackout = None
    if rng.random() < 0.5:
        blackout = (str(rng.choice(names)), float(rng.uniform(0.5, horizon - 1.0)), float(rng.uniform(0.2, 1.0)))
    loss = {n: (float(rng.uniform(0, 0.15)), float(rng.uniform(0, 0.15))) for n in names}
    wind = horizontal(rng.uniform(0.0, 1.0))
    return Faults(gust, impulse, blackout, loss, wind)


@dataclass
class Judged:
    """One flight as the ground truth judges it."""

    seed: int
    cls: str
    end: str
    wall_s: float
    min_separation_m: float
    min_obstacle_clearance_m: float
    min_workspace_margin_m: float
    safety_lost: bool
    not_landed: bool
    self_abort: bool
    unconfirmed: bool
    held: bool
    replans_ok: int
    replans_failed: int
    satisfied: bool
    faults: dict[str, Any] = field(default_factory=dict)
    error: str = ""
    #: How the flight ended in the ground station's words, and its first telemetry alarms.
    message: str = ""
    alarms: list[str] = field(default_factory=list)
    #: Longest silence of a vehicle by its own clock (time_boot_ms of consecutive positions the
    #: ground station received, from mission start) [s], and the longest gap in reception [s].
    vehicle_silence_s: float = math.nan
    reception_gap_s: float = math.nan
    #: Longest silence of a vehicle beyond its blackout [s]: the simulator behind its clock.
    sim_lag_s: float = math.nan
    #: Why an abort happened: "fault", "simulator lag", "ground station" ('' for a completed flight).
    cause: str = ""


def link_loss_cause(own_silence_s: float, blackout_s: float, timeout_s: float) -> str:
    """Who caused a "link lost": ``fault`` (the blackout alone outlasted the link timeout), ``simulator
    lag`` (the vehicle was silent that long by its own clock, the blackout was shorter) or ``ground
    station`` (the vehicle kept sending; we did not read). Times in seconds; 0.1 s of slack."""
    if not own_silence_s >= timeout_s - 0.1:
        return "ground station"
    return "fault" if blackout_s >= timeout_s - 0.1 else "simulator lag"


def silences(heard: np.ndarray, t0_clock: float | None) -> tuple[float, float]:
    """(longest silence by the vehicle's own clock [s], longest gap in reception [s]) from mission start.

    ``heard``: rows (clock time received [s], the vehicle's time_boot_ms [s]) in arrival order. A
    stall of the ground station (nothing read, the samples queue and arrive in a burst) opens a gap
    in reception only; a vehicle that sent nothing (a blackout, or the simulator behind its clock)
    opens the same gap in its own timestamps.
    """
    if t0_clock is None or len(heard) < 2:
        return math.nan, math.nan
    k = max(0, int(np.searchsorted(heard[:, 0], t0_clock)) - 1)
    rows = heard[k:]
    if len(rows) < 2:
        return math.nan, math.nan
    return float(np.max(np.diff(rows[:, 1]))), float(np.max(np.diff(rows[:, 0])))


def judge(f: Flown, m: Mission, faults: Faults, seed: int, cls: str, wall: float) -> Judged:
    sc = m.scenario
    names = list(f.truth)
    a, b = (f.truth[n] for n in names[:2])
    n = min(len(a), len(b))
    airborne = (a[:n, 3] > 0.15) | (b[:n, 3] > 0.15)
    sep = float(np.min(np.linalg.norm(a[:n, 1:] - b[:n, 1:], axis=1)[airborne])) if np.any(airborne) else math.inf
    clear, ws_margin = math.inf, math.inf
    lo, hi = np.asarray(sc.workspace.lo), np.asarray(sc.workspace.hi)
    for rows in f.truth.values():
        air = rows[rows[:, 3] > 0.15, 1:]
        if not len(air):
            continue
        ws_margin = min(ws_margin, float(np.min(np.minimum(air - lo, hi - air))))
        for box in sc.obstacles:
            clear = min(clear, float(min(box_clearance(p, box) for p in air[:: 2])))
    safety_lost = sep < sc.safety.min_separation_m or clear < 0.0 or ws_margin < 0.0
    truly_landed = all(not f.armed_at_end[v] and f.final_z[v] < 0.1 for v in names)
    # A blackout explains a link loss when it outlasts the link timeout, and a vehicle leaving
    # OFFBOARD for its own failsafe when it outlasts most of PX4's COM_OF_LOSS_T (1 s in the simulator).
    blackout = faults.blackout[2] if faults.blackout is not None else 0.0
    msg = f.outcome.message
    timeout = FlyOptions().link_timeout_s
    quiet = {v: silences(f.heard.get(v, np.zeros((0, 2))), f.t0_clock) for v in names}
    lag = {v: q[0] - (blackout if faults.blackout is not None and faults.blackout[0] == v else 0.0)
           for v, q in quiet.items()}
    cause = ""
    if f.outcome.end is FlightEnd.LINK_LOST:
        # Explained only when the lost vehicle itself fell silent that long, by its own clock; then
        # by the blackout if that alone was long enough, else by the simulator falling behind.
        lost = next((v for v in names if f"link to {v} lost" in msg), "")
        own = quiet.get(lost, (math.nan, math.nan))[0]
        cause = link_loss_cause(own, blackout, timeout)
    elif f.outcome.end is FlightEnd.CHECK_FAILED:
        cause = "fault" if blackout >= OFFBOARD_LOSS_S and "left" in msg else "ground station"
    elif f.outcome.end in (FlightEnd.TAKEOFF_FAILED, FlightEnd.ERROR):
        cause = "ground station"
    self_abort = cause == "ground station"
    unconfirmed = bool(f.outcome.unconfirmed_landings()) and truly_landed
    held = any("holds at" in t for _, _, t in f.data.events)
    return Judged(
        seed, cls, f.outcome.end.value, wall, sep, clear, ws_margin, safety_lost, not truly_landed, self_abort,
        unconfirmed, held, sum(r.status == "ok" for r in f.data.replans),
        sum(r.status not in ("ok", "discarded") for r in f.data.replans), f.post.verdict.satisfied,
        asdict(faults), "", f.outcome.message,
        [t for _, _, t in f.data.events if "rejected" in t or "ALARM" in t or "refused" in t][:4],
        max((q[0] for q in quiet.values()), default=math.nan), max((q[1] for q in quiet.values()), default=math.nan),
        max(lag.values(), default=math.nan), cause,
    )


def one_flight(m: Mission, seed: int, beyond: bool, speed: float) -> Judged:
    cls = "beyond" if beyond else "within"
    rng = np.random.default_rng(seed)
    faults = draw(rng, m, beyond)
    box: dict[str, Any] = {}

    def run() -> None:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                box["flown"] = fly(
                    Path(tmp), m, gusts=[faults.gust], impulses=[faults.impulse] if faults.impulse else [],
                    blackouts=[faults.blackout] if faults.blackout else [], packet_loss=faults.loss,
                    wind_enu_mps=faults.wind, seed=seed, speed=speed, wait_disarmed_s=3.0,
                )
            except Exception:  # a crash is a finding, not the end of the campaign
                box["error"] = traceback.format_exc(limit=3)

    t0 = time.perf_counter()
    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(FLIGHT_BOUND_S)
    wall = time.perf_counter() - t0
    nan = math.nan
    if th.is_alive():
        return Judged(seed, cls, "hang", wall, nan, nan, nan, False, True, False, False, False, 0, 0, False,
                      asdict(faults), f"no result after {FLIGHT_BOUND_S:g} s")
    if "error" in box:
        return Judged(seed, cls, "crash", wall, nan, nan, nan, False, True, False, False, False, 0, 0, False,
                      asdict(faults), box["error"])
    return judge(box["flown"], m, faults, seed, cls, wall)


def summary(rows: list[Judged]) -> dict[str, Any]:
    return {
        "flights": len(rows),
        "safety_lost": sum(r.safety_lost for r in rows),
        "separation_lost": sum(r.min_separation_m < 1.0 for r in rows),
        "not_landed": sum(r.not_landed for r in rows),
        "self_aborts": sum(r.self_abort for r in rows),
        "aborts_caused_by_the_fault": sum(r.cause == "fault" for r in rows),
        "aborts_caused_by_simulator_lag": sum(r.cause == "simulator lag" for r in rows),
        "flights_with_simulator_lag_over_0.3_s": sum(r.sim_lag_s > 0.3 for r in rows),
        "max_simulator_lag_s": max((r.sim_lag_s for r in rows if math.isfinite(r.sim_lag_s)), default=None),
        "unconfirmed_but_landed": sum(r.unconfirmed for r in rows),
        "crashes": sum(r.end == "crash" for r in rows),
        "hangs": sum(r.end == "hang" for r in rows),
        "held": sum(r.held for r in rows),
        "satisfied": sum(r.satisfied for r in rows),
        "min_separation_m": min((r.min_separation_m for r in rows if math.isfinite(r.min_separation_m)), default=None),
        "min_obstacle_clearance_m": min((r.min_obstacle_clearance_m for r in rows
                                         if math.isfinite(r.min_obstacle_clearance_m)), default=None),
        "min_workspace_margin_m": min((r.min_workspace_margin_m for r in rows
                                       if math.isfinite(r.min_workspace_margin_m)), default=None),
        "replans_ok": sum(r.replans_ok for r in rows),
        "replans_failed": sum(r.replans_failed for r in rows),
        "median_wall_s": float(np.median([r.wall_s for r in rows])) if rows else None,
    }


def _clean(x: Any) -> Any:
    """JSON-ready: non-finite floats become null."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=100, help="flights with faults within the airframe's authority")
    ap.add_argument("--beyond", type=int, default=20, help="flights with gusts beyond it")
    ap.add_argument("--speed", type=float, default=2.0,
                    help="simulated clock speed (times real time); above 2 a loaded 2-core machine makes replans late")
    ap.add_argument("--seed", type=int, default=1000, help="first seed")
    ap.add_argument("--budget-s", type=float, default=3600.0, help="start no flight after this many wall seconds")
    ap.add_argument("--quick", action="store_true", help="6 + 2 flights")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "campaign.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.flights, args.beyond = 6, 2
    with tempfile.TemporaryDirectory() as tmp:
        m = mission("two_drones", Path(tmp))
    plan_t = time.perf_counter()
    load_start = list(os.getloadavg())
    rows: list[Judged] = []
    todo = [(args.seed + i, False) for i in range(args.flights)] + [(args.seed + 10_000 + i, True) for i in range(args.beyond)]
    stopped = ""
    for k, (seed, beyond) in enumerate(todo):
        if time.perf_counter() - plan_t > args.budget_s:
            stopped = f"time budget {args.budget_s:g} s spent after {k} of {len(todo)} flights"
            print(stopped, flush=True)
            break
        j = one_flight(m, seed, beyond, args.speed)
        rows.append(j)
        flags = [name for name, on in (("SAFETY LOST", j.safety_lost), ("NOT LANDED", j.not_landed),
                                       ("SELF-ABORT", j.self_abort), ("unconfirmed", j.unconfirmed),
                                       ("held", j.held)) if on]
        print(f"[{k + 1}/{len(todo)}] seed {seed} {j.cls}: {j.end}, sep {j.min_separation_m:.2f} m, "
              f"obstacle {j.min_obstacle_clearance_m:+.2f} m, workspace {j.min_workspace_margin_m:+.2f} m, "
              f"silence {j.vehicle_silence_s:.2f} s (lag {j.sim_lag_s:+.2f}), reception gap {j.reception_gap_s:.2f} s, "
              f"{j.wall_s:.1f} s {j.cause} {' '.join(flags)} {j.error.splitlines()[-1] if j.error else ''}", flush=True)
    doc = {
        "benchmark": "fault campaign (issue 10)",
        "load_average_start_end": [load_start, list(os.getloadavg())],
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "scenario": "two_drones",
        "speed": args.speed,
        "judged_from": "simulator ground truth every 10 ms (positions), armed state and height at the end",
        "stopped": stopped,
        "within": summary([r for r in rows if r.cls == "within"]),
        "beyond": summary([r for r in rows if r.cls == "beyond"]),
        "flights": [asdict(r) for r in rows],
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(_clean(doc), indent=1, allow_nan=False) + "\n")
    print(json.dumps({"within": doc["within"], "beyond": doc["beyond"]}, indent=1))
    w, b = doc["within"], doc["beyond"]
    ok = (w["safety_lost"] == 0 and w["self_aborts"] == 0 and w["crashes"] == 0 and w["hangs"] == 0
          and b["separation_lost"] == 0 and b["not_landed"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
