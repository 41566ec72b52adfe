"""Replanning in flight: compute time, and latency to the first new setpoint on the wire.

Flies ``two_drones`` on the in-process simulator in real time (MonotonicClock
speed 1, so mission seconds are wall seconds) ``--runs`` times, each with a
gust on uav1 just after its first task (direction and strength vary per
run), and collects every replan the executor made:

- compute: wall time of :meth:`planning.replanner.Replanner.replan` (the
  executor's ``perf_counter`` around the call);
- latency: from the moment the telemetry sample that crossed eta was
  *received* (the link's receive timestamp, on the shared clock) to the moment
  the first setpoint sampled from the new window was written to the vehicle's
  socket (noted by the streamer's sink). It includes the replan's lead: the
  window starts a little after the crossing sample (1.5 x the replanner's
  recent compute time, on a streamer tick), so this is the latency the
  vehicle sees, not just the solve.

Targets (issue 4): compute < 100 ms median, latency < 200 ms.

Run: ``.venv/bin/python benchmarks/bench_fly_replan.py [--runs 6] [--quick]``.
Writes ``benchmarks/results/fly_replan.json``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.fly_support import fly, mission  # noqa: E402

TARGET_COMPUTE_MEDIAN_MS = 100.0
TARGET_LATENCY_MS = 200.0
#: Gusts [m/s^2; ENU] and durations [s], one per run (cycled).
GUSTS: list[tuple[tuple[float, float, float], float]] = [
    # Strong enough to push the simulated airframe (which can fly the relaxed
    # replan limits) beyond eta, away from the pillar.
    ((-4.0, -4.0, 0.0), 0.8),
    ((-5.0, -3.0, 0.0), 0.8),
    ((-3.0, -5.0, 0.0), 0.8),
    ((-4.0, -4.0, 2.0), 0.8),
    ((-5.5, -1.5, 0.0), 0.8),
    ((-1.5, -5.5, 0.0), 0.8),
]


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--speed", type=float, default=1.0, help="clock speed (1 = real time, the honest figure)")
    ap.add_argument("--quick", action="store_true", help="2 runs")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fly_replan.json"))
    args = ap.parse_args(argv)
    runs = 2 if args.quick else args.runs
    tmp = Path(tempfile.mkdtemp(prefix="bench_fly_replan_"))
    m = mission("two_drones", tmp)
    first = min(m.plan.vehicles["uav1"].tasks, key=lambda w: w.start_s)
    per_run: list[dict[str, Any]] = []
    compute_ms: list[float] = []
    latency_ms: list[float] = []
    failed = 0
    for k in range(runs):
        acc, dur = GUSTS[k % len(GUSTS)]
        d = tmp / f"run{k}"
        d.mkdir()
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        f = fly(d, m, gusts=[("uav1", first.end_s + 0.2, acc, dur)], speed=args.speed)
        replans: list[dict[str, Any]] = [
            {"vehicle": r.vehicle, "t_event": r.t_event_s, "status": r.status, "compute_ms": 1000 * r.compute_s,
             "latency_ms": None if r.latency_s is None else 1000 * r.latency_s / args.speed}
            for r in f.data.replans
        ]
        for r in replans:
            if r["status"] != "ok":
                failed += 1
                continue
            compute_ms.append(r["compute_ms"])
            if r["latency_ms"] is not None:
                latency_ms.append(r["latency_ms"])
        per_run.append({
            "gust_enu_mps2": acc, "gust_s": dur, "end": f.outcome.end.value, "satisfied": f.post.verdict.satisfied,
            "robustness_m": f.post.verdict.exact, "replans": replans, "wall_s": time.perf_counter() - t0,
            "load_avg_1min": load0,
        })
        print(f"run {k}: {f.outcome.end.value}, satisfied={f.post.verdict.satisfied}, replans="
              + ", ".join(f"{r['status']} {r['compute_ms']:.0f}/{r['latency_ms'] or float('nan'):.0f} ms" for r in replans),
              flush=True)
    summary: dict[str, Any] = {
        "replans_ok": len(compute_ms),
        "replans_failed": failed,
        "compute_ms": {"median": _pct(compute_ms, 50), "p90": _pct(compute_ms, 90), "max": max(compute_ms, default=None)},
        "latency_ms": {"median": _pct(latency_ms, 50), "p90": _pct(latency_ms, 90), "max": max(latency_ms, default=None)},
        "targets": {"compute_median_ms": TARGET_COMPUTE_MEDIAN_MS, "latency_ms": TARGET_LATENCY_MS},
    }
    med_c, p90_l = summary["compute_ms"]["median"], summary["latency_ms"]["p90"]
    summary["compute_target_met"] = med_c is not None and med_c < TARGET_COMPUTE_MEDIAN_MS
    summary["latency_target_met_p90"] = p90_l is not None and p90_l < TARGET_LATENCY_MS
    doc = {
        "benchmark": "fly_replan",
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "scenario": "two_drones", "clock_speed": args.speed, "runs": runs,
        "summary": summary, "per_run": per_run,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
