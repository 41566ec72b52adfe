"""Headings of a planned trajectory (section 5.1), computed after the solve.

- While inspecting a target that names a ``yaw``: that yaw.
- While covering a blade side: facing the closest point of the blade segment.
- Otherwise: along the horizontal motion; when the vehicle is slow the last
  heading is held (and before it first moves, the heading of its first motion),
  so hovering never spins the vehicle; the motion heading turns at most
  ``YAW_RATE_RADPS``.

Transitions into and out of fixed headings are blended over BLEND_S on each
side by mixing unit heading vectors (angles never average across the +-pi
wrap); inside their windows the fixed headings hold exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleet_types import wrap_angle
from planning.geometry import segment_closest
from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Scenario
from planning.tasks import TaskWindow, scenario_tasks

#: Below this horizontal speed the heading is held [m/s].
HOLD_SPEED_MPS = 0.15
#: Blend length into each fixed-heading window [s].
BLEND_S = 1.0
#: Largest turn rate of the free (motion) heading [rad/s].
YAW_RATE_RADPS = 2.0


def plan_headings(scenario: Scenario, vehicle: str, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
                  windows: Sequence[TaskWindow]) -> np.ndarray:
    """Yaw [rad; ENU, 0 = east, CCW positive] at every sample of one vehicle's trajectory."""
    del vehicle  # headings depend only on the motion and the windows
    n = pos_enu_m.shape[0]
    dt = scenario.timing.dt_s
    speed = np.hypot(vel_enu_mps[:, 0], vel_enu_mps[:, 1])
    moving = speed > HOLD_SPEED_MPS
    yaw = np.arctan2(vel_enu_mps[:, 1], vel_enu_mps[:, 0])
    if np.any(moving):
        # Hold the last moving heading; before the first motion use the first one.
        idx = np.where(moving, np.arange(n), -1)
        idx = np.maximum.accumulate(idx)
        idx[idx < 0] = int(np.argmax(moving))
        yaw = yaw[idx]
    else:
        yaw = np.zeros(n)

    fixed = np.zeros(n, dtype=bool)
    tasks = {t.name: t for t in scenario_tasks(scenario)}
    targets = {str(RequirementId(RequirementKind.TARGET, t.name)): t for t in scenario.targets}
    blades = {b.name: b for b in scenario.blades}
    for w in windows:
        k0 = max(0, int(round(w.start_s / dt)))
        k1 = min(n - 1, int(round(w.end_s / dt)))
        task = tasks.get(w.task)
        if task is None or k1 < k0:
            continue
        if task.kind is RequirementKind.TARGET:
            target = targets.get(w.task)
            if target is not None and target.yaw_enu_rad is not None:
                yaw[k0:k1 + 1] = target.yaw_enu_rad
                fixed[k0:k1 + 1] = True
        elif task.blade is not None:
            blade = blades[task.blade]
            q = segment_closest(pos_enu_m[k0:k1 + 1], blade.rotor_shaft, blade.leading_edge)
            d = q - pos_enu_m[k0:k1 + 1]
            yaw[k0:k1 + 1] = np.arctan2(d[:, 1], d[:, 0])
            fixed[k0:k1 + 1] = True

    yaw = _rate_limited(yaw, fixed, YAW_RATE_RADPS * dt)
    yaw = _blend(yaw, fixed, max(1, int(round(BLEND_S / dt))))
    return wrap_angle(yaw)


def _rate_limited(yaw: np.ndarray, fixed: np.ndarray, max_step_rad: float) -> np.ndarray:
    """Free headings follow their target at most ``max_step_rad`` per sample; fixed ones are kept.

    A forward pass, so a free segment leaves a fixed window continuously and
    turns towards the motion direction (the entry into the next window is
    made continuous by :func:`_blend`).
    """
    out = yaw.copy()
    for k in range(1, yaw.size):
        if not fixed[k]:
            step = wrap_angle(float(yaw[k] - out[k - 1]))
            out[k] = out[k - 1] + float(np.clip(step, -max_step_rad, max_step_rad))
    return out


def _blend(yaw: np.ndarray, fixed: np.ndarray, width: int) -> np.ndarray:
    """Blend free headings into the fixed ones over ``width`` samples on each side.

    A free sample moves towards the nearest fixed heading before and after it
    by the wrapped angle difference times a weight falling linearly from 1 at
    the fixed sample to 0 ``width`` samples away. Interpolating the angle (not
    averaging unit vectors) keeps the turn rate at most |difference| / width
    even for opposite headings.
    """
    n = yaw.size
    if not np.any(fixed) or np.all(fixed):
        return yaw
    idx = np.arange(n)
    last = np.maximum.accumulate(np.where(fixed, idx, -1))
    nxt = np.flip(np.minimum.accumulate(np.flip(np.where(fixed, idx, n))))
    w_left = np.where(last >= 0, np.clip(1.0 - (idx - last) / width, 0.0, 1.0), 0.0)
    w_right = np.where(nxt < n, np.clip(1.0 - (nxt - idx) / width, 0.0, 1.0), 0.0)
    left_yaw = yaw[np.clip(last, 0, n - 1)]
    right_yaw = yaw[np.clip(nxt, 0, n - 1)]

    def towards(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
        return a + w * wrap_angle(b - a)

    blended = towards(towards(yaw, right_yaw, w_right), left_yaw, w_left)
    return np.where(fixed, yaw, blended)
