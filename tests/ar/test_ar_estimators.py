"""Pose-correction estimators: the issue's vectors, noisy scenes, outliers and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.ar.camera import Intrinsics, PinholeCamera, heading_deg, rotation_from_ypr
from pipeline.ar.estimators import choose_method, estimate
from pipeline.ar.results import PoseProblem

R_PAPER = np.array(
    [
        [0.6251356, -0.7805161, 0.0],
        [0.2267000, 0.1815699, -0.9568905],
        [0.7468685, 0.5981863, 0.2904489],
    ]
)
K_PAPER = Intrinsics(width=1100, height=720, fx=800, fy=800, cx=550, cy=360)
P4 = np.array([[21.6, 17.3, 8.4], [25, 10, 0], [18, 22, 15], [30, 15, 12]], float)
UV4_PRINTED = np.array(
    [[550.0, 360.0], [803.8611, 602.8272], [397.0588, 197.7746], [711.6861, 315.0683]]
)
INTR = Intrinsics(1920, 1080, 1500, 1500, 959.5, 539.5)


def _paper_problem(uv=None, **kw) -> PoseProblem:
    if uv is None:
        uv, _ = PinholeCamera(K_PAPER, R_PAPER, np.zeros(3)).project(P4)
    return PoseProblem(K_PAPER, uv, P4, R_PAPER, C_gps=[-5.0, 5.0, 0.0], **kw)


def test_issue_pixels_reproduced():
    uv, _ = PinholeCamera(K_PAPER, R_PAPER, np.zeros(3)).project(P4)
    np.testing.assert_allclose(uv, UV4_PRINTED, atol=1e-4)


@pytest.mark.parametrize("method", ["known-rotation", "4dof", "pnp", "auto"])
def test_issue_four_point_vector_exact(method):
    est = estimate(_paper_problem(heading_sigma_deg=2.0), method)
    assert est.ok, est.detail
    np.testing.assert_allclose(est.position_enu, [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(est.correction_enu, [5, -5, 0], atol=1e-6)
    assert est.reprojection_rms_px < 1e-6


def test_issue_vector_printed_pixels_known_rotation():
    # The printed pixels are rounded to 1e-4 px, which moves C by ~1.5e-6 m at 30 m depth.
    prob = _paper_problem(UV4_PRINTED, heading_sigma_deg=0.05, tilt_sigma_deg=0.05)
    est = estimate(prob, "known-rotation")
    np.testing.assert_allclose(est.correction_enu, [5, -5, 0], atol=5e-6)


def test_paper_method_stays_biased_on_the_example():
    est = estimate(_paper_problem(), "paper")
    assert est.ok and est.covariance_enu is None
    assert np.linalg.norm(est.position_enu[:2]) > 0.5  # metres off, as in the paper


def _scene(rng, n=10, heading_err=2.0, outliers=0.0, sigma=1.0, tilt_err=0.0, tilt_sigma=0.5):
    """Camera 1.5 m up looking at points 30-100 m away; returns (problem, true C)."""
    R_true = rotation_from_ypr(40.0, 2.0, 0.5)
    C_true = np.array([0.0, 0.0, 1.5])
    cam = PinholeCamera(INTR, R_true, C_true)
    depth = rng.uniform(30, 100, n)
    uv0 = np.column_stack((rng.uniform(100, 1820, n), rng.uniform(100, 700, n)))
    P = cam.back_project(uv0, depth)
    uv = cam.project(P)[0] + rng.normal(0, sigma, (n, 2))
    n_out = int(round(outliers * n))
    if n_out:
        bad = rng.choice(n, n_out, replace=False)
        uv[bad] += rng.uniform(40, 300, (n_out, 2)) * rng.choice([-1, 1], (n_out, 2))
    dp, dr = rng.normal(0.0, tilt_err, 2) if tilt_err else (0.0, 0.0)
    R_sensor = rotation_from_ypr(40.0 + heading_err, 2.0 + dp, 0.5 + dr)
    C_gps = C_true + np.array([4.0, -3.0, 1.0])
    prob = PoseProblem(
        INTR,
        uv,
        P,
        R_sensor,
        C_gps=C_gps,
        heading_sigma_deg=3.0,
        tilt_sigma_deg=tilt_sigma,
        horizontal_sigma_m=4.0,
        vertical_sigma_m=2.0,
    )
    return prob, C_true, R_true


@pytest.mark.parametrize("method", ["4dof", "pnp", "auto"])
def test_noisy_scene_recovers_position_and_heading(method):
    prob, C_true, R_true = _scene(np.random.default_rng(1), n=12)
    est = estimate(prob, method)
    assert est.ok, est.detail
    err = np.linalg.norm(est.position_enu[:2] - C_true[:2])
    # 3 sigma of the estimator's own horizontal uncertainty, and a sanity bound.
    assert err < 3 * est.horizontal_sigma_m + 1e-3
    assert err < 0.5
    assert est.heading_correction_deg == pytest.approx(
        heading_deg(R_true) - heading_deg(prob.R_sensor), abs=0.1
    )
    assert est.heading_correction_deg == pytest.approx(-2.0, abs=0.1)


def test_known_rotation_with_wrong_compass_is_refused_not_wrong():
    prob, _, _ = _scene(np.random.default_rng(2), n=12, heading_err=3.0)
    est = estimate(prob, "known-rotation", robust=False)
    assert est.refusal in ("poor fit", "sensor rotation too uncertain")
    assert est.position_enu is None and est.correction_enu is None


def test_outliers_rejected_by_ransac():
    prob, C_true, _ = _scene(np.random.default_rng(3), n=30, outliers=0.2)
    est = estimate(prob, "4dof")
    assert est.ok and est.method == "4dof+ransac"
    assert len(est.inliers) == 24
    assert np.linalg.norm(est.position_enu[:2] - C_true[:2]) < 0.3
    plain = estimate(prob, "4dof", robust=False)
    assert plain.refusal is not None  # least squares on outliers: refused, not confident


@pytest.mark.parametrize(
    ("method", "tilt_err", "tilt_sigma"),
    [("4dof", 0.0, 0.01), ("pnp", 0.5, 0.5), ("4dof", 0.1, 0.1)],
)
def test_covariance_is_calibrated_roughly(method, tilt_err, tilt_sigma):
    rng = np.random.default_rng(4)
    z2 = []
    for _ in range(40):
        prob, C_true, _ = _scene(rng, n=10, tilt_err=tilt_err, tilt_sigma=tilt_sigma)
        est = estimate(prob, method, robust=False)
        assert est.ok, est.detail
        d = est.position_enu - C_true
        z2.append(d @ np.linalg.solve(est.covariance_enu, d))
    # Mean of a chi-square(3) is 3; accept a factor 2 either way over 40 trials.
    assert 1.5 < np.mean(z2) < 6.0


def test_gps_gate():
    prob, _, _ = _scene(np.random.default_rng(5), n=12)
    far = PoseProblem(
        prob.intrinsics,
        prob.pixels,
        prob.world,
        prob.R_sensor,
        C_gps=prob.C_gps + [40.0, 0, 0],
        heading_sigma_deg=3.0,
        tilt_sigma_deg=0.5,
        horizontal_sigma_m=4.0,
    )
    est = estimate(far, "4dof")
    assert est.refusal == "inconsistent with GPS prior"


def test_tilt_gate_for_pnp():
    prob, _, _ = _scene(np.random.default_rng(6), n=12)
    wrong_tilt = PoseProblem(
        prob.intrinsics,
        prob.pixels,
        prob.world,
        rotation_from_ypr(42.0, 6.0, 0.5),
        C_gps=prob.C_gps,
        heading_sigma_deg=3.0,
        tilt_sigma_deg=0.2,
        horizontal_sigma_m=4.0,
    )
    est = estimate(wrong_tilt, "pnp")
    assert est.refusal == "inconsistent with IMU tilt"


def test_one_point_with_known_camera_height():
    R = rotation_from_ypr(10, 0, 0)
    cam = PinholeCamera(INTR, R, [0.0, 0.0, 1.5])
    P = cam.back_project([[800.0, 400.0]], [50.0])
    uv = cam.project(P)[0]
    prob = PoseProblem(
        INTR,
        uv,
        P,
        R,
        C_gps=[3, 3, 0],
        camera_up_m=1.5,
        heading_sigma_deg=0.05,
        tilt_sigma_deg=0.05,
    )
    est = estimate(prob, "known-rotation")
    assert est.ok, est.detail
    np.testing.assert_allclose(est.position_enu, [0, 0, 1.5], atol=1e-6)
    # The same point with a 5 degree compass: the rotation, not the pixel, limits the answer.
    loose = PoseProblem(INTR, uv, P, R, C_gps=[3, 3, 0], camera_up_m=1.5, heading_sigma_deg=5.0)
    assert estimate(loose, "known-rotation").refusal == "sensor rotation too uncertain"
    no_h = PoseProblem(INTR, prob.pixels, P, R, C_gps=[3, 3, 0])
    assert estimate(no_h, "known-rotation").refusal == "underdetermined"


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(("method", "n"), [("pnp", 2), ("4dof", 1), ("known-rotation", 1)])
def test_too_few_correspondences(method, n):
    prob = _paper_problem()
    small = PoseProblem(K_PAPER, prob.pixels[:n], P4[:n], R_PAPER, C_gps=[-5, 5, 0])
    est = estimate(small, method)
    assert est.refusal == "underdetermined"
    assert est.position_enu is None


def test_nan_pixel_refused():
    uv = UV4_PRINTED.copy()
    uv[2, 0] = np.nan
    est = estimate(_paper_problem(uv), "auto")
    assert est.refusal == "invalid pixels" and "[2]" in est.detail


def test_points_behind_camera_refused():
    prob = _paper_problem()
    behind = PoseProblem(K_PAPER, prob.pixels, -P4, R_PAPER, C_gps=[0, 0, 0])
    assert estimate(behind, "known-rotation").refusal == "points behind the camera"


@pytest.mark.parametrize("method", ["pnp", "4dof"])
def test_collinear_points_refused(method):
    R = rotation_from_ypr(0, 0, 0)
    cam = PinholeCamera(INTR, R, np.zeros(3))
    P = np.column_stack((np.linspace(-5, 5, 6), np.full(6, 40.0), np.full(6, 3.0)))
    prob = PoseProblem(INTR, cam.project(P)[0], P, R, C_gps=[2, 2, 0])
    est = estimate(prob, method)
    assert est.refusal == "degenerate geometry" and "collinear" in est.detail


def test_auto_says_what_it_picked():
    prob, _, _ = _scene(np.random.default_rng(7), n=10)
    est = estimate(prob, "auto")
    assert any(n.startswith("auto picked") for n in est.notes)
    trusted = PoseProblem(
        prob.intrinsics,
        prob.pixels,
        prob.world,
        prob.R_sensor,
        heading_sigma_deg=0.1,
        tilt_sigma_deg=0.1,
    )
    assert choose_method(trusted, 10)[0] == "known-rotation"


def test_pixel_jacobian_matches_finite_differences():
    from pipeline.ar.camera import exp_so3
    from pipeline.ar.solver import pixel_jacobian, reprojection

    prob, _, _ = _scene(np.random.default_rng(8), n=6)
    xy = prob.intrinsics.normalize(prob.pixels)
    f = prob.intrinsics.fx
    J = pixel_jacobian(prob.R_sensor, prob.C_gps, prob.world, f, f, 1.0)
    r0, _ = reprojection(prob.R_sensor, prob.C_gps, prob.world, xy, f, f)
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-7
        r1, _ = reprojection(
            prob.R_sensor @ exp_so3(d[3:]).T, prob.C_gps + d[:3], prob.world, xy, f, f
        )
        num = (r1 - r0).reshape(-1) / 1e-7
        np.testing.assert_allclose(num, J[:, k], rtol=1e-4, atol=1e-3 * np.max(np.abs(J[:, k])))


@pytest.mark.parametrize("method", ["known-rotation", "4dof"])
def test_minimal_two_points(method):
    R_true = rotation_from_ypr(30.0, 3.0, 0.0)
    C_true = np.array([0.0, 0.0, 1.5])
    cam = PinholeCamera(INTR, R_true, C_true)
    # Two points wide apart in the image: with 4dof the position along the circle through
    # them that sees them at the observed angle is otherwise only fixed by the compass.
    P = cam.back_project([[100.0, 900.0], [1800.0, 100.0]], [40.0, 70.0])
    heading_err = 0.0
    prob = PoseProblem(
        INTR,
        cam.project(P)[0],
        P,
        rotation_from_ypr(30.0 + heading_err, 3.0, 0.0),
        C_gps=C_true + [3.0, -2.0, 0.5],
        heading_sigma_deg=0.02 if method == "known-rotation" else 2.0,
        tilt_sigma_deg=0.02,
    )
    est = estimate(prob, method)
    assert est.ok, est.detail
    np.testing.assert_allclose(est.position_enu, C_true, atol=1e-6)


def test_absorbed_outlier_among_few_points_is_detected():
    # 4 points, one 22 px off: the fit absorbs it (RMS and chi-square pass); leaving each
    # point out and predicting it exposes the inconsistency.
    prob, _, _ = _scene(np.random.default_rng(7), n=4, heading_err=2.0)
    px = prob.pixels.copy()
    px[1] += [20.0, -10.0]
    bad = PoseProblem(
        prob.intrinsics,
        px,
        prob.world,
        prob.R_sensor,
        C_gps=prob.C_gps,
        heading_sigma_deg=3.0,
        tilt_sigma_deg=0.5,
        horizontal_sigma_m=4.0,
    )
    for method in ("4dof", "pnp"):
        est = estimate(bad, method, robust=False)
        assert est.refusal == "poor fit" and "disagrees" in est.detail, (method, est)
        assert est.position_enu is None
    assert estimate(prob, "4dof", robust=False).ok  # the same points without the outlier
