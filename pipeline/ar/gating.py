"""Gates that turn a doubtful pose fit into a refusal with its reason.

Order: points in front; geometry (conditioning, information gain over GPS at unit variance);
reprojection RMS; IMU tilt and compass consistency; fit chi-square; gain over GPS with the
stated rotation uncertainty; GPS prior (Mahalanobis); and, for few points, leave-one-out
prediction.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from pipeline.ar.camera import heading_deg
from pipeline.ar.loo import leave_one_out
from pipeline.ar.results import DOF_OF, MIN_POINTS, PoseEstimate, PoseProblem, refused
from pipeline.ar.solver import Priors, Refined, consider_covariance

# chi-square(3) at 1 - 1e-4: a GPS fix further than this from the estimate is an outlier.
GPS_GATE_CHI2 = 21.108
RMS_GATE_SIGMAS = 4.0  # refuse a fit whose 2D reprojection RMS exceeds this many pixel sigmas
ANGLE_GATE_SIGMAS = 4.0
LOO_MAX_POINTS = 8  # leave-one-out outlier detection up to this many points
LOO_CHI2 = 13.816  # chi-square(2) at 1 - 1e-3
GAIN_FACTOR = 0.5  # a correction must at least halve the GPS horizontal sd


def priors_of(problem: PoseProblem) -> Priors:
    """Compass, IMU tilt and camera-height priors of ``problem`` for :func:`refine`."""
    return Priors(
        R_sensor=problem.R_sensor,
        heading_sigma_rad=np.radians(max(problem.heading_sigma_deg, 1e-3)),
        tilt_sigma_rad=np.radians(max(problem.tilt_sigma_deg, 1e-3)),
        camera_up_m=problem.camera_up_m,
        camera_up_sigma_m=problem.camera_up_sigma_m,
    )


def gate(problem: PoseProblem, name: str, ref: Refined, use: NDArray, notes) -> PoseEstimate:
    """The estimate of fit ``ref`` on correspondences ``use``, or a refusal saying why."""
    sig = problem.pixel_sigma_px
    intr = problem.intrinsics
    method = name.split("+")[0]
    rms = float(np.sqrt(np.mean(np.sum(ref.residuals_px**2, axis=1))))
    rot_sd = np.radians([problem.tilt_sigma_deg, problem.tilt_sigma_deg, problem.heading_sigma_deg])
    full, cost = consider_covariance(
        ref,
        problem.world[use],
        intr.fx,
        intr.fy,
        dof=DOF_OF[method],
        sigma_px=sig,
        rotation_sigma_rad=rot_sd,
    )
    cov = full[:3, :3]
    dh = (heading_deg(ref.R) - heading_deg(problem.R_sensor) + 180.0) % 360.0 - 180.0
    p = full.shape[0]
    hsd = float(np.degrees(np.sqrt(full[p - 1, p - 1]))) if p > 3 else None
    up_s, up_r = problem.R_sensor[:, 2], ref.R[:, 2]  # ENU up in camera coordinates
    tilt = float(np.degrees(np.arccos(np.clip(up_s @ up_r, -1.0, 1.0))))
    kw = dict(
        position_enu=ref.C,
        correction_enu=ref.C - problem.C_gps,
        R=ref.R,
        covariance_enu=cov,
        heading_correction_deg=dh,
        heading_sigma_deg=hsd,
        tilt_correction_deg=tilt,
        reprojection_rms_px=rms,
        inliers=np.asarray(use, np.int64),
        notes=notes,
    )
    why = _refusal(problem, name, ref, full, cost, rms, tilt, dh, hsd)
    if why is not None:
        return refused(name, *why, **kw)
    return PoseEstimate(method=name, **kw)


def _refusal(
    problem: PoseProblem,
    name: str,
    ref: Refined,
    full: NDArray,
    cost: float,
    rms: float,
    tilt: float,
    dh: float,
    hsd: float | None,
) -> tuple[str, str] | None:
    """The first gate fit ``ref`` fails, as (reason, detail), or None. ``full``: its
    covariance with the rotation's uncertainty considered, ``cost`` its chi-square; ``rms``
    px, ``tilt``/``dh``/``hsd`` degrees."""
    sig = problem.pixel_sigma_px
    method = name.split("+")[0]
    cov = full[:3, :3]
    if not ref.in_front:
        return "points behind the camera", "the solution puts points behind"
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    # Geometry alone (unit variance factor): a bad fit is reported as such further down.
    geo = ref.covariance / ref.variance_factor
    sd0 = np.sqrt(np.clip(np.diag(geo[:3, :3]), 0, None))
    if not np.all(np.isfinite(cov)) or ref.condition > 1e14 or no_gain(problem, geo):
        return (
            "degenerate geometry",
            f"the correspondences do not fix the position clearly better than GPS (sd ENU "
            f"{np.round(sd0, 2).tolist()} m, condition {ref.condition:.2g})",
        )
    if rms > RMS_GATE_SIGMAS * sig * np.sqrt(2.0):
        return (
            "poor fit",
            f"reprojection RMS {rms:.2f} px exceeds {RMS_GATE_SIGMAS:g} x the stated "
            f"{sig:g} px noise: wrong correspondences or a model that does not fit",
        )
    if method == "pnp" and tilt > ANGLE_GATE_SIGMAS * problem.tilt_sigma_deg + 0.5:
        return (
            "inconsistent with IMU tilt",
            f"tilt correction {tilt:.2f} deg vs IMU sigma {problem.tilt_sigma_deg:g} deg",
        )
    if hsd is not None and abs(dh) > ANGLE_GATE_SIGMAS * problem.heading_sigma_deg + 3 * hsd:
        return (
            "inconsistent with compass",
            f"heading correction {dh:.2f} deg vs compass sigma {problem.heading_sigma_deg:g} deg",
        )
    if ref.dof > 0 and cost > chi2.ppf(1.0 - 1e-4, ref.dof):
        return (
            "poor fit",
            f"fit cost {cost:.1f} exceeds the chi-square({ref.dof}) 1e-4 quantile: the "
            "correspondences disagree with each other or with the compass/IMU at the stated "
            "sigmas",
        )
    if no_gain(problem, cov):
        return (
            "sensor rotation too uncertain",
            f"with the stated compass/tilt sigmas ({problem.heading_sigma_deg:g} / "
            f"{problem.tilt_sigma_deg:g} deg) the {method} position is not clearly better than "
            f"GPS (sd ENU {np.round(sd, 2).tolist()} m); estimate the heading (4dof) or the "
            "rotation (pnp)",
        )
    d = ref.C - problem.C_gps
    S = (
        np.diag(
            [
                problem.horizontal_sigma_m**2,
                problem.horizontal_sigma_m**2,
                problem.vertical_sigma_m**2,
            ]
        )
        + cov
    )
    m2 = float(d @ np.linalg.solve(S, d))
    if m2 > GPS_GATE_CHI2:
        return (
            "inconsistent with GPS prior",
            f"correction {np.round(d, 2).tolist()} m is {np.sqrt(m2):.1f} sigma from the GPS fix",
        )
    return None


def no_gain(problem: PoseProblem, cov: NDArray) -> bool:
    """True when ``cov`` (ENU m^2) is not at least twice better than GPS horizontally (in sd)
    or is worse than GPS vertically: such a "correction" is noise, not information."""
    if not np.all(np.isfinite(cov)):
        return True
    h_sd = float(np.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])[-1], 0.0)))
    v_sd = float(np.sqrt(max(cov[2, 2], 0.0)))
    return h_sd > GAIN_FACTOR * problem.horizontal_sigma_m or v_sd > problem.vertical_sigma_m


def loo_gate(problem, method, est: PoseEstimate, ref: Refined, use: NDArray) -> PoseEstimate:
    """Refuse ``est`` when a correspondence disagrees with the others when left out."""
    intr = problem.intrinsics
    xy = intr.normalize(problem.pixels[use])
    d2 = leave_one_out(
        problem.world[use],
        xy,
        intr.fx,
        intr.fy,
        ref,
        dof=DOF_OF[method],
        sigma_px=problem.pixel_sigma_px,
        priors=priors_of(problem),
        min_points=MIN_POINTS[method],
    )
    bad = np.flatnonzero(d2 > LOO_CHI2)
    if len(bad):
        worst = int(use[bad[np.argmax(d2[bad])]])
        return refused(
            est.method,
            "poor fit",
            f"correspondence {worst} disagrees with the others when left out (prediction "
            f"chi-square {np.nanmax(d2):.1f} > {LOO_CHI2:.1f}); with {len(use)} points an outlier "
            "cannot be rejected, only detected",
            reprojection_rms_px=est.reprojection_rms_px,
            inliers=est.inliers,
            notes=est.notes,
        )
    if np.all(np.isnan(d2)):
        est.notes.append(
            f"{len(use)} correspondences: no redundancy to detect a wrong one; use more"
        )
    return est
