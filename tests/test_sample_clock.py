"""SampleClock: a telemetry sample is timed by when the vehicle measured it, not when it was read."""

from __future__ import annotations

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
    learnt = c.offset_s
    c.stamp(5.0 - BOOT_OFFSET_S, 0.2 + LATENCY_S, learn=False)  # a lying timestamp, rejected by the gate
    assert c.offset_s == learnt
    t = 0.3
    assert c.stamp(t - BOOT_OFFSET_S, t + LATENCY_S) == pytest.approx(t + LATENCY_S)


def test_a_reboot_restarts_the_estimate_and_samples_keep_their_order() -> None:
    c = SampleClock(max_backdate_s=0.25)
    stamps = [c.stamp(100.0 + 0.02 * k, 0.02 * k + LATENCY_S) for k in range(20)]
    # time_boot_ms restarts at 0: a new offset, learnt from the first sample after the reboot.
    stamps += [c.stamp(0.02 * k, 0.5 + 0.02 * k + LATENCY_S) for k in range(20)]
    assert c.restarts == 1
    assert stamps[-1] == pytest.approx(0.5 + 0.38 + LATENCY_S)
    assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False))


def test_the_window_follows_a_drifting_vehicle_clock() -> None:
    # The vehicle's clock runs 0.1 % slow: over 60 s a fixed offset would be 60 ms off.
    c = SampleClock(max_backdate_s=0.25, window_s=5.0)
    measured = np.arange(0.0, 60.0, 0.02)
    rng = np.random.default_rng(3)
    received = measured + LATENCY_S + rng.exponential(0.003, measured.size)  # jittered delivery
    stamps = np.array([c.stamp(m * 0.999, r) for m, r in zip(measured, received, strict=True)])
    late = measured > 10.0
    assert np.max(np.abs(stamps[late] - (measured[late] + LATENCY_S))) < 0.01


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
