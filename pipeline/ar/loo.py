"""Leave-one-out consistency of a pose fit with few correspondences.

With little redundancy (e.g. 4 correspondences for 6 unknowns) a gross outlier is absorbed by
the fit and hides in small residuals. Refitting without each point in turn and predicting it
exposes it: the predicted residual ``r_i`` of point i under the pose fitted without it has
covariance ``sigma^2 I + J_i Cov_(-i) J_i^T``; its squared Mahalanobis norm is chi-square(2)
for a consistent point.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.ar.solver import _ROT_COLS, Dof, Priors, Refined, pixel_jacobian, refine, reprojection


def leave_one_out(
    P: NDArray,
    xy: NDArray,
    fx: float,
    fy: float,
    ref: Refined,
    *,
    dof: Dof,
    sigma_px: float,
    priors: Priors,
    min_points: int,
) -> NDArray[np.float64]:
    """Squared standardised prediction residual (chi-square(2) if consistent) per point.

    Points whose removal leaves fewer than ``min_points`` get NaN.
    """
    n = len(P)
    out = np.full(n, np.nan)
    if n - 1 < min_points:
        return out
    cols = [0, 1, 2] + [3 + k for k in _ROT_COLS[dof]]
    for i in range(n):
        keep = np.arange(n) != i
        r_i = refine(
            P[keep],
            xy[keep],
            fx,
            fy,
            ref.R,
            ref.C,
            dof=dof,
            sigma_px=sigma_px,
            priors=priors,
            max_iter=15,
        )
        if not np.all(np.isfinite(r_i.covariance)):
            out[i] = np.inf
            continue
        res, z = reprojection(r_i.R, r_i.C, P[i : i + 1], xy[i : i + 1], fx, fy)
        if not z[0] > 0:
            out[i] = np.inf
            continue
        J = pixel_jacobian(r_i.R, r_i.C, P[i : i + 1], fx, fy, 1.0)[:, cols]
        S = sigma_px**2 * np.eye(2) + J @ r_i.covariance @ J.T
        out[i] = float(res[0] @ np.linalg.solve(S, res[0]))
    return out
