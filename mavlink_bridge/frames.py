"""Every frame conversion between the planner and the wire, in one place.

Frames:

* **scenario ENU** -- the planner's frame: x east, y north, z up [m], origin at
  ``Scenario.origin`` (WGS84) when given. Yaw 0 = facing east,
  counter-clockwise positive.
* **NED** -- MAVLink's local frame: x north, y east, z down [m]. Yaw 0 =
  facing north, clockwise positive.
* **vehicle-local NED** -- each vehicle's ``LOCAL_POSITION_NED`` is relative
  to *its own* EKF origin (where it booted), not to the scenario origin. A
  :class:`VehicleFrame` holds that origin as an offset in scenario ENU.
* **WGS84** -- latitude/longitude [deg] and altitude above mean sea level
  [m] (altitude is treated as ellipsoidal by pymap3d; the difference cancels
  for relative altitudes over a scenario's extent).
* **headings** -- ENU yaw [rad] (0 = east, CCW) against NED yaw [rad] (0 =
  north, CW) for setpoints and telemetry, and against the MAVLink mission
  heading [deg, 0 = north, CW, in [0, 360)] that mission items carry.

ENU <-> NED is the same involution for positions, velocities and
accelerations (swap x/y, negate z), so one pair of functions covers all three.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
import pymap3d

from fleet_types import Origin, Vec3, wrap_angle

ArrayLike = npt.ArrayLike


class HasHome(Protocol):
    """Anything with a home position (a scenario vehicle)."""

    @property
    def home_enu_m(self) -> Vec3:
        """Home [m; scenario ENU]."""
        ...


def _as_vectors(v: ArrayLike, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape == (3,) or (a.ndim == 2 and a.shape[1] == 3):
        return a
    raise ValueError(f"{what} must be a 3-vector or an Nx3 array, got shape {a.shape}")


def _swap(a: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    out[..., 0] = a[..., 1]
    out[..., 1] = a[..., 0]
    out[..., 2] = -a[..., 2]
    return out


def enu_to_ned(v_enu: ArrayLike) -> np.ndarray:
    """A position/velocity/acceleration [any unit; ENU] as NED (3-vector or Nx3)."""
    return _swap(_as_vectors(v_enu, "ENU vector"))


def ned_to_enu(v_ned: ArrayLike) -> np.ndarray:
    """A position/velocity/acceleration [any unit; NED] as ENU (3-vector or Nx3)."""
    return _swap(_as_vectors(v_ned, "NED vector"))


def enu_to_ned_vec3(v_enu: tuple[float, float, float]) -> tuple[float, float, float]:
    """One 3-vector [ENU] as NED with plain floats (the per-message fast path; same map as :func:`enu_to_ned`)."""
    return (float(v_enu[1]), float(v_enu[0]), -float(v_enu[2]))


def ned_to_enu_vec3(v_ned: tuple[float, float, float]) -> tuple[float, float, float]:
    """One 3-vector [NED] as ENU with plain floats (same map as :func:`ned_to_enu`)."""
    return (float(v_ned[1]), float(v_ned[0]), -float(v_ned[2]))


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading [rad; ENU, 0 = east, CCW] as NED yaw [rad; 0 = north, CW], in [-pi, pi)."""
    return wrap_angle(math.pi / 2.0 - yaw_enu_rad)


def yaw_enu_to_ned_deg(yaw_enu_rad: float) -> float:
    """Heading [rad; ENU, 0 = east, CCW] as a MAVLink mission heading [deg, 0 = north, CW] in [0, 360)."""
    out = (90.0 - math.degrees(yaw_enu_rad)) % 360.0
    return 0.0 if math.isclose(out, 360.0) else out


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED yaw [rad; 0 = north, CW] as ENU heading [rad; 0 = east, CCW], in [-pi, pi)."""
    return wrap_angle(math.pi / 2.0 - yaw_ned_rad)


@dataclass(frozen=True)
class VehicleFrame:
    """One vehicle's local NED frame, whose origin is its EKF origin.

    Attributes:
        offset_enu_m: the vehicle's local origin expressed in scenario ENU [m]
            (normally where it was powered on: its home position).
        origin: the scenario's geodetic origin, needed only for the global
            (WGS84) conversions.
    """

    offset_enu_m: tuple[float, float, float]
    origin: Origin | None = None

    def __post_init__(self) -> None:
        off = tuple(float(x) for x in self.offset_enu_m)
        if len(off) != 3 or not all(math.isfinite(x) for x in off):
            raise ValueError(f"offset_enu_m must be three finite numbers, got {self.offset_enu_m!r}")
        object.__setattr__(self, "offset_enu_m", off)

    @classmethod
    def at_home(cls, vehicle: HasHome, origin: Origin | None = None, ground_z_m: float | None = None) -> VehicleFrame:
        """The frame of a vehicle whose EKF origin is its scenario home.

        A vehicle boots on the ground: pass ``ground_z_m`` (the workspace
        floor [m; ENU]) to put the origin below the home, which is how the
        simulator and ``gcs fly`` place it; without it the origin is the home itself.
        """
        hx, hy, hz = vehicle.home_enu_m
        return cls((hx, hy, hz if ground_z_m is None else ground_z_m), origin)

    def scenario_to_local_ned(self, p_enu: ArrayLike) -> np.ndarray:
        """Position [m; scenario ENU] as position [m; vehicle-local NED] (3 or Nx3)."""
        return enu_to_ned(_as_vectors(p_enu, "position") - np.asarray(self.offset_enu_m))

    def scenario_to_local_ned_vec3(self, p_enu: tuple[float, float, float]) -> tuple[float, float, float]:
        """One position [m; scenario ENU] as [m; vehicle-local NED] with plain floats (fast path)."""
        o = self.offset_enu_m
        return enu_to_ned_vec3((p_enu[0] - o[0], p_enu[1] - o[1], p_enu[2] - o[2]))

    def local_ned_to_scenario(self, p_ned: ArrayLike) -> np.ndarray:
        """Position [m; vehicle-local NED] as position [m; scenario ENU] (3 or Nx3)."""
        return ned_to_enu(p_ned) + np.asarray(self.offset_enu_m)

    def _require_origin(self) -> Origin:
        if self.origin is None:
            raise ValueError("this VehicleFrame has no geodetic origin; set Scenario.origin")
        return self.origin

    def scenario_to_global_relative(self, p_enu: ArrayLike) -> tuple[float, float, float]:
        """Position [m; scenario ENU] as (lat [deg], lon [deg], alt [m] above this vehicle's origin).

        The relative altitude is what ``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT``
        expects when the vehicle's home is its local origin.
        """
        origin = self._require_origin()
        p = _as_vectors(p_enu, "position")
        if p.shape != (3,):
            raise ValueError("scenario_to_global_relative takes one 3-vector")
        lat, lon, alt = enu_to_geodetic(p, origin)
        _, _, alt0 = enu_to_geodetic(self.offset_enu_m, origin)
        return float(lat), float(lon), float(alt - alt0)


def enu_to_geodetic(p_enu: ArrayLike, origin: Origin) -> tuple[np.ndarray | float, ...]:
    """Position(s) [m; scenario ENU] as (lat_deg, lon_deg, alt_m) WGS84.

    For a 3-vector returns three floats; for Nx3 three (N,) arrays.
    """
    p = _as_vectors(p_enu, "position")
    lat, lon, alt = pymap3d.enu2geodetic(
        p[..., 0], p[..., 1], p[..., 2], origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    if p.ndim == 1:
        return float(lat), float(lon), float(alt)
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float), np.asarray(alt, dtype=float)


def geodetic_to_enu(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: Origin) -> np.ndarray:
    """WGS84 (lat [deg], lon [deg], alt [m]) as position [m; scenario ENU].

    Scalars give a 3-vector; (N,) arrays give Nx3.
    """
    e, n, u = pymap3d.geodetic2enu(
        np.asarray(lat_deg, dtype=float),
        np.asarray(lon_deg, dtype=float),
        np.asarray(alt_m, dtype=float),
        origin.lat_deg,
        origin.lon_deg,
        origin.alt_m,
    )
    return np.stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)], axis=-1)
