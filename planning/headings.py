"""Headings of a planned trajectory (section 5.1), computed after the solve.

- While inspecting a target that names a ``yaw``: that yaw.
- While covering a blade side: facing the closest point of the blade segment.
- Otherwise: along the horizontal motion; when the vehicle is slow the last
  heading is held (and before it first moves, the heading of its first motion),
  so hovering never spins the vehicle.

Transitions into and out of fixed headings are blended with a moving average
of unit heading vectors (angles never average across the +-pi wrap), then the
fixed headings are re-imposed exactly inside their windows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from planning.epigraph import segment_closest_numpy
from planning.scenario import Scenario
from planning.tasks import TaskKind, TaskWindow, scenario_tasks

#: Below this horizontal speed the heading is held [m/s].
HOLD_SPEED_MPS = 0.15
#: Length of the blending moving average [s].
BLEND_S = 1.0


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
    targets = {f"target:{t.name}": t for t in scenario.targets}
    blades = {b.name: b for b in scenario.blades}
    for w in windows:
        k0 = max(0, int(round(w.start_s / dt)))
        k1 = min(n - 1, int(round(w.end_s / dt)))
        task = tasks.get(w.task)
        if task is None or k1 < k0:
            continue
        if task.kind is TaskKind.TARGET:
            target = targets.get(w.task)
            if target is not None and target.yaw_enu_rad is not None:
                yaw[k0:k1 + 1] = target.yaw_enu_rad
                fixed[k0:k1 + 1] = True
        elif task.blade is not None:
            blade = blades[task.blade]
            q = segment_closest_numpy(pos_enu_m[k0:k1 + 1], np.asarray(blade.rotor_shaft, float),
                                      np.asarray(blade.leading_edge, float))
            d = q - pos_enu_m[k0:k1 + 1]
            yaw[k0:k1 + 1] = np.arctan2(d[:, 1], d[:, 0])
            fixed[k0:k1 + 1] = True

    width = max(1, int(round(BLEND_S / dt)))
    if width > 1 and np.any(fixed) and not np.all(fixed):
        c = np.cos(yaw)
        s = np.sin(yaw)
        kernel = np.ones(width) / width
        cs = np.convolve(np.pad(c, width, mode="edge"), kernel, mode="same")[width:-width]
        ss = np.convolve(np.pad(s, width, mode="edge"), kernel, mode="same")[width:-width]
        blended = np.arctan2(ss, cs)
        ok = np.hypot(cs, ss) > 1e-3  # a reversal averages to ~0: keep the raw heading there
        yaw = np.where(fixed | ~ok, yaw, blended)
    return (yaw + np.pi) % (2.0 * np.pi) - np.pi
