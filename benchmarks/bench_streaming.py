"""Setpoint streaming benchmark: timing error of sent setpoints and CPU, from one process.

For 3, 20 and 50 vehicles at 20 Hz and 50 Hz, one :class:`SetpointStreamer`
thread streams SET_POSITION_TARGET_LOCAL_NED through real
:class:`VehicleLink` objects (``udpout`` to loopback, each with its service
thread and 1 Hz GCS heartbeat) to UDP sinks running in a separate process
(so the sinks do not compete for our GIL). Real clock.

Timing error = (time the write returned) - (the message's deadline), on the
monotonic clock, over every message sent. CPU = process_time / wall time of
this process while streaming (1.0 = one core). Each configuration runs
``--runs`` times for ``--duration`` seconds; the JSON keeps every run and
the medians, plus how idle the machine was and how much CPU the hypervisor
stole during each run (/proc/stat): on a saturated shared VM the tail is the
machine's, not the streamer's.

Each configuration runs with normal scheduling and, where permitted, with the
streamer thread at SCHED_FIFO priority 10 (``realtime_priority``), which is
how a ground station on a shared or busy computer would run it.

Run: ``.venv/bin/python benchmarks/bench_streaming.py [--runs 3] [--duration 3] [--quick]``.
Writes ``benchmarks/results/streaming.json``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import select
import socket
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavlink_bridge.clock import MonotonicClock  # noqa: E402
from mavlink_bridge.frames import VehicleFrame  # noqa: E402
from mavlink_bridge.link import VehicleLink  # noqa: E402
from mavlink_bridge.setpoints import SetpointLimits, SetpointStreamer, StreamTarget  # noqa: E402
from planning.scenario import Box  # noqa: E402
from planning.trajectory import Trajectory  # noqa: E402

TARGET_P99_MS = 5.0
WORKSPACE = Box("workspace", (-200.0, -200.0, 0.0), (200.0, 200.0, 50.0))


def _sink_process(n: int, conn: Any) -> None:
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        socks.append(s)
    conn.send([s.getsockname()[1] for s in socks])
    counts = [0] * n
    index = {s.fileno(): i for i, s in enumerate(socks)}
    while not conn.poll():
        ready, _, _ = select.select(socks, [], [], 0.05)
        for s in ready:
            while True:
                try:
                    data = s.recv(65535)
                except BlockingIOError:
                    break
                # count setpoints only (msg id 84 at bytes 7..9 of a MAVLink 2 frame)
                if len(data) > 10 and data[0] == 0xFD and data[7] == 84 and data[8] == 0 and data[9] == 0:
                    counts[index[s.fileno()]] += 1
    conn.recv()
    conn.send(counts)


def _machine_cpu() -> list[int] | None:
    """Aggregate /proc/stat CPU jiffies (user nice system idle iowait irq softirq steal), Linux only."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    return [int(x) for x in fields[1:9]]


def _machine_share(before: list[int] | None, after: list[int] | None) -> dict[str, float] | None:
    """Share of the machine's CPU time that was idle and stolen by the hypervisor during a run."""
    if before is None or after is None:
        return None
    d = [b - a for a, b in zip(before, after, strict=True)]
    total = sum(d) or 1
    return {"idle_pct": 100.0 * (d[3] + d[4]) / total, "steal_pct": 100.0 * d[7] / total}


def _trajectory(i: int, horizon_s: float) -> Trajectory:
    """A circle of radius 10 m at 1 m/s around a per-vehicle centre (smooth, within limits)."""
    t = np.arange(0.0, horizon_s + 0.05, 0.1)
    w = 0.1
    c = np.array([float(i % 10) * 15.0 - 70.0, float(i // 10) * 15.0 - 70.0, 10.0])
    p = c + np.stack([10 * np.cos(w * t), 10 * np.sin(w * t), np.zeros_like(t)], axis=1)
    v = np.stack([-10 * w * np.sin(w * t), 10 * w * np.cos(w * t), np.zeros_like(t)], axis=1)
    a = np.stack([-10 * w * w * np.cos(w * t), -10 * w * w * np.sin(w * t), np.zeros_like(t)], axis=1)
    return Trajectory(t, p, v, a, w * t + np.pi / 2)


def run_once(n_vehicles: int, rate_hz: float, duration_s: float, realtime: bool = False) -> dict[str, Any]:
    parent, child = mp.Pipe()
    proc = mp.get_context("spawn").Process(target=_sink_process, args=(n_vehicles, child), daemon=True)
    proc.start()
    ports = parent.recv()
    clock = MonotonicClock()
    links = [
        VehicleLink(f"udpout:127.0.0.1:{port}", clock=clock, target_system=i + 1, name=f"uav{i + 1}").start()
        for i, port in enumerate(ports)
    ]
    streamer = SetpointStreamer(
        clock, rate_hz=rate_hz, record_lateness=True, realtime_priority=10 if realtime else None
    )
    limits = SetpointLimits(WORKSPACE, (3.0, 3.0, 2.0), (2.0, 2.0, 2.0))
    for i, link in enumerate(links):
        streamer.add_vehicle(
            StreamTarget(f"uav{i + 1}", link, VehicleFrame((0.0, 0.0, 0.0)), limits, i + 1),
            _trajectory(i, duration_s + 5.0),
        )
    time.sleep(0.2)  # let the link threads settle
    machine0 = _machine_cpu()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    streamer.start(first_deadline_s=clock.now() + 0.05)
    time.sleep(duration_s + 0.05)
    streamer.stop()
    cpu1, wall1 = time.process_time(), time.perf_counter()
    machine = _machine_share(machine0, _machine_cpu())
    time.sleep(0.1)
    parent.send("stop")
    received = parent.recv()
    proc.join(5.0)
    for link in links:
        link.close()
    assert streamer.lateness_s is not None
    late_ms = np.asarray(streamer.lateness_s) * 1000.0
    stats = streamer.stats()
    sent = sum(s.sent for s in stats.values())
    return {
        "vehicles": n_vehicles,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "messages_sent": sent,
        "messages_expected": n_vehicles * (streamer.ticks + streamer.skipped_ticks),
        "scheduling": "SCHED_FIFO" if streamer.realtime_active else "normal",
        "messages_received_by_sinks": int(sum(received)),
        "ticks": streamer.ticks,
        "skipped_ticks": streamer.skipped_ticks,
        "refused": sum(s.refused for s in stats.values()),
        "lateness_p50_ms": float(np.percentile(late_ms, 50)),
        "lateness_p99_ms": float(np.percentile(late_ms, 99)),
        "lateness_max_ms": float(late_ms.max()),
        "lateness_min_ms": float(late_ms.min()),
        "cpu_ratio": (cpu1 - cpu0) / (wall1 - wall0),
        "machine_during_run": machine,
    }


def _fmt_share(per_run: list[dict[str, Any]]) -> str:
    shares = [r["machine_during_run"] for r in per_run if r["machine_during_run"]]
    if not shares:
        return "n/a"
    idle = statistics.median(s["idle_pct"] for s in shares)
    steal = statistics.median(s["steal_pct"] for s in shares)
    return f"{idle:.0f}/{steal:.0f} %"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--quick", action="store_true", help="1 run of 1.5 s per configuration")
    ap.add_argument("--vehicles", type=int, nargs="+", default=[3, 20, 50])
    ap.add_argument("--rates", type=float, nargs="+", default=[20.0, 50.0])
    ap.add_argument(
        "--scheduling",
        nargs="+",
        choices=["normal", "fifo"],
        default=["normal", "fifo"],
        help="streamer thread scheduling; fifo = SCHED_FIFO priority 10 (needs permission)",
    )
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "streaming.json")
    args = ap.parse_args(argv)
    runs, duration = (1, 1.5) if args.quick else (args.runs, args.duration)
    configs = [(sched, n, r) for sched in args.scheduling for r in args.rates for n in args.vehicles]
    results = []
    for sched, n, rate in configs:
        per_run = [run_once(n, rate, duration, realtime=sched == "fifo") for _ in range(runs)]
        med = {
            k: statistics.median(r[k] for r in per_run)
            for k in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "cpu_ratio")
        }
        got = per_run[-1]["scheduling"]
        results.append({"scheduling": got, "vehicles": n, "rate_hz": rate, "median": med, "runs": per_run})
        print(
            f"[{got}] {n:3d} vehicles x {rate:4.0f} Hz: p50 {med['lateness_p50_ms']:.3f} ms, "
            f"p99 {med['lateness_p99_ms']:.3f} ms, max {med['lateness_max_ms']:.2f} ms, "
            f"CPU {med['cpu_ratio'] * 100:.1f} % of a core "
            f"(sent {per_run[-1]['messages_sent']}/{per_run[-1]['messages_expected']}, "
            f"received {per_run[-1]['messages_received_by_sinks']}; machine idle/steal "
            f"{_fmt_share(per_run)})",
            flush=True,
        )
    def target_met(scheduling: str) -> bool | None:
        row = next(
            (r for r in results if r["vehicles"] == 50 and r["rate_hz"] == 50.0 and r["scheduling"] == scheduling),
            None,
        )
        return None if row is None else bool(row["median"]["lateness_p99_ms"] < TARGET_P99_MS)

    met_normal, met_fifo = target_met("normal"), target_met("SCHED_FIFO")
    doc: dict[str, Any] = {
        "benchmark": "setpoint streaming",
        "how": __doc__,
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": mp.cpu_count()},
        "runs_per_config": runs,
        "duration_s": duration,
        "target_p99_ms_at_50x50": TARGET_P99_MS,
        "target_met_normal_scheduling": met_normal,
        "target_met_sched_fifo": met_fifo,
        "load_average_1_5_15min_at_end": list(os.getloadavg()),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    words = {None: "not measured", True: "met", False: "NOT met"}
    print(
        f"wrote {args.out}; 50 x 50 Hz p99 < {TARGET_P99_MS} ms: normal {words[met_normal]}, "
        f"SCHED_FIFO {words[met_fifo]}; load {os.getloadavg()}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
