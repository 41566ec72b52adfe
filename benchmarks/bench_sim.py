"""Simulator benchmark: real-time factor of a 3-vehicle fleet on a ManualClock.

Three PX4 vehicles are armed and take off (AUTO.TAKEOFF, then hold) while
the fleet steps at its 100 Hz physics/network tick with every default
telemetry stream sent over loopback UDP (about 95 messages/s per vehicle).
Real-time factor = simulated seconds / wall seconds; each run steps
``--duration`` simulated seconds; the JSON keeps every run and the median
of ``--runs`` (default 5). CPU = process_time / wall time (1.0 = one core).

Run: ``.venv/bin/python benchmarks/bench_sim.py [--runs 5] [--duration 10] [--quick]``.
Writes ``benchmarks/results/sim.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavlink_bridge.clock import ManualClock  # noqa: E402
from mavlink_bridge.sim.fleet import SimFleet  # noqa: E402
from tests.sim_support import fleet_specs, free_udp_base  # noqa: E402

N_VEHICLES = 3


def one_run(duration_s: float) -> dict[str, float]:
    """Step a fresh fleet ``duration_s`` simulated seconds; returns the measurements."""
    fleet = SimFleet(fleet_specs(N_VEHICLES), ManualClock(), base_port=free_udp_base(N_VEHICLES), gcs_port=None)
    with fleet.start():
        fleet.step(fleet.ekf_startup_s + 0.1)  # wait for the simulated estimate, as a ground station does
        for n in fleet.nodes:
            n.autopilot.arm(True, False, fleet.clock.now())
            n.autopilot.takeoff(math.nan, fleet.clock.now())
        t0, c0 = time.perf_counter(), time.process_time()
        fleet.step(duration_s)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        sent = sum(fleet.counters(i)["messages_out"] for i in range(N_VEHICLES))
        airborne = all(fleet.position_ned_m(i)[2] < -2.0 for i in range(N_VEHICLES))
    return {
        "sim_s": duration_s, "wall_s": wall, "real_time_factor": duration_s / wall,
        "sim_s_per_cpu_s": duration_s / cpu if cpu > 0 else math.inf,
        "cpu_fraction": cpu / wall, "messages_sent": sent, "ticks": fleet.ticks, "airborne": airborne,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    parser.add_argument("--quick", action="store_true", help="3 runs of 3 s")
    args = parser.parse_args(argv)
    runs, duration = (3, 3.0) if args.quick else (args.runs, args.duration)
    results = [one_run(duration) for _ in range(runs)]
    rtf = statistics.median(r["real_time_factor"] for r in results)
    doc = {
        "benchmark": "sim",
        "description": f"real-time factor of a {N_VEHICLES}-vehicle PX4 fleet on ManualClock, 100 Hz tick, "
                       "default telemetry over loopback UDP",
        "vehicles": N_VEHICLES,
        "physics_dt_s": 0.01,
        "runs": results,
        "median_real_time_factor": rtf,
        "median_cpu_fraction": statistics.median(r["cpu_fraction"] for r in results),
        # Simulated seconds per CPU second: less sensitive than wall time to other jobs on the machine.
        "median_sim_s_per_cpu_s": statistics.median(r["sim_s_per_cpu_s"] for r in results),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    out = ROOT / "benchmarks" / "results" / "sim.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"sim: {N_VEHICLES} vehicles, median real-time factor {rtf:.1f} "
          f"({doc['median_sim_s_per_cpu_s']:.1f} sim s per CPU s) over {runs} runs of {duration} s -> {out}")
    return 0 if all(r["airborne"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
