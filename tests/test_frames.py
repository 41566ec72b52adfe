"""Frame conversions: round trips, known answers, shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mavlink_bridge.frames import (
    VehicleFrame,
    enu_to_geodetic,
    enu_to_ned,
    enu_to_ned_vec3,
    geodetic_to_enu,
    ned_to_enu,
    ned_to_enu_vec3,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from planning.scenario import Origin

finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)
vec3 = arrays(float, (3,), elements=finite)
mat = st.integers(1, 20).flatmap(lambda n: arrays(float, (n, 3), elements=finite))
angle = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)
ORIGIN = Origin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)


def test_enu_to_ned_known_answer() -> None:
    # 1 m east, 2 m north, 3 m up == 2 m north, 1 m east, -3 m down.
    np.testing.assert_array_equal(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])


@given(vec3)
def test_vector_round_trip(v: np.ndarray) -> None:
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(v)), v)
    np.testing.assert_array_equal(enu_to_ned(ned_to_enu(v)), v)


@given(mat)
def test_nx3_matches_rowwise(m: np.ndarray) -> None:
    out = enu_to_ned(m)
    assert out.shape == m.shape
    for i in range(m.shape[0]):
        np.testing.assert_array_equal(out[i], enu_to_ned(m[i]))
    np.testing.assert_array_equal(ned_to_enu(out), m)


def test_input_not_modified_and_bad_shape_rejected() -> None:
    v = np.array([1.0, 2.0, 3.0])
    enu_to_ned(v)
    np.testing.assert_array_equal(v, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="3-vector"):
        enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="Nx3"):
        ned_to_enu(np.zeros((4, 2)))


def test_yaw_east_is_90_deg_ned() -> None:
    assert math.degrees(yaw_enu_to_ned(0.0)) == pytest.approx(90.0)
    # Facing north: ENU pi/2 is NED 0; facing west: ENU pi is NED -90 deg.
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert math.degrees(yaw_enu_to_ned(math.pi)) == pytest.approx(-90.0)
    assert math.degrees(yaw_ned_to_enu(math.radians(90.0))) == pytest.approx(0.0)


@given(angle)
def test_yaw_round_trip_and_wrapped(y: float) -> None:
    ned = yaw_enu_to_ned(y)
    assert -math.pi <= ned < math.pi
    back = yaw_ned_to_enu(ned)
    assert -math.pi <= back < math.pi
    diff = (back - y + math.pi) % (2 * math.pi) - math.pi
    assert abs(diff) < 1e-9


@given(angle)
def test_yaw_heading_vector_consistent_with_vector_conversion(y: float) -> None:
    # The unit heading vector converted ENU->NED points where the NED yaw says.
    h_enu = np.array([math.cos(y), math.sin(y), 0.0])
    h_ned = enu_to_ned(h_enu)
    yn = yaw_enu_to_ned(y)
    np.testing.assert_allclose(h_ned[:2], [math.cos(yn), math.sin(yn)], atol=1e-9)


@given(vec3, vec3)
def test_vehicle_frame_round_trip(offset: np.ndarray, p: np.ndarray) -> None:
    f = VehicleFrame(tuple(offset))
    np.testing.assert_allclose(f.local_ned_to_scenario(f.scenario_to_local_ned(p)), p, atol=1e-9)


def test_vehicle_frame_offset_known_answer() -> None:
    f = VehicleFrame((10.0, 20.0, 0.0))
    # Its own origin is local (0, 0, 0); 5 m above it is 5 m "up" = -5 down.
    np.testing.assert_array_equal(f.scenario_to_local_ned([10.0, 20.0, 5.0]), [0.0, 0.0, -5.0])
    np.testing.assert_array_equal(f.scenario_to_local_ned([11.0, 22.0, 0.0]), [2.0, 1.0, 0.0])
    pts = np.array([[10.0, 20.0, 5.0], [11.0, 22.0, 0.0]])
    np.testing.assert_array_equal(f.scenario_to_local_ned(pts), [[0.0, 0.0, -5.0], [2.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        VehicleFrame((math.nan, 0.0, 0.0))


@given(arrays(float, (3,), elements=st.floats(-3000.0, 3000.0)))
def test_geodetic_round_trip(p: np.ndarray) -> None:
    lat, lon, alt = enu_to_geodetic(p, ORIGIN)
    np.testing.assert_allclose(geodetic_to_enu(lat, lon, alt, ORIGIN), p, atol=1e-6)


def test_geodetic_known_answers() -> None:
    lat, lon, alt = enu_to_geodetic([0.0, 0.0, 0.0], ORIGIN)
    assert (lat, lon) == pytest.approx((ORIGIN.lat_deg, ORIGIN.lon_deg), abs=1e-12)
    assert alt == pytest.approx(ORIGIN.alt_m, abs=1e-6)
    # 111.2 km per degree of latitude (roughly); 100 m north is ~9.0e-4 deg.
    lat_n, lon_n, _ = enu_to_geodetic([0.0, 100.0, 0.0], ORIGIN)
    assert lat_n - ORIGIN.lat_deg == pytest.approx(100.0 / 111_190.0, rel=5e-3)
    assert lon_n == pytest.approx(ORIGIN.lon_deg, abs=1e-9)
    lat_e, lon_e, _ = enu_to_geodetic([100.0, 0.0, 0.0], ORIGIN)
    assert lon_e > ORIGIN.lon_deg and lat_e == pytest.approx(ORIGIN.lat_deg, abs=1e-6)


def test_geodetic_vectorised() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [100.0, -50.0, 10.0], [-20.0, 5.0, 30.0]])
    lat, lon, alt = enu_to_geodetic(pts, ORIGIN)
    assert np.shape(lat) == (3,)
    np.testing.assert_allclose(geodetic_to_enu(lat, lon, alt, ORIGIN), pts, atol=1e-6)


def test_global_relative_altitude_is_above_vehicle_origin() -> None:
    f = VehicleFrame((50.0, 0.0, 2.0), ORIGIN)
    lat, lon, rel = f.scenario_to_global_relative([50.0, 0.0, 12.0])
    assert rel == pytest.approx(10.0, abs=1e-3)
    assert lat == pytest.approx(enu_to_geodetic([50.0, 0.0, 12.0], ORIGIN)[0])
    with pytest.raises(ValueError, match="origin"):
        VehicleFrame((0.0, 0.0, 0.0)).scenario_to_global_relative([0.0, 0.0, 0.0])


@given(vec3, vec3)
def test_fast_path_matches_array_path(offset: np.ndarray, p: np.ndarray) -> None:
    f = VehicleFrame(tuple(offset))
    tp = (float(p[0]), float(p[1]), float(p[2]))
    np.testing.assert_array_equal(enu_to_ned_vec3(tp), enu_to_ned(p))
    np.testing.assert_array_equal(ned_to_enu_vec3(tp), ned_to_enu(p))
    np.testing.assert_allclose(f.scenario_to_local_ned_vec3(tp), f.scenario_to_local_ned(p), rtol=0, atol=1e-12)
