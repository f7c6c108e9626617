"""The source paper's GPS-disparity estimator, implemented literally as a baseline (eq. 11-19).

What it does: for each building point P of the twin, the pixel where the camera sees it (p) and
the pixel where the GPS pose predicts it (p_e = K R (P - C_e) / z) are both back-projected with
the SAME depth Z (eq. 11-12), in camera coordinates::

    P'   = Z K^-1 [p, 1]        P'_e = Z K^-1 [p_e, 1]

so ``P' - P'_e`` always has a zero third component (eq. 13 mixes a scalar and a vector; we
read it as this difference). The translation error of the GPS position is then taken as
``T_e = R^-1 (P'_e - P')`` (eq. 14-18; the sign follows the text, which disagrees with the
printed eq. 17-18) and averaged over the points (eq. 19); the corrected camera centre is
``C_e + mean(T_e)``.

Known flaws, kept on purpose: the error along each line of sight is never recovered (zero third
component), and the averaging of eq. 19 removes noise, not that bias, so the method stays metres
off. With the issue's example it gives ``T_e = (4.3334, -5.3082, -0.2105)`` for a true
correction of ``(5, -5, 0)`` (the paper's printed (4.4940, -5.6051, -0.0120) cannot come from
its own printed ``P' - P'_e`` by any rotation: their norms differ).

Depth: the paper uses ``Z = |P|`` with the true camera at the origin, i.e. the range from the
TRUE camera, which an app does not know. :func:`paper_correction` takes the depth explicitly;
by default it uses the range from the GPS position, the only one available in practice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.camera import Intrinsics, check_rotation


@dataclass(frozen=True)
class PaperResult:
    """Per-point intermediate values of the paper's estimator (ENU / camera frame, metres)."""

    predicted_px: NDArray[np.float64]  # p_e (N, 2): the twin point projected with the GPS pose
    disparity_cam: NDArray[np.float64]  # P' - P'_e (N, 3), camera frame, third component 0
    T_e: NDArray[np.float64]  # per-point translation error R^-1 (P'_e - P') (N, 3), ENU
    correction: NDArray[np.float64]  # mean of T_e (eq. 19), ENU
    position: NDArray[np.float64]  # C_e + correction, ENU


def paper_correction(
    intrinsics: Intrinsics,
    R: ArrayLike,
    C_gps: ArrayLike,
    world: ArrayLike,
    observed_px: ArrayLike,
    depth: ArrayLike | None = None,
) -> PaperResult:
    """Run the paper's estimator (eq. 11-19).

    Parameters
    ----------
    intrinsics:
        Camera intrinsics (pixels); distortion is removed from ``observed_px`` first.
    R:
        World(ENU)-to-camera rotation from the IMU/compass.
    C_gps:
        GPS-reported camera centre, ENU metres.
    world:
        Twin points P (N, 3), ENU metres.
    observed_px:
        Pixels (N, 2) where the camera sees the points.
    depth:
        Depth Z per point (N,) in metres for both back-projections; default ``|P - C_gps|``.
    """
    Rm = check_rotation(R)
    C_e = np.asarray(C_gps, float).reshape(3)
    P = np.asarray(world, float).reshape(-1, 3)
    K = intrinsics.K
    Xc_e = (P - C_e) @ Rm.T
    hom_e = Xc_e @ K.T
    p_e = hom_e[:, :2] / hom_e[:, 2:3]
    p = intrinsics.undistort_pixels(observed_px)
    Z = np.linalg.norm(P - C_e, axis=1) if depth is None else np.asarray(depth, float).reshape(-1)
    Kinv = np.linalg.inv(K)
    ones = np.ones((len(P), 1))
    P_obs = Z[:, None] * (np.hstack((p, ones)) @ Kinv.T)  # P'   (eq. 11)
    P_est = Z[:, None] * (np.hstack((p_e, ones)) @ Kinv.T)  # P'_e (eq. 12)
    disparity = P_obs - P_est
    T_e = (P_est - P_obs) @ Rm  # R^-1 (P'_e - P') for each row
    corr = T_e.mean(axis=0)
    return PaperResult(p_e, disparity, T_e, corr, C_e + corr)
