"""SampleClock: a telemetry sample is timed by when the vehicle measured it, not when it was read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs.link_watch import LinkWatch
from gcs.sample_clock import SampleClock

#: The vehicle's clock starts this long before the ground station's (time_boot_ms is its own).
BOOT_OFFSET_S = 1234.5
LATENCY_S = 0.004


def _stream(clock: SampleClock, measured: np.ndarray, received: np.ndarray) -> np.ndarray:
    return np.array([clock.stamp(m - BOOT_OFFSET_S, r) for m, r in zip(measured, received, strict=True)])


def test_a_backlog_read_late_keeps_the_times_it_was_measured() -> None:
    measured = np.arange(0.0, 6.0, 0.02)  # 50 Hz, ground-station clock
    received = measured + LATENCY_S
    # The receive thread is starved from 2.0 to 2.2 s, then reads the queued samples in a burst.
    backlog = (measured > 2.0) & (measured < 2.2)
    received[backlog] = 2.2 + LATENCY_S
    stamps = _stream(SampleClock(max_backdate_s=0.25), measured, received)
    assert np.max(np.abs(stamps - (measured + LATENCY_S))) < 1e-9
    # Stamped when read (the old behaviour), the burst's first sample is 0.18 s late: 0.18 m at 1 m/s.
    assert np.max(received - measured) > 0.18


def test_a_stamp_is_never_after_arrival_nor_more_than_the_backdate_limit_before_it() -> None:
    c = SampleClock(max_backdate_s=0.25)
    for k in range(50):
        t = 0.02 * k
        assert c.stamp(t - BOOT_OFFSET_S, t + LATENCY_S) == pytest.approx(t + LATENCY_S)
    # A sample claiming to be from 10 s in the future cannot be stamped after it arrived ...
    t = 1.0
    assert c.stamp(t + 10.0 - BOOT_OFFSET_S, t + LATENCY_S) == pytest.approx(t + LATENCY_S)
    # ... and having taught the clock a tiny offset, a genuine sample 2 s later is back-dated
    # by at most the limit (it was measured 0.02 s ago).
    t = 3.0
    stamp = c.stamp(t - BOOT_OFFSET_S, t + LATENCY_S)
    assert t + LATENCY_S - 0.25 - 1e-9 <= stamp <= t + LATENCY_S


def test_untrusted_samples_do_not_teach_the_offset() -> None:
    c = SampleClock(max_backdate_s=0.25)
    for k in range(10):
        c.stamp(0.02 * k - BOOT_OFFSET_S, 0.02 * k + LATENCY_S)
    learnt = c.offset_s(0.2)
    c.stamp(5.0 - BOOT_OFFSET_S, 0.2 + LATENCY_S, learn=False)  # a lying timestamp, rejected by the gate
    assert c.offset_s(0.2) == learnt
    t = 0.3
    assert c.stamp(t - BOOT_OFFSET_S, t + LATENCY_S) == pytest.approx(t + LATENCY_S)


def test_a_reboot_is_followed_within_a_window_and_samples_keep_their_order() -> None:
    c = SampleClock(max_backdate_s=0.25, window_s=0.5)
    stamps = [c.stamp(100.0 + 0.02 * k, 0.02 * k + LATENCY_S) for k in range(20)]
    # time_boot_ms restarts at 0: the new offset is larger; the old one leaves the window.
    stamps += [c.stamp(0.02 * k, 0.5 + 0.02 * k + LATENCY_S) for k in range(60)]
    assert stamps[-1] == pytest.approx(0.5 + 0.02 * 59 + LATENCY_S)
    assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False))


@pytest.mark.parametrize(("rate", "bound_s"), [(0.999, 0.003), (0.95, 0.02), (0.77, 0.08)])
def test_a_vehicle_clock_that_runs_slow_is_stamped_about_when_it_arrived(rate: float, bound_s: float) -> None:
    # 0.1 % slow (a crystal), 5 % and 23 % slow (SITL builds: ArduCopter starved of CPU, PX4 SIH seen idle: the vehicle really measured
    # each sample about when it arrived). The error is at most the dilation over the 0.3 s window.
    c = SampleClock(max_backdate_s=0.25)
    measured = np.arange(0.0, 60.0, 0.02)
    rng = np.random.default_rng(3)
    received = measured + LATENCY_S + rng.exponential(0.003, measured.size)  # jittered delivery
    stamps = np.array([c.stamp(m * rate, r) for m, r in zip(measured, received, strict=True)])
    assert np.max(np.abs(stamps - (measured + LATENCY_S))) < bound_s


def test_a_fast_vehicle_clock_is_never_worse_than_stamping_on_arrival() -> None:
    c = SampleClock(max_backdate_s=0.25)
    measured = np.arange(0.0, 60.0, 0.02)
    rng = np.random.default_rng(4)
    received = measured + LATENCY_S + rng.exponential(0.003, measured.size)
    stamps = np.array([c.stamp(m * 1.02, r) for m, r in zip(measured, received, strict=True)])
    truth = measured + LATENCY_S
    assert np.all(stamps <= received + 1e-12)
    assert np.all(np.abs(stamps - truth) <= np.abs(received - truth) + 1e-9)


def test_link_watch_does_not_count_silence_while_data_waits_unread() -> None:
    w = LinkWatch(timeout_s=0.6, period_s=0.05)
    for k in range(1, 21):
        w.tick(k * 0.05, k * 0.05 - 0.01)
    # The receive thread is behind: every tick sees data waiting in the socket but no new sample.
    t = 1.0
    for _ in range(10):
        t += 0.05
        w.tick(t, 0.99, backlog=True)
    assert w.silence_s < 0.15 and not w.lost
    t += 0.05
    heard = t - 0.01
    w.tick(t, heard, backlog=False)  # read at last
    assert not w.lost
    # A socket kept busy by something that is not the vehicle's positions excuses one timeout at most.
    ticks = 0
    while not w.lost:
        t += 0.05
        ticks += 1
        w.tick(t, heard, backlog=True)
        assert ticks < 40, "a busy socket must not hide a silent vehicle for ever"
    assert 0.6 / 0.05 < ticks <= 2 * 0.6 / 0.05 + 2


def test_the_flight_log_keeps_vehicle_and_reading_times_and_measures_a_slow_vehicle_clock(tmp_path: Path) -> None:
    from gcs.flight_log import FlightLog, read_flight_log

    log = FlightLog(tmp_path / "f.jsonl", {})
    for k in range(201):  # 4 s at 50 Hz; uav1's clock runs 5 % slow (a starved SITL), uav2's keeps time
        t = 0.02 * k
        log.state("uav1", t, (t, 0, 1), (1, 0, 0), 0.0, vehicle_t_s=50.0 + 0.95 * t, read_t_s=t + 0.003)
        log.state("uav2", t, (0, t, 1), (0, 1, 0), 0.0, vehicle_t_s=7.0 + t, read_t_s=t + 0.003)
    for k in range(201):  # uav3 keeps time, but the ground station read 0.4 s of it late, in a burst at 2.4 s
        t = 0.02 * k
        log.state("uav3", t, (0, t, 1), (0, 1, 0), 0.0, vehicle_t_s=t, read_t_s=max(t, 2.4) if 2.0 < t < 2.4 else t)
    log.state("uav2", 4.1, (0, 4.1, 1), (0, 1, 0), 0.0)  # no timing fields: still a sample
    log.close(4.1, "done")
    data = read_flight_log(tmp_path / "f.jsonl")
    assert data.timing["uav1"].shape == (201, 3) and len(data.tracks["uav2"].t_s) == 202
    assert data.clock_lag_s("uav1", 0.0, 4.0) == pytest.approx(0.2, abs=0.06)  # less the last window's prompt sample
    assert data.clock_lag_s("uav1", 0.0, 2.0) == pytest.approx(0.1, abs=0.06)
    assert data.clock_lag_s("uav2", 0.0, 4.0) < 1e-3
    assert data.clock_lag_s("uav3", 0.0, 4.0) < 1e-3  # a backlog, not a slow clock
    assert data.clock_lag_s("uav3", 0.0, 4.0, window_s=0.1) > 0.25  # unless the window is shorter than it
    assert data.clock_lag_s("uav4", 0.0, 4.0) == 0.0
