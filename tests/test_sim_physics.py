"""Point-mass physics and the cascaded controller: convergence, limits, feedforward, ground."""

from __future__ import annotations

import math

import numpy as np

from mavlink_bridge.sim.vehicle import Limits, PointMass, Setpoint

LIMITS = Limits((3.0, 2.0, 1.5), (2.5, 2.0, 1.5))


def _airborne(limits: Limits = LIMITS) -> PointMass:
    body = PointMass(limits)
    body.reset((0.0, 0.0, -5.0))
    return body


def test_position_step_converges_without_overshooting_much() -> None:
    body = _airborne()
    sp = Setpoint(pos_ned_m=(6.0, -4.0, -8.0), yaw_ned_rad=1.0)
    north = []
    for _ in range(1500):
        body.step(0.01, sp, armed=True)
        north.append(body.state.pos_ned_m[0])
    assert np.allclose(body.state.pos_ned_m, (6.0, -4.0, -8.0), atol=0.05)
    assert abs(body.state.yaw_ned_rad - 1.0) < 0.01
    assert max(north) < 6.0 + 0.3


def test_velocity_and_acceleration_stay_within_per_axis_limits() -> None:
    body = _airborne()
    sp = Setpoint(pos_ned_m=(50.0, -50.0, -30.0))
    vmax = np.asarray(LIMITS.max_velocity_mps)
    amax = np.asarray(LIMITS.max_acceleration_mps2)
    peak_v = np.zeros(3)
    for _ in range(1000):
        body.step(0.01, sp, armed=True)
        assert np.all(np.abs(body.state.acc_ned_mps2) <= amax + 1e-9)
        peak_v = np.maximum(peak_v, np.abs(body.state.vel_ned_mps))
    # Saturated at the limit on every axis (drag keeps it a little below).
    assert np.all(peak_v <= vmax + 1e-6)
    assert np.all(peak_v > 0.9 * vmax)


def test_feedforward_reduces_tracking_error_on_a_circle() -> None:
    def run(feedforward: bool) -> float:
        body = _airborne()
        r, w = 3.0, 0.5
        body.reset((r, 0.0, -5.0))
        body.state.vel_ned_mps = np.array([0.0, r * w, 0.0])
        worst = 0.0
        for k in range(1, 2000):
            t = k * 0.01
            p = (r * math.cos(w * t), r * math.sin(w * t), -5.0)
            v = (-r * w * math.sin(w * t), r * w * math.cos(w * t), 0.0)
            a = (-r * w * w * math.cos(w * t), -r * w * w * math.sin(w * t), 0.0)
            sp = Setpoint(pos_ned_m=p, vel_ned_mps=v if feedforward else None, acc_ned_mps2=a if feedforward else None)
            body.step(0.01, sp, armed=True)
            if t > 3.0:
                worst = max(worst, math.dist(body.state.pos_ned_m, p))
        return worst

    with_ff, without = run(True), run(False)
    assert with_ff < 0.15
    assert without > 3 * with_ff


def test_ground_contact_and_disarmed_fall() -> None:
    body = _airborne()
    body.step(3.0, None, armed=False)  # falls, stops at the ground
    assert body.state.pos_ned_m[2] == 0.0
    assert np.allclose(body.state.vel_ned_mps, 0.0)
    body.step(1.0, Setpoint(pos_ned_m=(0.0, 0.0, 2.0)), armed=True)  # cannot dig in
    assert body.state.pos_ned_m[2] == 0.0


def test_steady_wind_is_rejected_by_the_integrator_and_gust_pushes_off() -> None:
    body = _airborne()
    body.wind_ned_mps = np.array([4.0, 0.0, 0.0])
    sp = Setpoint(pos_ned_m=(0.0, 0.0, -5.0))
    body.step(20.0, sp, armed=True)
    assert math.dist(body.state.pos_ned_m, (0.0, 0.0, -5.0)) < 0.05
    body.external_acc_ned_mps2 = np.array([0.0, 3.0, 0.0])
    body.step(0.5, sp, armed=True)
    assert body.state.pos_ned_m[1] > 0.1
