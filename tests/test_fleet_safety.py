"""Regression tests of issue 10 on the in-process simulator, judged from its ground truth.

Each test names the defect it pins (see the issue): a vehicle left armed after
a blackout during landing, forged telemetry steering a vehicle, a single
forged HEARTBEAT aborting the mission, a lost arm ACK aborting a good flight,
two simultaneous replans planning into each other, NaN telemetry, and a
failing event report stopping the landing.
"""

from __future__ import annotations

import dataclasses
import subprocess
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs.console import FleetStatus
from gcs.executor import FlightEnd, FlyOptions
from gcs.postflight import spliced_reference
from mavlink_bridge.link import VehicleLink
from planning.fleet_check import box_clearance
from planning.replanner import ReplanResult, ReplanStatus
from planning.trajectory import Trajectory
from tests.fly_support import ROOT, SPEED, Flown, Mission, fly, mission

GCS = str(ROOT / ".venv" / "bin" / "gcs")


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("two_drones", tmp_path_factory.mktemp("two"))


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("single_drone", tmp_path_factory.mktemp("single"))


def _truth_safety(f: Flown, m: Mission) -> tuple[float, float]:
    """(min separation [m], min obstacle clearance [m]) over the airborne ground truth (z > 0.2 m)."""
    names = list(f.truth)
    sep = np.inf
    if len(names) == 2:
        a, b = f.truth[names[0]], f.truth[names[1]]
        n = min(len(a), len(b))
        sep = float(np.min(np.linalg.norm(a[:n, 1:] - b[:n, 1:], axis=1)))
    clear = np.inf
    for rows in f.truth.values():
        air = rows[rows[:, 3] > 0.2]
        for box in m.scenario.obstacles:
            if len(air):
                clear = min(clear, min(box_clearance(p, box) for p in air[:, 1:]))
    return sep, clear


def _forge(link: VehicleLink, build: Any) -> None:
    """Hand ``link`` a message as if its vehicle had sent it (what a lying sender on its address does)."""
    enc = mavlink2.MAVLink(None, srcSystem=link.target_system or 1, srcComponent=1)
    buf = build(enc).pack(enc)
    for msg in mavlink2.MAVLink(None).parse_buffer(buf) or []:
        link.mavlink_connection.dispatch(msg)


def _texts(f: Flown) -> list[str]:
    return [t for _, _, t in f.data.events]


# ---------------------------------------------------------------------------- 1. landing confirmed
def test_blackout_during_landing_is_retried_until_landed_and_disarmed(tmp_path: Path, two: Mission) -> None:
    # The case: uav2 silent from t=7.9 s for 6 s, i.e. across the LAND command.
    f = fly(tmp_path, two, blackouts=[("uav2", 7.9, 6.0)], options=FlyOptions(land_timeout_s=45.0))  # RTL first (GCS failsafe)
    assert f.armed_at_end == {"uav1": False, "uav2": False}, f.modes
    assert f.final_z["uav2"] < 0.1
    assert all(rep.confirmed for rep in f.outcome.landing.values()), [r.describe() for r in f.outcome.landing.values()]
    assert f.data.landings == {"uav1": True, "uav2": True}
    texts = _texts(f)
    assert any("uav2: landing command refused" in t for t in texts), texts  # it was tried in the blackout...
    assert "uav2: LAND accepted" in texts  # ...and again once the link was back


def test_a_landing_not_confirmed_exits_1_naming_the_vehicle_where_and_mode(two: Mission, tmp_path: Path) -> None:
    rrd = tmp_path / "x.flight.rrd"
    res = subprocess.run(
        [GCS, "fly", str(two.scenario_path), str(two.plan_path), "--sim", "--speed", "8", "--no-replan",
         "--blackout", "uav2:7.9:120", "--record", str(rrd)],
        capture_output=True, text=True, timeout=240,
    )
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    line = next(ln for ln in res.stderr.splitlines() if "uav2: NOT confirmed landed and disarmed" in ln)
    assert " at (" in line and "mode " in line and ("armed" in line)
    assert "every vehicle landed and disarmed" not in res.stderr
    assert "post-flight verdict: VIOLATED" in res.stderr  # never SATISFIED without a confirmed landing
    assert "NOT CONFIRMED landed and disarmed: uav2" in res.stderr


# ---------------------------------------------------------------------------- 2. forged telemetry
def _forger(vehicle: str, t_from: float, duration: float, sample: Any, rate_hz: float = 30.0):  # type: ignore[no-untyped-def]
    """At mission start, a thread that forges LOCAL_POSITION_NED on ``vehicle`` from mission time t_from."""
    threads: list[threading.Thread] = []
    started_at: list[float] = []  # mission time of the first forged sample (a loaded machine starts late)

    def start(links: dict[str, VehicleLink], t0: float) -> None:
        link = links[vehicle]
        clock = link.clock

        def run() -> None:
            clock.sleep_until(t0 + t_from)
            real = link.telemetry().local_position
            assert real is not None
            base = np.asarray(real.value.pos_ned_m)
            end = t0 + t_from + duration
            k = 0
            started_at.append(clock.now() - t0)
            while clock.now() < end:
                pos, vel = sample(base)
                ms = real.value.time_boot_ms + k
                _forge(link, lambda enc, ms=ms, pos=pos, vel=vel: enc.local_position_ned_encode(ms, *pos, *vel))
                k += 1
                clock.sleep_until(clock.now() + 1.0 / rate_hz)

        th = threading.Thread(target=run, daemon=True)
        th.start()
        threads.append(th)

    start.started_at = started_at  # type: ignore[attr-defined]
    return start


def test_a_forged_position_stream_does_not_steer_the_vehicle(tmp_path: Path, two: Mission) -> None:
    # 2 s of LOCAL_POSITION_NED claiming uav1 is 3 m further north-east, interleaved with the real stream.
    far = _forger("uav1", 2.0, 2.0, lambda base: (base + np.array([3.0, 3.0, 0.0]), np.zeros(3)))
    f = fly(tmp_path, two, at_mission_start=far)
    texts = _texts(f)
    assert any("uav1: ALARM telemetry inconsistent" in t and "the autopilot holds it" in t for t in texts), texts
    assert "AUTO.LOITER" in f.modes["uav1"]  # held by the autopilot, not by a setpoint towards a telemetry point
    assert f.data.untrusted.get("uav1", 0) > 10
    assert f.post.verdict.untrusted_samples.get("uav1", 0) > 10
    # Nothing was planned for uav1 from its forged telemetry: no replan can start from an untrusted
    # sample (one started from a real sample just before the forgery, at most a lead ahead, may be).
    t_forged = far.started_at[0]  # type: ignore[attr-defined]
    lead = FlyOptions().replan_max_lead_s
    assert not [r for r in f.data.replans if r.vehicle == "uav1" and r.status == "ok"
                and t_forged + lead + 0.1 <= r.t_event_s <= t_forged + 2.0]
    # Ground truth: no obstacle entered, no separation lost, and uav1 stayed near where it was.
    sep, clear = _truth_safety(f, two)
    assert sep >= two.scenario.safety.min_separation_m and clear >= 0.0, (sep, clear)
    assert all(rep.confirmed for rep in f.outcome.landing.values())
    # The logged track has no forged sample in it (they are kept, marked, out of the verdict),
    # and the real vehicle never went towards the forged point.
    track = f.data.tracks["uav1"]
    k = int(np.searchsorted(track.t_s, 2.0))
    forged_enu = track.position_enu_m[k] + np.array([3.0, 3.0, 0.0])  # NED +3 N, +3 E
    assert np.min(np.linalg.norm(track.position_enu_m - forged_enu, axis=1)) > 2.0
    assert f.t0_clock is not None
    truth = f.truth["uav1"]
    during = truth[(truth[:, 0] >= f.t0_clock + 2.0) & (truth[:, 0] <= f.t0_clock + 4.5)]
    assert np.max(np.linalg.norm(during[:, 1:] - during[0, 1:], axis=1)) < 1.0


def test_nan_telemetry_is_never_flown_on(tmp_path: Path, single: Mission) -> None:
    nan = _forger("uav1", 1.5, 1.0, lambda base: (np.full(3, np.nan), np.full(3, np.nan)), rate_hz=60.0)
    f = fly(tmp_path, single, at_mission_start=nan)
    texts = _texts(f)
    assert any("non-finite position or velocity" in t for t in texts), texts
    assert any("ALARM telemetry inconsistent" in t for t in texts), texts
    assert f.data.untrusted.get("uav1", 0) > 10
    assert not f.data.replans  # nothing was replanned from a NaN
    assert f.armed_at_end == {"uav1": False}
    assert all(rep.confirmed for rep in f.outcome.landing.values())


def test_a_single_forged_heartbeat_does_not_abort_the_mission(tmp_path: Path, two: Mission) -> None:
    def one_heartbeat(links: dict[str, VehicleLink], t0: float) -> None:
        link = links["uav1"]

        def run() -> None:
            link.clock.sleep_until(t0 + 2.0)
            # Disarmed, custom mode 0: what an unsigned sender on the vehicle's address can claim.
            _forge(link, lambda enc: enc.heartbeat_encode(2, 12, 1, 0, 4))

        threading.Thread(target=run, daemon=True).start()

    f = fly(tmp_path, two, at_mission_start=one_heartbeat)
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    assert f.armed_at_end == {"uav1": False, "uav2": False}
    assert all(rep.confirmed for rep in f.outcome.landing.values())


# ---------------------------------------------------------------------------- 3. self-caused aborts
def test_a_lost_arm_ack_is_resolved_by_the_heartbeat(tmp_path: Path, single: Mission) -> None:
    def lose_arm_acks(links: dict[str, VehicleLink]) -> None:
        for link in links.values():
            original = link.commands.on_ack

            def drop(msg: Any, original: Any = original) -> None:
                if msg.command != mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                    original(msg)

            link.commands.on_ack = drop  # type: ignore[method-assign]

    f = fly(tmp_path, single, link_hook=lose_arm_acks)
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    assert any("uav1: arm: ACK timeout" in t and "the vehicle reports armed" in t for t in _texts(f)), _texts(f)
    assert f.armed_at_end == {"uav1": False}


# ---------------------------------------------------------------------------- 4. concurrent replans
def _hermite(t: np.ndarray, t0: float, t1: float, p0: np.ndarray, v0: np.ndarray, p1: np.ndarray,
             v1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = t1 - t0
    s = ((t - t0) / h)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    pos = h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1
    vel = (d00 * p0 + d10 * h * v0 + d01 * p1 + d11 * h * v1) / h
    return pos, vel


class _TowardsTheOther:
    """A replanner that plans each vehicle into the other's path.

    Its first window goes to a point just clear (separation + margin) of where the *other* vehicle's
    reference (as given to it) will be, and back onto the plan: safe against
    the references it was given, a collision if both are swapped in. Both first
    solves wait for each other, so they are truly concurrent. Later calls find nothing.
    """

    barrier = threading.Barrier(2, timeout=1.0)

    def __init__(self, name: str, other: str, plan: Mapping[str, Trajectory]) -> None:
        self.name, self.other, self.plan = name, other, plan
        self.flight_calls = 0

    def replan(self, t_event_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, *,
               others: Mapping[str, Trajectory] | None = None, separation_margin_m: float = 0.0,
               task_margin_m: float | None = None) -> ReplanResult:
        if others is None:  # the warm-up
            return ReplanResult(ReplanStatus.INFEASIBLE, self.name, t_event_s, np.nan, None, None, 0.0, 0)
        self.flight_calls += 1
        if self.flight_calls > 1:
            return ReplanResult(ReplanStatus.INFEASIBLE, self.name, t_event_s, np.nan, None, None, 0.0, 1,
                                message="nothing else")
        try:
            self.barrier.wait()
        except threading.BrokenBarrierError:
            pass
        mine = self.plan[self.name]
        t_mid, t_end = t_event_s + 2.0, round(t_event_s + 4.0, 1)
        o = np.asarray(others[self.other].sample(t_mid).position_enu_m)
        me = np.asarray(mine.sample(t_mid).position_enu_m)
        u = (me - o) / np.linalg.norm(me - o)
        via = o + u * (1.1 + separation_margin_m)  # clear of the other's reference, as the replanner keeps it
        t1 = np.arange(t_event_s, t_mid, 0.05)
        t2 = np.arange(t_mid, t_end + 1e-9, 0.05)
        end = mine.sample(t_end)
        p1, v1 = _hermite(t1, t_event_s, t_mid, np.asarray(pos_enu_m), np.asarray(vel_enu_mps), via, np.zeros(3))
        p2, v2 = _hermite(t2, t_mid, t_end, via, np.zeros(3), np.asarray(end.position_enu_m),
                          np.asarray(end.velocity_enu_mps))
        t = np.concatenate([t1, t2])
        p, v = np.vstack([p1, p2]), np.vstack([v1, v2])
        a = np.vstack([np.diff(v, axis=0) / np.diff(t)[:, None], np.zeros((1, 3))])
        window = Trajectory(t, p, v, a, np.zeros(t.shape[0]))
        return ReplanResult(ReplanStatus.OK, self.name, t_event_s, t_end, window, None, 0.001, 1,
                            message=f"{self.name}: towards {self.other}")


_SIDE_BY_SIDE = """
name: side_by_side
timing: {dt: 0.1, horizon: 10.0, inspect_time: 1.0}
workspace: {min: [0, 0, 0], max: [9, 6, 4]}
targets:
  - {name: T1, min: [1.5, 2.5, 1.0], max: [2.5, 3.5, 2.0], vehicles: [uav1]}
  - {name: T2, min: [6.5, 2.5, 1.0], max: [7.5, 3.5, 2.0], vehicles: [uav2]}
vehicles:
  - {name: uav1, home: [2.0, 3.0, 0.5], max_velocity: 1.0, max_acceleration: 1.5, replan_max_velocity: 2.5,
     replan_max_acceleration: 4.0, mavlink: {system_id: 1, autopilot: px4}}
  - {name: uav2, home: [7.0, 3.0, 0.5], max_velocity: 1.0, max_acceleration: 1.5, replan_max_velocity: 2.5,
     replan_max_acceleration: 4.0, mavlink: {system_id: 2, autopilot: px4}}
safety: {min_separation: 1.0, robustness_margin: 0.1}
replan: {threshold: 2.0}  # no replan of its own: the test asks for them
"""


def test_two_simultaneous_replans_cannot_plan_into_each_other(tmp_path: Path) -> None:
    (tmp_path / "side_by_side.yaml").write_text(_SIDE_BY_SIDE)
    import tests.fly_support as support

    m = support.mission_from(tmp_path / "side_by_side.yaml", tmp_path)
    plans = m.plan.trajectories()
    fakes = {"uav1": _TowardsTheOther("uav1", "uav2", plans), "uav2": _TowardsTheOther("uav2", "uav1", plans)}
    m = dataclasses.replace(m, replanners=fakes)  # type: ignore[arg-type]
    # At t = 3 s both are asked to replan in the same tick (as when a hold blocks both paths).
    box: list[Any] = []

    def ask_both(t: float) -> None:
        if t >= 3.0 and box and not box[0].replan_asked:
            ex = box[0]
            ex.replan_asked = True
            for r in ex.runs.values():
                ex.trigger.request_replan(r, "the test asks")

    def keep(ex: Any) -> None:
        ex.replan_asked = False
        box.append(ex)

    f = fly(tmp_path, m, on_tick=ask_both, on_executor=keep, options=FlyOptions(replan_lead_s=1.0, replan_max_lead_s=1.0))
    assert all(fk.flight_calls >= 1 for fk in fakes.values())
    ok = [r for r in f.data.replans if r.status == "ok"]
    refused = [r for r in f.data.replans if r.status == "discarded"]
    assert len(ok) == 1, [(r.vehicle, r.status, r.message) for r in f.data.replans]
    assert refused and any(f"{a}-{b}:" in r.message for r in refused for a, b in (("uav1", "uav2"), ("uav2", "uav1")))
    # What was flown as reference, and what the vehicles really did, stayed apart.
    refs = spliced_reference(m.plan, f.data)
    t = np.arange(0.0, m.scenario.timing.horizon_s, 0.05)
    d = [np.linalg.norm(np.asarray(refs["uav1"].sample(x).position_enu_m) - np.asarray(refs["uav2"].sample(x).position_enu_m))
         for x in t]
    assert min(d) >= m.scenario.safety.min_separation_m
    sep, _ = _truth_safety(f, m)
    assert sep >= m.scenario.safety.min_separation_m, sep


# ---------------------------------------------------------------------------- 5. thread safety
class _FailingConsole:
    """A console whose every report raises once the landing has begun (a broken terminal)."""

    def __init__(self) -> None:
        self.landing = False
        self.raised = 0

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        if "landing" in text:
            self.landing = True
        if self.landing:
            self.raised += 1
            raise OSError("terminal gone")

    def update(self, status: FleetStatus) -> None:
        if status.phase == "landing":
            self.landing = True
            raise OSError("terminal gone")


def test_event_raising_during_landing_does_not_stop_the_landing(tmp_path: Path, single: Mission) -> None:
    console = _FailingConsole()
    f = fly(tmp_path, single, console=console)
    assert console.raised > 0
    assert f.armed_at_end == {"uav1": False}
    assert f.final_z["uav1"] < 0.1
    assert f.data.landings == {"uav1": True}


# ---------------------------------------------------------------------------- 8. a stall is not a lost link
def test_link_watch_counts_silence_only_while_the_ground_station_ran() -> None:
    from gcs.link_watch import LinkWatch

    w = LinkWatch(timeout_s=1.5, period_s=0.05)
    for k in range(1, 21):  # samples every 50 ms: never silent
        w.tick(k * 0.05, k * 0.05 - 0.01)
    assert w.silence_s < 0.05 and not w.lost
    # The vehicle falls silent at t = 1.0 s; the monitor runs on time: lost after 1.5 s, not before.
    t = 1.0
    while t < 2.35:
        t += 0.05
        w.tick(t, 0.99)
    assert not w.lost
    for _ in range(4):
        t += 0.05
        w.tick(t, 0.99)
    assert w.lost
    # The ground station itself stops for 2 s (a tick 2 s late): at most two periods count.
    w = LinkWatch(timeout_s=1.5, period_s=0.05)
    w.tick(1.0, 0.99)
    w.tick(3.0, 0.99)
    assert not w.lost and w.silence_s <= 0.01 + 0.1 + 1e-9 and w.discounted_s > 1.8
    w.tick(3.05, 3.04)  # the queued samples arrive: heard again
    assert w.silence_s < 0.05


def test_a_ground_station_stall_is_not_a_lost_link(tmp_path: Path, two: Mission) -> None:
    """Issue 10's campaign ended seed 1045 "link to uav2 lost" after a 0.27 s blackout: the age of the
    last sample *read* had passed the link timeout. Here the whole process (ground station, and the
    simulator in it) stops for 0.7 s of clock, longer than a 0.6 s link timeout, while the vehicles go
    on talking (their samples queue in the sockets): the ground station must not take its own stall
    for the vehicles' silence. (One thread holds the GIL: nothing else runs, as on a starved machine.)"""
    import sys
    import time as _time

    stalled: list[float] = []

    def stall(t: float) -> None:
        if stalled or t < 1.5:
            return
        stalled.append(t)
        old = sys.getswitchinterval()
        sys.setswitchinterval(30.0)  # no other thread gets the GIL until this one blocks
        try:
            end = _time.monotonic() + 0.7 / SPEED
            while _time.monotonic() < end:
                pass
        finally:
            sys.setswitchinterval(old)

    f = fly(tmp_path, two, on_tick=stall, options=FlyOptions(link_timeout_s=0.6))
    assert stalled, "the stall never happened"
    assert f.outcome.end is FlightEnd.COMPLETED, f.outcome.message
    assert f.armed_at_end == {"uav1": False, "uav2": False}


def test_the_campaign_blames_a_link_loss_on_whoever_was_silent() -> None:
    """Seed 1045 of the campaign: "link to uav2 lost" after a 0.27 s blackout, counted as the ground
    station's own abort. Whose silence it was shows in the vehicle's own timestamps: a vehicle that sent
    nothing (the blackout, then the in-process simulator behind its clock) leaves a gap in its
    time_boot_ms; a ground station that read nothing leaves a gap in reception only."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("bench_campaign", ROOT / "benchmarks" / "bench_campaign.py")
    assert spec is not None and spec.loader is not None
    bc = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_campaign", bc)  # its dataclasses look their module up
    spec.loader.exec_module(bc)
    t0 = 100.0
    # 30 Hz samples; a 1.6 s hole from t0 + 1.2 s in both columns (the vehicle was silent) ...
    sent = np.concatenate([np.arange(t0 - 1, t0 + 1.2, 1 / 30), np.arange(t0 + 2.8, t0 + 9, 1 / 30)])
    vehicle_silent = np.column_stack([sent + 0.002, sent - 50.0])
    assert bc.silences(vehicle_silent, t0)[0] == pytest.approx(1.6, abs=0.05)
    # ... or the vehicle sent all along and the ground station read the backlog in a burst at t0 + 2.8 s.
    dense = np.arange(t0 - 1, t0 + 9, 1 / 30)
    received = np.where((dense > t0 + 1.2) & (dense < t0 + 2.8), t0 + 2.8, dense)
    reader_stalled = np.column_stack([received, dense - 50.0])
    own, reception = bc.silences(reader_stalled, t0)
    assert own < 0.05 and reception == pytest.approx(1.6, abs=0.05)
    # The vehicle's own 1.6 s of silence with a 0.27 s blackout: the simulator fell behind, not the
    # ground station; the ground station's own stall is its own abort; a 1.6 s blackout is the fault.
    assert bc.link_loss_cause(1.6, 0.27, 1.5) == "simulator lag"
    assert bc.link_loss_cause(own, 0.27, 1.5) == "ground station"
    assert bc.link_loss_cause(1.6, 1.6, 1.5) == "fault"
