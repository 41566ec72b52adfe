"""How late the simulated PX4 follows a streamed plan, next to the lead's real PX4 SIH figures (issue 9).

Flies ``sitl_configs/scenarios/sitl_pair.yaml`` with uav1 alone (as the 1-vehicle
SITL runs) without replanning, on the simulator's SIH airframe (drag
``SIH_KDV / SIH_MASS`` = 1/s) and on its default airframe (0.15/s), in the rows the
lead measured on real SIH: stock gains or ``sitl_configs/px4_sih.params``'s
(``MPC_XY_VEL_P_ACC`` 3, ``MPC_XY_VEL_I_ACC`` 2), with and without a setpoint lead,
plus the SITL rig's 0.8 s lead and a lead that suits the simulator.

Per row, two measurements:

* ``streamed``: the plan streamed at 20 Hz straight into one simulated vehicle on a
  manual clock (``tests/lag_support.stream_plan``): deterministic, one run, the
  simulator's own physics and controller with no ground station and no load effect;
* ``flown``: ``--runs`` flights through the ground station's own code (``gcs fly --sim``'s
  path, ``tests/fly_support.fly``) at ``--speed`` times real time, the tracking taken
  from the flight log's positions (the estimate), as the lead did on SITL; medians over
  the runs.

Tracking: median and max distance of the flown positions from the plan at the same
mission time, and the best shift: the delay s in -1..2 s for which the plan at t - s
fits best (least RMS), i.e. how late the vehicle follows (``tests/lag_support.tracking``).

Run: ``nice -n 15 .venv/bin/python benchmarks/bench_sim_lag.py [--runs 3] [--speed 1] [--quick]``.
Writes ``benchmarks/results/sim_lag.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcs.sim_vehicles import sim_vehicle_specs  # noqa: E402
from mavlink_bridge.sim.vehicle import AirframeModel  # noqa: E402
from tests.fly_support import Mission, fly  # noqa: E402
from tests.lag_support import (  # noqa: E402
    Tracking,
    flown_tracking,
    px4_sih_gains,
    sitl_pair_one,
    stream_plan,
    tracking,
    with_lead,
)

REAL_SIH = {
    "stock, no lead": {"median_m": 0.82, "max_m": 2.28, "best_shift_s": "> 1.0"},
    "stock, lead 0.7 s": {"median_m": 0.51, "max_m": 1.27, "best_shift_s": 0.4},
    "px4_sih.params gains, no lead": {"median_m": 0.36, "max_m": 1.57, "best_shift_s": 0.8},
    "px4_sih.params gains, lead 0.6 s": {"median_m": 0.29, "max_m": 0.68, "best_shift_s": 0.3},
}
"""The lead's measurements on real PX4 SIH (1 vehicle, sitl_pair, ``gcs fly --no-replan``, tracking
by the estimate vs the plan; issue 9 brief, 19 Dec). The SITL rig now flies the gains with lead 0.8 s."""


@dataclasses.dataclass(frozen=True)
class Row:
    label: str
    airframe: AirframeModel
    tuned: bool
    lead_s: float


ROWS = (
    Row("stock, no lead", AirframeModel.SIH, False, 0.0),
    Row("stock, lead 0.7 s", AirframeModel.SIH, False, 0.7),
    Row("px4_sih.params gains, no lead", AirframeModel.SIH, True, 0.0),
    Row("px4_sih.params gains, lead 0.6 s", AirframeModel.SIH, True, 0.6),
    Row("px4_sih.params gains, lead 0.8 s (the SITL rig's)", AirframeModel.SIH, True, 0.8),
    Row("px4_sih.params gains, lead 0.2 s (the simulator's lag)", AirframeModel.SIH, True, 0.2),
    Row("default airframe, stock, no lead", AirframeModel.DEFAULT, False, 0.0),
)


def _doc(t: Tracking) -> dict[str, float]:
    return {"median_m": round(t.median_m, 3), "max_m": round(t.max_m, 3), "best_shift_s": round(t.best_shift_s, 2)}


def _streamed(m: Mission, row: Row) -> Tracking:
    ref = m.plan.vehicles["uav1"].trajectory
    spec = sim_vehicle_specs(m.scenario, airframe=row.airframe)[0]
    t, p = stream_plan(spec, ref, params=px4_sih_gains() if row.tuned else {}, lead_s=row.lead_s)
    return tracking(t, p, ref)


def _flown(m: Mission, row: Row, runs: int, speed: float, tmp: Path) -> dict[str, Any]:
    out = []
    for k in range(runs):
        d = tmp / f"{row.label.split(' (')[0].replace(' ', '_').replace(',', '')}_{row.airframe.value}_{k}"
        d.mkdir()
        flown = fly(d, with_lead(m, row.lead_s), replan=False, airframe=row.airframe,
                    sim_params=px4_sih_gains() if row.tuned else {}, speed=speed)
        out.append(flown_tracking(m, flown)["uav1"])
    return {
        "median_m": round(statistics.median(t.median_m for t in out), 3),
        "max_m": round(statistics.median(t.max_m for t in out), 3),
        "best_shift_s": round(statistics.median(t.best_shift_s for t in out), 2),
        "each": [_doc(t) for t in out],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="flights per row through the ground station (default 3)")
    ap.add_argument("--speed", type=float, default=1.0, help="clock speed of those flights (default 1: real time)")
    ap.add_argument("--quick", action="store_true", help="1 flight per row at 4x real time")
    args = ap.parse_args(argv)
    runs, speed = (1, 4.0) if args.quick else (args.runs, args.speed)
    load_before = os.getloadavg()
    results = []
    with tempfile.TemporaryDirectory(prefix="sim_lag_") as d:
        tmp = Path(d)
        m = sitl_pair_one(tmp)
        for row in ROWS:
            streamed = _streamed(m, row)
            flown = _flown(m, row, runs, speed, tmp)
            results.append({"row": row.label, "airframe": row.airframe.value, "lead_s": row.lead_s,
                            "gains": px4_sih_gains() if row.tuned else "stock", "streamed": _doc(streamed), "flown": flown,
                            "real_sih": REAL_SIH.get(row.label)})
            print(f"{row.label:55s} streamed {streamed.median_m:.2f} / {streamed.max_m:.2f} m, "
                  f"{streamed.best_shift_s:+.2f} s; flown {flown['median_m']:.2f} / {flown['max_m']:.2f} m, "
                  f"{flown['best_shift_s']:+.2f} s" + (f"; real SIH {REAL_SIH[row.label]}" if row.label in REAL_SIH
                                                        else ""), flush=True)
    doc = {
        "benchmark": "sim_lag",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load_before,
                    "load_after": os.getloadavg()},
        "scenario": "sitl_configs/scenarios/sitl_pair.yaml, uav1 alone, no replanning",
        "runs": runs,
        "speed": speed,
        "tracking": "median / max distance from the plan at the same mission time [m]; best_shift_s: the delay "
                    "s in -1..2 s for which the plan at t - s fits the flown positions best (least RMS)",
        "real_sih_source": "the lead's SITL measurements (issue 9 brief): tracking by the estimate vs the plan",
        "results": results,
    }
    out = ROOT / "benchmarks" / "results" / "sim_lag.json"
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
