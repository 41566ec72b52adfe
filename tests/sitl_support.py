"""Real autopilot SITL for the ``sitl`` tests: find the binaries, claim free
instances, start them with the project's own launch scripts, record PX4 SIH's
ground truth, and stop every process on the way out.

Binaries: ``ARDUPILOT_SITL_BIN`` (``arducopter``) and ``PX4_SITL_BIN`` (``px4``
of a SIH build, next to its ``etc/``), defaulting to ``../shared/sitl/``
relative to the repository (or to the main checkout of a git worktree). A test
whose binary is missing is skipped with where to get one.

Instances: PX4 instance I uses fixed UDP ports 14540+I, 14580+I, 18570+I,
19410+I and 19450+I; ArduCopter instance N TCP 5760+10N (and 5762/5763+10N).
Other test runs may fly SITL at the same time on this machine, so an instance
counts as free only when every one of its ports can be bound *and* a lock
file for it (``$TMPDIR/stl-fleet-sitl/``) can be taken; the lock is held until
the instance is stopped.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pytest
import yaml

from gcs.cli import main
from gcs.flight_log import FlightData, read_flight_log
from gcs.scenario_file import load_scenario
from gcs.sitl_manifest import manifest_document, write_manifest
from mavlink_bridge.frames import geodetic_to_enu, ned_to_enu
from planning.scenario import Scenario
from planning.trajectory import Trajectory

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "sitl_configs"
_CANDIDATE_DIRS = (REPO.parent / "shared" / "sitl", REPO.parents[1] / "shared" / "sitl")
_WHERE = {
    "ardupilot": "ArduPilot publishes SITL builds (firmware.ardupilot.org), or build one: "
                 "./waf configure --board sitl && ./waf copter",
    "px4": "build PX4-Autopilot with `make px4_sitl_default` (SIH is part of it)",
}
GCS = [sys.executable, "-m", "gcs.cli"]


def sitl_binary(kind: str) -> Path:
    """The SITL binary of ``kind`` (``ardupilot`` or ``px4``), or skip saying where to get one."""
    env, rel = ("ARDUPILOT_SITL_BIN", "arducopter") if kind == "ardupilot" else ("PX4_SITL_BIN", "px4/bin/px4")
    given = os.environ.get(env)
    if given:
        if Path(given).is_file() and os.access(given, os.X_OK):
            return Path(given)
        pytest.skip(f"{env}={given} is not an executable file; {_WHERE[kind]}")
    for d in _CANDIDATE_DIRS:
        if (d / rel).is_file():
            return d / rel
    pytest.skip(f"no {kind} SITL binary: set {env} (looked in {', '.join(str(d) for d in _CANDIDATE_DIRS)}); "
                f"{_WHERE[kind]}")


def px4_ports(instance: int) -> list[tuple[str, int]]:
    """Every port a PX4 SIH instance and its ground station use (UDP)."""
    return [("udp", p + instance) for p in (14540, 14580, 18570, 19410, 19450)]


def ardupilot_ports(instance: int) -> list[tuple[str, int]]:
    """SERIAL0..2 of an ArduCopter SITL instance (TCP)."""
    return [("tcp", p + 10 * instance) for p in (5760, 5762, 5763)]


def _bindable(proto: str, port: int) -> bool:
    kind = socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


@contextlib.contextmanager
def claim_instances(kind: str, n: int, *, first: int = 1, last: int = 30) -> Iterator[list[int]]:
    """``n`` consecutive free instance numbers of ``kind``, locked until the block ends."""
    lock_dir = Path(tempfile.gettempdir()) / "stl-fleet-sitl"
    lock_dir.mkdir(exist_ok=True)
    ports = px4_ports if kind == "px4" else ardupilot_ports
    for start in range(first, last - n + 2):
        handles: list[IO[str]] = []
        ok = True
        for inst in range(start, start + n):
            fh = (lock_dir / f"{kind}-{inst}.lock").open("w")
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                ok = False
                break
            handles.append(fh)
            if not all(_bindable(p, port) for p, port in ports(inst)):
                ok = False
                break
        if ok:
            try:
                yield list(range(start, start + n))
            finally:
                for held in handles:
                    held.close()
            return
        for held in handles:
            held.close()
    pytest.skip(f"no {n} free {kind} SITL instances between {first} and {last}")


class Launched:
    """One launch script running N instances in its own process group."""

    def __init__(self, script: str, n: int, manifest: Path, work: Path, env: dict[str, str],
                 ready_line: str, timeout_s: float) -> None:
        self.out_path = work / f"{Path(script).stem}.out"
        self._out = self.out_path.open("w")
        self.proc = subprocess.Popen(
            ["bash", str(SCRIPTS / script), str(n), str(manifest)], cwd=work, env={**os.environ, **env, "WORK": str(work)},
            stdout=self._out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
        )
        deadline = time.monotonic() + timeout_s
        while True:
            text = self.out_path.read_text()
            if text.count(ready_line) >= n:
                return
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"{script} did not start {n} instance(s) (exit {self.proc.returncode}): {text.strip()}")
            time.sleep(0.2)

    def stop(self) -> None:
        """SIGTERM to the whole group (the script stops its instances), SIGKILL after 15 s."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # stragglers of the group
        self._out.close()


@dataclass
class TruthSample:
    """One HIL_STATE_QUATERNION: receive time [s, time.monotonic], WGS84 position, NED velocity [m/s]."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_mps: tuple[float, float, float]


@dataclass
class GroundTruth:
    """PX4 SIH's true state, received on UDP 19410+I in a thread of its own."""

    instance: int
    samples: list[TruthSample] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> GroundTruth:
        from pymavlink import mavutil

        self._conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{19410 + self.instance}", dialect="common")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self._conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.2)
            if msg is not None:
                self.samples.append(TruthSample(time.monotonic(), msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0,
                                                (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)))

    def between(self, t0: float, t1: float) -> list[TruthSample]:
        return [s for s in list(self.samples) if t0 <= s.t_s <= t1]

    def stop(self, keep: Path | None = None) -> None:
        """Stop receiving; with ``keep``, write every sample there as CSV (for a look after a failure)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._conn.close()
        if keep is not None:
            with keep.open("w") as fh:
                fh.write("monotonic_s,lat_deg,lon_deg,alt_m,vn_mps,ve_mps,vd_mps\n")
                for s in self.samples:
                    fh.write(f"{s.t_s:.6f},{s.lat_deg:.8f},{s.lon_deg:.8f},{s.alt_m:.3f},"
                             + ",".join(f"{v:.2f}" for v in s.vel_ned_mps) + "\n")


def truth_track(rig: Rig, name: str, data: FlightData) -> tuple[Any, Any, Any]:
    """(mission time [s], true position [m; scenario ENU], true velocity [m/s; ENU]) of ``name``
    over the whole truth record so far, on the mission clock of the flight ``data``.

    SIH's truth is stamped with ``time.monotonic()`` on arrival here; the flight log's ``clock``
    line says where mission time 0 lies on that clock (the same CLOCK_MONOTONIC in every process).
    """
    import numpy as np

    assert data.clock is not None, "the flight log has no clock line (mission time 0 on the system clock)"
    samples = list(rig.truth[name].samples)  # a snapshot: the receiver thread keeps appending
    assert len(samples) > 100, "no SIH ground truth received"
    origin = rig.scenario.origin
    assert origin is not None
    t = data.clock.mission_time_s(np.array([s.t_s for s in samples]))
    pt = np.array([geodetic_to_enu(s.lat_deg, s.lon_deg, s.alt_m, origin) for s in samples])
    vel = np.array([ned_to_enu(np.asarray(s.vel_ned_mps)) for s in samples])
    return t, pt, vel


def true_tracking_error(t_s: Any, pos_enu_m: Any, reference: Trajectory, horizon_s: float) -> Any:
    """Distance [m] of each true position from the reference flown at its mission time (clipped to the mission)."""
    import numpy as np

    ref = np.array([reference.sample(float(x)).position_enu_m for x in np.clip(t_s, 0.0, horizon_s)])
    return np.linalg.norm(np.asarray(pos_enu_m) - ref, axis=1)


def run_gcs(args: Sequence[str], log: Path, timeout_s: float) -> subprocess.CompletedProcess[str]:
    """``gcs ARGS`` to completion (bounded), output kept in ``log``."""
    with log.open("w") as fh:
        proc = subprocess.run([*GCS, *args], cwd=REPO, stdout=fh, stderr=subprocess.STDOUT, text=True,
                              timeout=timeout_s, check=False)
    return subprocess.CompletedProcess(proc.args, proc.returncode, log.read_text(), "")


def wait_for_line(path: Path, text: str, proc: subprocess.Popen[Any], timeout_s: float) -> bool:
    """Wait (0.1 s polls, bounded) until ``text`` appears in the file ``path``; False if ``proc`` ended first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


@dataclass
class Rig:
    """Running SITL instances and a scenario + plan for them."""

    kind: str
    work: Path
    scenario: Scenario
    scenario_path: Path
    plan_path: Path
    instances: list[int]
    connect: dict[str, str]
    launched: Any
    truth: dict[str, Any]

    @property
    def connect_args(self) -> list[str]:
        return [a for n, url in self.connect.items() for a in ("--connect", f"{n}={url}")]


#: PX4 SIH (with sitl_configs/px4_sih.params) follows a streamed plan about this late [s]: measured as
#: the time shift that minimises the tracking error of a no-replan flight (0.6 s lead left 0.3 s).
PX4_SIH_SETPOINT_LEAD_S = 0.8


def rig_scenario(kind: str, instances: list[int], work: Path) -> tuple[Path, Scenario]:
    doc = yaml.safe_load((SCRIPTS / "scenarios" / "sitl_pair.yaml").read_text())
    doc["vehicles"] = doc["vehicles"][: len(instances)]
    names = {v["name"] for v in doc["vehicles"]}
    doc["targets"] = [t for t in doc["targets"] if set(t["vehicles"]) <= names]
    for v, inst in zip(doc["vehicles"], instances, strict=True):
        v["mavlink"] = {"system_id": inst + 1 if kind == "px4" else 50 + inst, "autopilot": kind}
        if kind == "px4":
            v["mavlink"]["setpoint_lead"] = PX4_SIH_SETPOINT_LEAD_S
    path = work / f"sitl_{kind}_{len(instances)}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, load_scenario(path)


@contextlib.contextmanager
def sitl_rig(kind: str, n: int, tmp: Path) -> Iterator[Rig]:
    binary = sitl_binary(kind)
    with claim_instances(kind, n) as instances:
        s_path, sc = rig_scenario(kind, instances, tmp)
        plan_path = tmp / f"{s_path.stem}.plan.json"
        assert main(["plan", str(s_path), "-o", str(plan_path)]) == 0, "the SITL scenario must plan"
        manifest = write_manifest(manifest_document(sc), tmp / "fleet.yaml")
        truth: dict[str, Any] = {}
        if kind == "px4":
            env = {"PX4_SITL_BIN": str(binary), "PX4_FIRST_INSTANCE": str(instances[0])}
            connect = {v.name: f"udpin:0.0.0.0:{14540 + i}" for v, i in zip(sc.vehicles, instances, strict=True)}
            truth = {v.name: GroundTruth(i).start() for v, i in zip(sc.vehicles, instances, strict=True)}
            script, ready = "launch_px4_sih.sh", "started: MAV_SYS_ID"
        else:
            env = {"ARDUPILOT_SITL_BIN": str(binary), "ARDUPILOT_FIRST_INSTANCE": str(instances[0])}
            connect = {v.name: f"tcp:127.0.0.1:{5760 + 10 * i}" for v, i in zip(sc.vehicles, instances, strict=True)}
            script, ready = "launch_ardupilot.sh", "listening on tcp"
        launched = None
        try:
            launched = Launched(script, n, manifest, tmp, env, ready, timeout_s=60.0)
            yield Rig(kind, tmp, sc, s_path, plan_path, instances, connect, launched, truth)
        finally:
            if launched is not None:
                launched.stop()
            for name, t in truth.items():
                t.stop(keep=tmp / f"truth_{name}.csv")


#: A replan threshold [m] (with --threshold-sigmas 0) per firmware and fleet size that real
#: tracking errors cross a few times a flight, not all the time. PX4 SIH with px4_sih.params and the
#: rig's 0.8 s setpoint lead tracks at a median 0.3 m, max 0.6-0.7 m without replans: at 0.6 m one
#: vehicle replanned 3-4 times (12 once, on a machine at load 7); two vehicles at 0.7 m only once,
#: too close to none, so 0.6 m for both. (Before the lead, PX4 lagged ~1 s: median 0.55-0.8 m, and
#: replans at these thresholds chased the lag 11-34 times a flight.) ArduCopter SITL (noise-free GPS)
#: tracks within a median 0.05 m, max 0.12 m.
FORCING_THRESHOLD_M = {("px4", 1): 0.6, ("px4", 2): 0.6, ("ardupilot", 1): 0.1, ("ardupilot", 2): 0.1}


def forced_replans(kind: str, vehicles: int) -> list[str]:
    """``gcs fly`` options that force replans on ``vehicles`` real vehicles of ``kind``."""
    return ["--replan-threshold", str(FORCING_THRESHOLD_M[kind, vehicles]), "--threshold-sigmas", "0"]


#: A flight whose autopilots' own clocks fell further behind the ground station's than this [s]
#: (:meth:`FlightData.clock_lag_s`: a backlog read late does not count) did not run on its clock:
#: a SITL build starved of CPU runs its clock, and the vehicle, a few per cent slow (ArduCopter
#: measured 0.95-1.02 over 5 s at load 5; 0.62-0.68 s behind over a mission), and a vehicle 0.3 s
#: behind its setpoints is 0.45 m off at 1.5 m/s. PX4 SIH's clock falls 0.29-0.40 s behind over a
#: mission even on an idle machine (load 0.5, two CI-like runs), hence the limit above that.
SITL_KEPT_CLOCK_S = 0.5


def fly_rig(rig: Rig, name: str, *extra: str, timeout_s: float = 300.0) -> tuple[int, dict[str, Any], Path, str]:
    """``gcs fly`` on the rig to the end: (exit code, verdict document, flight log, output).

    Flown once more when the autopilots did not keep the ground station's clock
    (:data:`SITL_KEPT_CLOCK_S`, from the flight log's vehicle and reading times): that flight
    tested the machine's load, not the ground station. The second flight is returned whatever
    happened, so the caller's assertions still judge a flight they see."""
    for attempt in (1, 2):
        stem = name if attempt == 1 else f"{name}_again"
        record = rig.work / f"{stem}.flight.rrd"
        res = run_gcs(["fly", str(rig.scenario_path), str(rig.plan_path), *rig.connect_args, "--no-record",
                       "--record", str(record), *extra],
                      rig.work / f"{stem}.out", timeout_s)
        verdict_path = rig.work / f"{stem}.flight.verdict.json"
        verdict = json.loads(verdict_path.read_text()) if verdict_path.exists() else {}
        log = rig.work / f"{stem}.flight.jsonl"
        lag = _clock_lag_s(log, rig.scenario.timing.horizon_s)
        if attempt == 2 or lag <= SITL_KEPT_CLOCK_S:
            return res.returncode, verdict, log, res.stdout
        warnings.warn(f"{name}: the autopilots' own clocks fell {lag:.2f} s behind the ground station's "
                      f"(limit {SITL_KEPT_CLOCK_S:g} s; a starved SITL); flying it again", stacklevel=2)
    raise AssertionError("unreachable")


def _clock_lag_s(log: Path, horizon_s: float) -> float:
    """The worst :meth:`FlightData.clock_lag_s` over the vehicles in mission time [0, horizon] (0 without a log)."""
    if not log.exists():
        return 0.0
    data = read_flight_log(log)
    return max((data.clock_lag_s(v, 0.0, horizon_s) for v in data.timing), default=0.0)


