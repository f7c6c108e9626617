"""Frames (geodetic/ECEF/ENU/working CRS, geoid) and the camera model."""

from __future__ import annotations

import struct

import numpy as np
import pyproj
import pytest

from pipeline.ar.camera import (
    Intrinsics,
    PinholeCamera,
    check_rotation,
    heading_deg,
    rotation_from_ypr,
    ypr_from_rotation,
)
from pipeline.ar.frames import GeoidGrid, LocalENU, check_lon_lat, ellipsoidal_height
from pipeline.ar.paper import paper_correction
from pipeline.errors import UserInputError

R_PAPER = np.array(
    [
        [0.6251356, -0.7805161, 0.0],
        [0.2267000, 0.1815699, -0.9568905],
        [0.7468685, 0.5981863, 0.2904489],
    ]
)
K_PAPER = Intrinsics(width=1100, height=720, fx=800, fy=800, cx=550, cy=360)


@pytest.fixture()
def gtx(tmp_path):
    """A constant 47.5 m geoid over lon 5..9, lat 45..49 in the GTX format."""
    path = tmp_path / "geoid.gtx"
    hdr = struct.pack(">4d2i", 45.0, 5.0, 1.0, 1.0, 5, 5)
    path.write_bytes(hdr + np.full((5, 5), 47.5, ">f4").tobytes())
    return path


def test_enu_matches_proj_topocentric():
    enu = LocalENU(10.0, 50.0, 100.0)
    lon, lat, h = np.array([10.001, 9.99]), np.array([50.001, 50.02]), np.array([110.0, 80.0])
    got = enu.from_geodetic(lon, lat, h)
    topo = pyproj.Transformer.from_pipeline(
        "+proj=topocentric +ellps=WGS84 +lon_0=10 +lat_0=50 +h_0=100"
    )
    ecef = pyproj.Transformer.from_crs(4979, 4978, always_xy=True).transform(lon, lat, h)
    ref = np.column_stack(topo.transform(*ecef))
    np.testing.assert_allclose(got, ref, atol=1e-6)
    np.testing.assert_allclose(enu.to_geodetic(got), np.column_stack((lon, lat, h)), atol=1e-9)
    # North of the origin is +y, east is +x, above is +z.
    assert got[0, 0] > 70 and got[0, 1] > 110 and abs(got[0, 2] - 10) < 0.01


def test_working_crs_roundtrip_and_origin():
    enu = LocalENU(9.0, 50.0, 0.0)  # lon 9 is the UTM 32N central meridian
    x, y = pyproj.Transformer.from_crs(4326, 32632, always_xy=True).transform(9.0, 50.0)
    np.testing.assert_allclose(enu.from_crs(x, y, 12.0, "EPSG:32632"), [0, 0, 12.0], atol=1e-6)
    pts = enu.from_crs([x + 100.0, x], [y, y + 50.0], [0.0, 5.0], "EPSG:32632")
    back = enu.to_crs(pts, "EPSG:32632")
    np.testing.assert_allclose(back, [[x + 100.0, y, 0.0], [x, y + 50.0, 5.0]], atol=1e-6)


def test_geoid_grid_orthometric_to_ellipsoidal(gtx):
    g = GeoidGrid(gtx)
    assert g.to_ellipsoidal(7.0, 47.0, 100.0) == pytest.approx(147.5, abs=1e-4)
    assert g.to_orthometric(7.0, 47.0, 147.5) == pytest.approx(100.0, abs=1e-4)
    h = ellipsoidal_height(7.0, 47.0, 100.0, "orthometric", g)
    assert h == pytest.approx(147.5, abs=1e-4)
    with pytest.raises(UserInputError, match="coverage"):
        g.to_ellipsoidal(20.0, 47.0, 100.0)


def test_orthometric_without_geoid_refused_with_howto(tmp_path):
    with pytest.raises(UserInputError, match="proj-data"):
        ellipsoidal_height(7.0, 47.0, 100.0, "orthometric", None)
    with pytest.raises(UserInputError, match="egm96_15.gtx"):
        GeoidGrid(tmp_path / "missing.gtx")
    assert ellipsoidal_height(7.0, 47.0, 100.0, "ellipsoid") == 100.0


def test_swapped_lat_lon_refused():
    with pytest.raises(UserInputError, match="swapped"):
        check_lon_lat(48.1, 120.3)  # lon given as lat
    check_lon_lat(120.3, 48.1)


@pytest.mark.parametrize(
    ("ypr", "forward", "right"),
    [
        ((0, 0, 0), (0, 1, 0), (1, 0, 0)),  # level, looking north
        ((90, 0, 0), (1, 0, 0), (0, -1, 0)),  # heading east
        ((180, 0, 0), (0, -1, 0), (-1, 0, 0)),
        ((0, 30, 0), (0, np.cos(np.pi / 6), 0.5), (1, 0, 0)),  # pitch up
        ((0, 0, 30), (0, 1, 0), (np.cos(np.pi / 6), 0, -0.5)),  # roll: right side down
    ],
)
def test_ypr_convention(ypr, forward, right):
    R = rotation_from_ypr(*ypr)
    np.testing.assert_allclose(R[2], forward, atol=1e-12)
    np.testing.assert_allclose(R[0], right, atol=1e-12)
    np.testing.assert_allclose(np.cross(R[2], R[0]), R[1], atol=1e-12)  # y = z x x (down)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ypr_roundtrip_and_paper_rotation():
    for ypr in [(12.0, -7.0, 3.0), (271.0, 40.0, -20.0), (359.0, 0.5, 0.0)]:
        np.testing.assert_allclose(ypr_from_rotation(rotation_from_ypr(*ypr)), ypr, atol=1e-9)
    yaw, pitch, roll = ypr_from_rotation(R_PAPER)
    np.testing.assert_allclose(rotation_from_ypr(yaw, pitch, roll), R_PAPER, atol=1e-6)
    assert heading_deg(R_PAPER) == pytest.approx(yaw, abs=1e-6)
    assert pitch == pytest.approx(np.degrees(np.arcsin(0.2904489)), abs=1e-4)


def test_non_orthonormal_and_reflection_refused():
    with pytest.raises(UserInputError, match="not orthonormal"):
        check_rotation(R_PAPER * 1.01)
    with pytest.raises(UserInputError, match="determinant"):
        check_rotation(R_PAPER * np.array([[1], [-1], [1]]))
    with pytest.raises(UserInputError, match="3x3"):
        check_rotation(np.eye(2))
    with pytest.raises(UserInputError, match="non-finite"):
        check_rotation(np.full((3, 3), np.nan))


def test_projection_backprojection_with_distortion():
    intr = Intrinsics(1920, 1080, 1500, 1500, 960, 540, (-0.1, 0.02, 0.001, -0.0005, 0.0))
    cam = PinholeCamera(intr, rotation_from_ypr(30, 5, 2), np.array([1.0, 2.0, 1.5]))
    rng = np.random.default_rng(0)
    P = cam.C + 40 * cam.R[2] + rng.uniform(-10, 10, (20, 3))
    uv, z = cam.project(P)
    assert np.all(z > 0)
    back = cam.back_project(uv, z)
    np.testing.assert_allclose(back, P, atol=1e-6)
    # Behind the camera: NaN pixel, negative depth.
    uv_b, z_b = cam.project(cam.C - 10 * cam.R[2])
    assert z_b[0] < 0 and np.all(np.isnan(uv_b))


def test_paper_example_exact():
    P = np.array([[21.6, 17.3, 8.4]])
    cam = PinholeCamera(K_PAPER, R_PAPER, np.zeros(3))
    p, _ = cam.project(P)
    np.testing.assert_allclose(p, [[550.0, 360.0]], atol=1e-4)
    res = paper_correction(K_PAPER, R_PAPER, [-5.0, 5.0, 0.0], P, p, depth=[np.linalg.norm(P)])
    np.testing.assert_allclose(res.predicted_px, [[739.5421, 366.0855]], atol=1e-4)
    np.testing.assert_allclose(res.disparity_cam, [[-6.8521, -0.2200, 0.0]], atol=1e-4)
    np.testing.assert_allclose(res.T_e, [[4.3334, -5.3082, -0.2105]], atol=1e-4)
    assert res.disparity_cam[0, 2] == 0.0  # the line-of-sight error is never recovered
    np.testing.assert_allclose(res.position, [-0.6666, -0.3082, -0.2105], atol=1e-3)
