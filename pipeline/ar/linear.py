"""Closed-form (linear least squares) pose solvers and RANSAC on minimal samples.

Known rotation: each correspondence gives two equations linear in the camera centre C,
``(r1 - x r3).(P - C) = 0`` and ``(r2 - y r3).(P - C) = 0`` with ``(x, y)`` the normalised
image coordinates and ``r_i`` the rows of R. Dividing each by the depth ``z = r3.(P - C)``
turns its residual into the normalised reprojection error, so the system is reweighted by the
depth of the previous solution (two passes suffice).

Position + heading (gravity known): with ``R(a) = R0 Rz(a)^T`` and ``t = Rz(a)^T C`` the
equations are linear in ``(cos a, sin a, t)``: 5 unknowns, so 3 correspondences give a linear
solution (the unit-norm constraint on (cos a, sin a) is applied afterwards). Vectorised over
many samples for RANSAC.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def _rows(R: NDArray, xy: NDArray) -> tuple[NDArray, NDArray]:
    a1 = R[0][None, :] - xy[:, 0:1] * R[2][None, :]
    a2 = R[1][None, :] - xy[:, 1:2] * R[2][None, :]
    return a1, a2


def known_rotation_position(
    R: NDArray,
    P: NDArray,
    xy: NDArray,
    *,
    C0: NDArray | None = None,
    passes: int = 2,
    camera_up: tuple[float, float] | None = None,
    focal_px: float = 1.0,
    sigma_px: float = 1.0,
) -> NDArray[np.float64]:
    """Camera centre (ENU m) from known R by depth-reweighted linear least squares.

    Parameters
    ----------
    R:
        World-to-camera rotation.
    P, xy:
        World points (N, 3) ENU m and normalised image coordinates (N, 2).
    C0:
        Starting centre for the first depth weights (default: unweighted first pass).
    camera_up:
        Optional ``(up_m, sigma_m)`` known camera height (ENU z); its row is weighted against
        pixel rows of weight ``focal_px / sigma_px`` per normalised unit.
    """
    a1, a2 = _rows(R, xy)
    A = np.vstack((a1, a2))
    b = np.concatenate((np.sum(a1 * P, 1), np.sum(a2 * P, 1)))
    C = None if C0 is None else np.asarray(C0, float)
    for _ in range(passes + (C is None)):
        if C is None:
            wz = np.ones(len(P))
        else:
            z = (P - C) @ R[2]
            wz = 1.0 / np.maximum(np.abs(z), 1e-6)
        w = np.concatenate((wz, wz)) * focal_px / sigma_px
        Aw, bw = A * w[:, None], b * w
        if camera_up is not None:
            up, s = camera_up
            Aw = np.vstack((Aw, [0.0, 0.0, 1.0 / s]))
            bw = np.append(bw, up / s)
        C = np.linalg.lstsq(Aw, bw, rcond=None)[0]
    return C


def four_dof_linear_batch(
    R0: NDArray, P: NDArray, xy: NDArray, depth: NDArray
) -> tuple[NDArray, NDArray, NDArray]:
    """Heading change and centre from samples of >= 3 correspondences, vectorised.

    Parameters
    ----------
    R0:
        Sensor world-to-camera rotation (gravity trusted).
    P, xy, depth:
        Arrays (H, m, 3), (H, m, 2), (H, m): H samples of m points, with approximate depths
        for the weights.

    Returns
    -------
    alpha, C, ok:
        Heading rotation (H,) radians about ENU up (``R = R0 Rz(alpha)^T``), centres (H, 3) and
        a mask of well-conditioned samples.
    """
    r1, r2, r3 = R0
    x, y = xy[..., 0:1], xy[..., 1:2]
    a = np.concatenate((r1 - x * r3, r2 - y * r3), axis=1)  # (H, 2m, 3)
    Pp = np.concatenate((P, P), axis=1)
    w = np.concatenate((1.0 / depth, 1.0 / depth), axis=1)[..., None]
    cols = np.stack(
        (
            a[..., 0] * Pp[..., 0] + a[..., 1] * Pp[..., 1],
            a[..., 0] * Pp[..., 1] - a[..., 1] * Pp[..., 0],
            -a[..., 0],
            -a[..., 1],
            -a[..., 2],
        ),
        axis=-1,
    )
    b = -(a[..., 2] * Pp[..., 2])
    A = cols * w
    bw = b * w[..., 0]
    N = np.einsum("hki,hkj->hij", A, A)
    g = np.einsum("hki,hk->hi", A, bw)
    scale = np.trace(N, axis1=1, axis2=2)[:, None, None]
    ev = np.linalg.eigvalsh(N)
    ok = ev[:, 0] > 1e-12 * ev[:, -1]
    sol = np.linalg.solve(N + 1e-14 * scale * np.eye(5), g[..., None])[..., 0]
    alpha = np.arctan2(sol[:, 1], sol[:, 0])
    ca, sa = np.cos(alpha), np.sin(alpha)
    t = sol[:, 2:5]
    # C = Rz(alpha) t
    C = np.stack((ca * t[:, 0] - sa * t[:, 1], sa * t[:, 0] + ca * t[:, 1], t[:, 2]), axis=-1)
    return alpha, C, ok


def rz(alpha: float) -> NDArray[np.float64]:
    """Rotation about ENU up by ``alpha`` radians (counter-clockwise seen from above)."""
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ransac_four_dof(
    R0: NDArray,
    C0: NDArray,
    P: NDArray,
    xy: NDArray,
    fx: float,
    fy: float,
    threshold_px: float,
    *,
    n_samples: int = 128,
    rng: np.random.Generator | None = None,
) -> tuple[NDArray[np.bool_], float, NDArray]:
    """RANSAC (MSAC scoring) over 3-point position+heading hypotheses.

    Returns
    -------
    inliers, alpha, C:
        Inlier mask of the best hypothesis, its heading rotation (radians) and centre (ENU m).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    n = len(P)
    if n < 4:
        return np.ones(n, bool), 0.0, np.asarray(C0, float)
    idx = np.argsort(rng.random((n_samples, n)), axis=1)[:, :3]
    depth0 = np.maximum((P - C0) @ R0[2], 1e-3)
    alpha, C, ok = four_dof_linear_batch(R0, P[idx], xy[idx], depth0[idx])
    # Project all points under all hypotheses: R_h = R0 Rz(alpha_h)^T.
    ca, sa = np.cos(alpha), np.sin(alpha)
    v = P[None, :, :] - C[:, None, :]  # (H, n, 3)
    q = np.stack(
        (
            ca[:, None] * v[..., 0] + sa[:, None] * v[..., 1],
            -sa[:, None] * v[..., 0] + ca[:, None] * v[..., 1],
            v[..., 2],
        ),
        axis=-1,
    )
    Xc = q @ R0.T
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        du = fx * (Xc[..., 0] / z - xy[None, :, 0])
        dv = fy * (Xc[..., 1] / z - xy[None, :, 1])
    e2 = du**2 + dv**2
    e2 = np.where((z > 0) & np.isfinite(e2), e2, np.inf)
    t2 = threshold_px**2
    score = np.sum(np.minimum(e2, t2), axis=1)
    score[~ok] = np.inf
    best = int(np.argmin(score))
    return e2[best] < t2, float(alpha[best]), C[best]
