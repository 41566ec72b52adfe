"""The operator's requirement tables: a limit ridden to rounding is not called VIOLATED."""

from __future__ import annotations

import io
import math

from gcs.requirements_table import print_requirements, status_of


def test_status_of_requirements_and_limits() -> None:
    assert status_of(0.3, 0.2) == "ok" and status_of(0.1, 0.2) == "thin"
    assert status_of(0.0, 0.2) == "VIOLATED" and status_of(-1e-9, 0.2) == "VIOLATED"  # requirements: > 0 or not
    assert status_of(math.nan, 0.2) == "VIOLATED"
    # A vehicle limit with its tolerance: -0.000 is on the limit, beyond the tolerance is violated.
    assert status_of(-1e-9, 0.0, 1e-4) == "at limit" and status_of(0.0, 0.0, 1e-4) == "at limit"
    assert status_of(-2e-4, 0.0, 1e-4) == "VIOLATED"


def test_the_limits_table_says_at_limit_where_gcs_check_exits_0() -> None:
    out = io.StringIO()
    print_requirements({"speed_fd:uav1": -3e-10, "velocity:uav2": -0.5}, 0.0, out, title="limits",
                       tolerances={"speed_fd:uav1": 1e-4, "velocity:uav2": 1e-4})
    text = out.getvalue()
    row = next(line for line in text.splitlines() if "speed_fd:uav1" in line)
    assert "at limit" in row and "VIOLATED" not in row
    assert "VIOLATED" in next(line for line in text.splitlines() if "velocity:uav2" in line)
