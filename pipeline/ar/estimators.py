"""Camera position (and heading / rotation) correction from 2D-3D correspondences.

Estimators (see ``docs/ar.md``):

* ``known-rotation``: rotation from compass + IMU trusted; linear least squares then
  Gauss-Newton/LM on pixel residuals (minimal: 2 points, 1 with a known camera height).
* ``4dof``: position + heading, gravity (tilt) from the IMU (minimal: 2 points).
* ``pnp``: full 6-DoF; OpenCV SQPnP plus the GPS/compass seed, refined by LM with the compass and
  IMU as soft priors (minimal: 3 points).
* ``paper``: the source paper's estimator (:mod:`pipeline.ar.paper`), a baseline only.
* ``auto``: picks one by the number and spread of correspondences and the sensor sigmas and
  says so in ``notes``.

Robust variants (``robust=True``): RANSAC (MSAC) on 3-point position+heading samples, then
Huber-weighted refinement and re-selection of inliers. Every result is gated: positive depths,
conditioning, reprojection RMS, and consistency with the GPS prior, compass and IMU tilt. A
result that fails a gate is a refusal with a reason, never a corrected position.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.ar.gating import LOO_MAX_POINTS, gate, loo_gate, priors_of
from pipeline.ar.linear import four_dof_linear_batch, known_rotation_position, ransac_four_dof, rz
from pipeline.ar.paper import paper_correction
from pipeline.ar.results import DOF_OF, MIN_POINTS, PoseEstimate, PoseProblem, refused
from pipeline.ar.solver import Refined, refine, reprojection

Method = Literal["auto", "paper", "known-rotation", "4dof", "pnp"]
METHODS: tuple[str, ...] = ("auto", "paper", "known-rotation", "4dof", "pnp")
_ORDER = {"known-rotation": 0, "4dof": 1, "pnp": 2}
# auto escalates only with enough redundancy to still catch an outlier (pnp on 4-5 points
# absorbs one: seen in the benchmark).
_ESCALATE_MIN = {"4dof": 3, "pnp": 6}
HUBER_K = 2.0  # Huber threshold, pixel sigmas (2D residual norm)


def estimate(
    problem: PoseProblem,
    method: Method = "auto",
    *,
    robust: bool | None = None,
    rng: np.random.Generator | None = None,
) -> PoseEstimate:
    """Correct the camera pose of ``problem`` with ``method``.

    Parameters
    ----------
    problem:
        Correspondences and sensor pose (ENU metres).
    method:
        One of :data:`METHODS`.
    robust:
        RANSAC + Huber; default: on when there are at least 5 correspondences (not for paper).
    rng:
        Random generator for RANSAC (seeded default: results are reproducible).

    Returns
    -------
    PoseEstimate
        Corrected pose with covariance, or a refusal with its reason.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    checked = _precheck(problem, method)
    if isinstance(checked, PoseEstimate):
        return checked
    valid, notes = checked
    if method == "auto":
        method, why = choose_method(problem, len(valid))
        notes.append(f"auto picked {method}: {why}")
        pre = _precheck(problem, method)
        if isinstance(pre, PoseEstimate):
            pre.notes = notes + pre.notes
            return pre
        auto = True
    else:
        auto = False
    if method == "paper":
        return _paper(problem, valid, notes)
    if robust is None:
        robust = len(valid) >= 5
    est = _solve(problem, method, valid, robust, rng, notes)
    if auto and est.refusal in ("poor fit", "sensor rotation too uncertain"):
        # The lower-DoF model does not explain the data (compass or tilt off): escalate.
        for nxt in ("4dof", "pnp"):
            if _ORDER[nxt] > _ORDER[method] and len(valid) >= _ESCALATE_MIN[nxt]:
                notes.append(f"{method} refused ({est.detail}); auto escalated to {nxt}")
                est = _solve(problem, nxt, valid, robust, rng, notes)
                method = nxt
                if est.refusal not in ("poor fit", "sensor rotation too uncertain"):
                    break
    return est


def choose_method(problem: PoseProblem, n: int) -> tuple[str, str]:
    """The estimator ``auto`` uses for ``n`` valid correspondences, and why."""
    spread = _bearing_spread_deg(problem)
    if problem.heading_sigma_deg <= 0.2 and problem.tilt_sigma_deg <= 0.2:
        return "known-rotation", (
            f"compass sigma {problem.heading_sigma_deg:g} deg and tilt sigma "
            f"{problem.tilt_sigma_deg:g} deg are trusted"
        )
    if n < 3:
        if problem.heading_sigma_deg <= 1.0:
            return "known-rotation", f"only {n} correspondences; compass trusted"
        return "4dof", f"only {n} correspondences; heading from compass prior and 2 points"
    if n >= 6 and spread >= 10.0 and problem.tilt_sigma_deg > 0.1:
        return "pnp", (
            f"{n} correspondences spanning {spread:.0f} deg: full rotation estimated, compass "
            f"(sigma {problem.heading_sigma_deg:g} deg) and IMU tilt "
            f"(sigma {problem.tilt_sigma_deg:g} deg) as priors"
        )
    return "4dof", (
        f"{n} correspondences spanning {spread:.0f} deg; heading sigma "
        f"{problem.heading_sigma_deg:g} deg estimated, tilt from the IMU "
        f"(sigma {problem.tilt_sigma_deg:g} deg)"
    )


def _bearing_spread_deg(problem: PoseProblem) -> float:
    xy = problem.intrinsics.normalize(problem.pixels)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) < 2:
        return 0.0
    ang = np.degrees(np.arctan(xy))
    return float(np.max(np.ptp(ang, axis=0)))


def _precheck(problem: PoseProblem, method: str) -> tuple[NDArray, list[str]] | PoseEstimate:
    notes: list[str] = []
    bad = ~np.all(np.isfinite(problem.pixels), axis=1)
    if np.any(bad):
        return refused(
            method,
            "invalid pixels",
            f"non-finite pixel coordinates at correspondences {np.flatnonzero(bad).tolist()}",
        )
    if not np.all(np.isfinite(problem.world)):
        return refused(method, "invalid pixels", "non-finite world coordinates")
    need = MIN_POINTS.get(method, 2)
    if method == "known-rotation" and problem.camera_up_m is not None:
        need = 1
    if method == "auto":
        need = 1 if problem.camera_up_m is not None else 2
    z = (problem.world - problem.C_gps) @ problem.R_sensor[2]
    front = z > 0
    if problem.n and not np.any(front):
        return refused(method, "points behind the camera", "every world point is behind the camera")
    if np.any(~front):
        notes.append(
            f"dropped correspondences behind the camera: {np.flatnonzero(~front).tolist()}"
        )
    valid = np.flatnonzero(front)
    if len(valid) < need:
        return refused(
            method,
            "underdetermined",
            f"{method} needs at least {need} correspondences in front of the camera, "
            f"got {len(valid)}",
            notes=notes,
        )
    P = problem.world[valid]
    if len(valid) >= 2:
        s = np.linalg.svd(P - P.mean(0), compute_uv=False)
        if s[0] < 1e-6:
            return refused(method, "degenerate geometry", "all world points coincide", notes=notes)
        if method in ("pnp", "4dof") and len(valid) >= 3 and s[1] < 1e-3 * s[0]:
            return refused(
                method,
                "degenerate geometry",
                f"world points are collinear (singular values {s.round(4).tolist()} m); "
                f"{method} cannot fix the rotation about that line",
                notes=notes,
            )
    return valid, notes


def _initial(problem: PoseProblem, method: str, P: NDArray, xy: NDArray) -> list[tuple]:
    """Starting poses (R, C) for the refinement."""
    f = problem.intrinsics.fx
    up = None if problem.camera_up_m is None else (problem.camera_up_m, problem.camera_up_sigma_m)
    C_kr = known_rotation_position(
        problem.R_sensor,
        P,
        xy,
        C0=problem.C_gps,
        camera_up=up,
        focal_px=f,
        sigma_px=problem.pixel_sigma_px,
    )
    seeds = [(problem.R_sensor, C_kr)]
    if method in ("4dof", "pnp") and len(P) >= 3:
        depth = np.maximum((P - problem.C_gps) @ problem.R_sensor[2], 1e-3)
        a, C, ok = four_dof_linear_batch(problem.R_sensor, P[None], xy[None], depth[None])
        if ok[0] and abs(a[0]) < np.radians(45.0):
            seeds.append((problem.R_sensor @ rz(float(a[0])).T, C[0]))
    if method == "pnp" and len(P) >= 4:
        seeds.extend(_opencv_seeds(problem, P, xy))
    return seeds


def _opencv_seeds(problem: PoseProblem, P: NDArray, xy: NDArray) -> list[tuple]:
    out = []
    obj = (P - problem.C_gps).reshape(-1, 1, 3)  # centred near the camera: better conditioned
    img = xy.reshape(-1, 1, 2)
    for flag in (cv2.SOLVEPNP_SQPNP,):
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, img, np.eye(3), None, flags=flag)
        except cv2.error:
            continue
        if ok:
            R, _ = cv2.Rodrigues(rvec)
            out.append((R, problem.C_gps - R.T @ tvec.reshape(3)))
    return out


def _opencv_ransac(problem: PoseProblem, valid: NDArray, xy_all: NDArray, thr_px: float):
    obj = (problem.world[valid] - problem.C_gps).reshape(-1, 1, 3)
    img = xy_all[valid].reshape(-1, 1, 2)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj,
            img,
            np.eye(3),
            None,
            iterationsCount=200,
            reprojectionError=thr_px / problem.intrinsics.fx,
            confidence=0.999,
            flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error:
        return None
    if not ok or inl is None:
        return None
    mask = np.zeros(len(valid), bool)
    mask[inl.reshape(-1)] = True
    R, _ = cv2.Rodrigues(rvec)
    return mask, (R, problem.C_gps - R.T @ tvec.reshape(3))


def _fit(problem, method, P, xy, huber: bool, seeds=None) -> Refined:
    intr = problem.intrinsics
    pri = priors_of(problem)
    cands = seeds if seeds is not None else _initial(problem, method, P, xy)
    if len(cands) > 1:
        # Refine only the seed with the lowest starting cost: one LM run keeps a solve fast.
        costs = []
        for R0, C0 in cands:
            r, z = reprojection(R0, C0, P, xy, intr.fx, intr.fy)
            e = np.linalg.norm(r, axis=1) / problem.pixel_sigma_px
            costs.append(np.sum(np.minimum(e, 10.0 * HUBER_K) ** 2) if np.all(z > 0) else np.inf)
        cands = [cands[int(np.argmin(costs))]]
    R0, C0 = cands[0]
    return refine(
        P,
        xy,
        intr.fx,
        intr.fy,
        R0,
        C0,
        dof=DOF_OF[method],
        sigma_px=problem.pixel_sigma_px,
        priors=pri,
        huber_k=HUBER_K if huber else None,
    )


# Unknowns of each model: 2 equations a correspondence minus these are the spare equations.
_UNKNOWNS = {"known-rotation": 3, "4dof": 4, "pnp": 6}


def _solve(
    problem: PoseProblem,
    method: str,
    valid: NDArray,
    robust: bool,
    rng: np.random.Generator | None,
    notes: list[str],
) -> PoseEstimate:
    """Fit ``method`` to the ``valid`` correspondences and gate the result.

    With ``robust`` and at least 5 correspondences: RANSAC consensus, Huber refinement with
    re-selection of inliers, then a plain least-squares fit on them (method ``"<method>+ransac"``).
    """
    xy_all = problem.intrinsics.normalize(problem.pixels)
    if robust and len(valid) >= 5:
        name = f"{method}+ransac"
        fitted = _robust_fit(problem, method, name, valid, xy_all, rng, notes)
        if isinstance(fitted, PoseEstimate):
            return fitted
        ref, use = fitted
    else:
        name = method
        use = valid
        ref = _fit(problem, method, problem.world[use], xy_all[use], False)
    return _gated(problem, method, name, ref, use, notes)


def _robust_fit(
    problem: PoseProblem,
    method: str,
    name: str,
    valid: NDArray,
    xy_all: NDArray,
    rng: np.random.Generator | None,
    notes: list[str],
) -> tuple[Refined, NDArray] | PoseEstimate:
    """RANSAC + Huber: the final fit and its inliers (indices into the problem), or the
    refusal when RANSAC finds no consistent subset. ``xy_all``: every pixel, normalised."""
    consensus = _consensus(problem, method, valid, xy_all, _ransac_threshold_px(problem), rng)
    if consensus is None:
        return refused(name, "poor fit", "RANSAC found no consistent subset", notes=notes)
    mask, seeds = consensus
    use, seeds = _huber_reselect(problem, method, valid, xy_all, valid[mask], seeds)
    ref = _fit(problem, method, problem.world[use], xy_all[use], False, seeds)
    n_out = len(valid) - len(use)
    if n_out:
        notes.append(f"{n_out} of {len(valid)} correspondences rejected as outliers")
    return ref, use


def _ransac_threshold_px(problem: PoseProblem) -> float:
    """RANSAC inlier threshold (px): 6 pixel sigmas, or wider when the IMU tilt is loose
    (the 4-DoF samples hold the tilt fixed, so a tilt error shows as a pixel offset)."""
    sig = problem.pixel_sigma_px
    fx = problem.intrinsics.fx
    return max(6.0 * sig, 3.0 * sig + 0.5 * fx * np.radians(problem.tilt_sigma_deg))


def _consensus(
    problem: PoseProblem,
    method: str,
    valid: NDArray,
    xy_all: NDArray,
    thr: float,
    rng: np.random.Generator | None,
) -> tuple[NDArray, list[tuple]] | None:
    """RANSAC inlier mask over ``valid`` and the seed pose for its refinement (None when the
    consensus is below the method's minimum + 1)."""
    intr = problem.intrinsics
    mask, a, C = ransac_four_dof(
        problem.R_sensor,
        problem.C_gps,
        problem.world[valid],
        xy_all[valid],
        intr.fx,
        intr.fy,
        thr,
        rng=rng,
    )
    if mask.sum() < MIN_POINTS[method] + 1:
        return None
    seeds = [(problem.R_sensor @ rz(a).T, C)]
    if method == "known-rotation":
        # The heading of the sample only served to find outliers; the rotation stays trusted.
        sel = valid[mask]
        seeds = [
            (
                problem.R_sensor,
                known_rotation_position(problem.R_sensor, problem.world[sel], xy_all[sel], C0=C),
            )
        ]
    if method == "pnp" and len(valid) >= 6:
        # Tilt may be off too: also sample full 6-DoF minimal poses, keep the larger consensus.
        alt = _opencv_ransac(problem, valid, xy_all, thr)
        if alt is not None and alt[0].sum() > mask.sum():
            mask, seeds = alt[0], [alt[1]]
    return mask, seeds


def _huber_reselect(
    problem: PoseProblem,
    method: str,
    valid: NDArray,
    xy_all: NDArray,
    use: NDArray,
    seeds: list[tuple],
) -> tuple[NDArray, list[tuple]]:
    """Up to 3 Huber fits, each re-selecting the inliers among all ``valid`` correspondences;
    returns the inliers and the last fit's pose as the seed of the final fit."""
    for _ in range(3):
        ref = _fit(problem, method, problem.world[use], xy_all[use], True, seeds)
        new = _inliers_of(problem, ref, valid, use, xy_all)
        seeds = [(ref.R, ref.C)]
        if len(new) < MIN_POINTS[method] or np.array_equal(new, use):
            break
        use = new
    return use, seeds


def _inliers_of(
    problem: PoseProblem, ref: Refined, valid: NDArray, use: NDArray, xy_all: NDArray
) -> NDArray:
    """The ``valid`` correspondences within 3.5 sigmas of ``ref`` (the larger of the pixel
    sigma and the robust spread of the current inliers ``use``); behind the camera: out."""
    intr = problem.intrinsics
    r, z = reprojection(ref.R, ref.C, problem.world[valid], xy_all[valid], intr.fx, intr.fy)
    e = np.linalg.norm(r, axis=1)
    e[~(z > 0)] = np.inf
    inl_e = e[np.isin(valid, use)]
    robust_sd = 1.4826 * np.median(inl_e) / 1.1774  # median of a 2D Rayleigh -> sigma
    t2 = max(3.5 * problem.pixel_sigma_px, 3.5 * robust_sd)
    return valid[e < t2]


def _gated(
    problem: PoseProblem,
    method: str,
    name: str,
    ref: Refined,
    use: NDArray,
    notes: list[str],
) -> PoseEstimate:
    """The gates of :func:`gate` (and leave-one-out on few points), plus a note when the
    correspondences leave fewer than 4 spare equations."""
    est = gate(problem, name, ref, use, notes)
    if est.ok and len(use) <= LOO_MAX_POINTS:
        est = loo_gate(problem, method, est, ref, use)
    spare = 2 * len(use) - _UNKNOWNS[method]
    if est.ok and spare < 4:
        est.notes.append(
            f"low redundancy: {len(use)} correspondences leave {spare} spare equations for "
            f"{method}; a wrong correspondence may go undetected"
        )
    return est


def _paper(problem: PoseProblem, valid: NDArray, notes: list[str]) -> PoseEstimate:
    res = paper_correction(
        problem.intrinsics,
        problem.R_sensor,
        problem.C_gps,
        problem.world[valid],
        problem.pixels[valid],
    )
    xy = problem.intrinsics.normalize(problem.pixels[valid])
    r, _ = reprojection(
        problem.R_sensor,
        res.position,
        problem.world[valid],
        xy,
        problem.intrinsics.fx,
        problem.intrinsics.fy,
    )
    notes.append("paper baseline: line-of-sight error is not recovered; no uncertainty")
    return PoseEstimate(
        method="paper",
        position_enu=res.position,
        correction_enu=res.correction,
        R=problem.R_sensor,
        heading_correction_deg=0.0,
        reprojection_rms_px=float(np.sqrt(np.mean(np.sum(r**2, axis=1)))),
        inliers=np.asarray(valid, np.int64),
        notes=notes,
    )
