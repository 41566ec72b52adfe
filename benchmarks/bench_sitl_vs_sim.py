"""Real SITL next to our simulator: tracking error and replans of the same mission.

Flies ``sitl_configs/scenarios/sitl_pair.yaml`` (``--vehicles`` 1 or 2) ``--runs`` times
on real SITL (ArduCopter and/or PX4 SIH, started by the project's launch
scripts exactly as ``make sitl`` does) and the same number of times on the
in-process simulator in the same autopilot personality, all through the real
``gcs fly`` command in real time, with the same low replan threshold
(``--threshold-sigmas 0``; PX4 0.6 m, ArduCopter 0.1 m,
as in tests/sitl_support.py). Per flight it keeps, from the verdict: the status, the
median and max tracking error against the flown reference over both
vehicles, the number of accepted replans, each replan's compute and
latency, and on PX4 SITL the tracking error by SIH's ground truth. The
report is the median over the flights (and over replans for compute and
latency) per (firmware, where).

Run: ``.venv/bin/python benchmarks/bench_sitl_vs_sim.py [--runs 3] [--kind px4 --kind ardupilot]``.
Writes ``benchmarks/results/sitl_vs_sim.json``. Needs the SITL binaries (see
tests/sitl_support.py); a missing one is reported and skipped.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pytest  # noqa: E402  (the support module skips with pytest.skip)

from gcs.flight_log import read_flight_log  # noqa: E402
from gcs.plan_file import read_plan  # noqa: E402
from gcs.postflight import spliced_reference  # noqa: E402
from tests.sitl_support import (  # noqa: E402
    Rig,
    fly_rig,
    forced_replans,
    rig_scenario,
    run_gcs,
    sitl_rig,
    true_tracking_error,
    truth_track,
)


def _errors(log: Path, plan_path: Path) -> list[float]:
    """Every logged position's distance to the reference flown, over the mission [m]."""
    data = read_flight_log(log)
    ref = spliced_reference(read_plan(plan_path), data)
    out: list[float] = []
    horizon = max(float(vp.trajectory.t_end_s) for vp in read_plan(plan_path).vehicles.values())
    for name, tr in data.tracks.items():
        for t, p in zip(tr.t_s, tr.position_enu_m, strict=True):
            if 0.0 <= t <= horizon:
                out.append(float(np.linalg.norm(p - ref[name].sample(float(t)).position_enu_m)))
    return out


def _true_errors(rig: Rig, log: Path) -> list[float]:
    """PX4 SIH: every ground-truth position's distance to the reference flown, over the mission [m]
    (truth laid on mission time by the flight log's clock line)."""
    data = read_flight_log(log)
    ref = spliced_reference(read_plan(rig.plan_path), data)
    horizon = rig.scenario.timing.horizon_s
    out: list[float] = []
    for name in rig.truth:
        t, p, _ = truth_track(rig, name, data)
        inside = (t >= 0.0) & (t <= horizon)
        out.extend(float(e) for e in true_tracking_error(t[inside], p[inside], ref[name], horizon))
    return out


def _flight(verdict: dict[str, Any], log: Path, plan: Path, rig: Rig | None = None) -> dict[str, Any]:
    ok = [r for r in verdict.get("replans", []) if r["status"] == "ok"]
    err = _errors(log, plan)
    truth = _true_errors(rig, log) if rig is not None and rig.truth else []
    return {
        "status": verdict.get("status"),
        "exact_m": verdict.get("exact"),
        "median_error_m": float(np.median(err)) if err else None,
        "max_error_m": max(verdict.get("max_tracking_error_m", {}).values(), default=None),
        "true_median_error_m": float(np.median(truth)) if truth else None,
        "true_max_error_m": float(np.max(truth)) if truth else None,
        "replans": len(ok),
        "compute_ms": [r["compute_s"] * 1000 for r in ok],
        "latency_ms": [r["latency_s"] * 1000 for r in ok if r["latency_s"] is not None],
    }


def _summary(flights: list[dict[str, Any]]) -> dict[str, Any]:
    def med(key: str) -> float | None:
        vals = [f[key] for f in flights if f[key] is not None]
        return float(np.median(vals)) if vals else None

    compute = [c for f in flights for c in f["compute_ms"]]
    latency = [c for f in flights for c in f["latency_ms"]]
    return {
        "flights": len(flights),
        "satisfied": sum(f["status"] == "SATISFIED" for f in flights),
        "median_tracking_error_m": med("median_error_m"),
        "max_tracking_error_m_median": med("max_error_m"),
        "true_tracking_error_m_median": med("true_median_error_m"),
        "true_max_tracking_error_m_median": med("true_max_error_m"),
        "replans_per_flight_median": med("replans"),
        "replan_compute_ms_median": float(np.median(compute)) if compute else None,
        "replan_latency_ms_median": float(np.median(latency)) if latency else None,
        "per_flight": flights,
    }


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--kind", action="append", choices=["px4", "ardupilot"])
    ap.add_argument("--vehicles", type=int, choices=[1, 2], default=2)
    args = ap.parse_args()
    # SIGTERM unwinds like Ctrl-C, so the SITL instances are stopped on the way out.
    signal.signal(signal.SIGTERM, _interrupt)
    n = args.vehicles
    kinds = args.kind or ["ardupilot", "px4"]
    results: dict[str, Any] = {}
    for kind in kinds:
        tmp = Path(tempfile.mkdtemp(prefix=f"sitl_vs_sim_{kind}_"))
        # Our simulator, the same scenario and autopilot personality, real time.
        s_path, _ = rig_scenario(kind, [1, 2][:n], tmp)
        plan = tmp / f"{s_path.stem}.plan.json"
        assert run_gcs(["plan", str(s_path), "-o", str(plan)], tmp / "plan.out", 300).returncode == 0
        sim_flights = []
        for k in range(args.runs):
            res = run_gcs(["fly", str(s_path), str(plan), "--sim", "--no-record", "--record",
                           str(tmp / f"sim{k}.flight.rrd"), *forced_replans(kind, n)], tmp / f"sim{k}.out", 300)
            verdict = json.loads((tmp / f"sim{k}.flight.verdict.json").read_text())
            sim_flights.append(_flight(verdict, tmp / f"sim{k}.flight.jsonl", plan))
            print(f"{kind} sim flight {k}: exit {res.returncode}, {sim_flights[-1]['status']}", flush=True)
        sitl_flights = []
        try:
            (tmp / "sitl").mkdir(exist_ok=True)
            with sitl_rig(kind, n, tmp / "sitl") as rig:
                for k in range(args.runs):
                    code, verdict, log, _out = fly_rig(rig, f"sitl{k}", *forced_replans(kind, n))
                    sitl_flights.append(_flight(verdict, log, rig.plan_path, rig))
                    print(f"{kind} SITL flight {k}: exit {code}, {sitl_flights[-1]['status']}", flush=True)
        except pytest.skip.Exception as exc:
            print(f"{kind}: SITL skipped: {exc}", flush=True)
        results[kind] = {"sim": _summary(sim_flights), "sitl": _summary(sitl_flights) if sitl_flights else None}
    doc = {
        "benchmark": "sitl_vs_sim",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load": os.getloadavg()},
        "scenario": f"sitl_configs/scenarios/sitl_pair.yaml ({n} vehicle(s))",
        "runs": args.runs,
        "results": results,
    }
    out = ROOT / "benchmarks" / "results" / "sitl_vs_sim.json"
    out.write_text(json.dumps(doc, indent=2) + "\n")
    for kind, r in results.items():
        for where in ("sim", "sitl"):
            s = r[where]
            if s:
                print(f"{kind:9s} {where:4s}: {s['satisfied']}/{s['flights']} satisfied, tracking error median "
                      f"{s['median_tracking_error_m']:.2f} m (max {s['max_tracking_error_m_median']:.2f} m), "
                      f"replans {s['replans_per_flight_median']}, compute {s['replan_compute_ms_median']} ms, "
                      f"latency {s['replan_latency_ms_median']} ms"
                      + (f"; by SIH ground truth: median {s['true_tracking_error_m_median']:.2f} m, "
                         f"max {s['true_max_tracking_error_m_median']:.2f} m" if s['true_tracking_error_m_median'] else ""))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
