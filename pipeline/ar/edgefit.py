"""Point-to-edge pose step for silhouette ICP: residuals along each edge's image normal.

A silhouette edge sample constrains the pose only across the edge (it slides along it), so the
residual is ``n . (project(P) - t)`` in pixels, one equation per sample, plus the sensor priors
(compass heading, IMU tilt, optional camera height). Gauss-Newton with Huber weights on a
numerical Jacobian: the pose has at most 6 parameters, so a finite-difference Jacobian costs 7
projections of the samples. Same parameterisation as :mod:`pipeline.ar.solver`:
``X_c = R Exp(w)^T (P - C)``, ``w`` a world-frame rotation vector.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.ar.camera import Intrinsics, exp_so3
from pipeline.ar.masks import sample
from pipeline.ar.solver import Priors, log_so3

_ROT_COLS = {"position": [], "4dof": [2], "6dof": [0, 1, 2]}


def _prior_residuals(priors: Priors, cols: list[int], Rc: NDArray, Cc: NDArray) -> NDArray:
    """Whitened sensor-prior residuals: heading, tilt (free rotation components), camera up."""
    pri = []
    if priors.R_sensor is not None:
        w = -log_so3(priors.R_sensor.T @ Rc)  # Rc = R_sensor Exp(w)^T
        if 2 in cols and priors.heading_sigma_rad:
            pri.append(w[2] / priors.heading_sigma_rad)
        if 0 in cols and priors.tilt_sigma_rad:
            pri.extend([w[0] / priors.tilt_sigma_rad, w[1] / priors.tilt_sigma_rad])
    if priors.camera_up_m is not None:
        pri.append((Cc[2] - priors.camera_up_m) / priors.camera_up_sigma_m)
    return np.asarray(pri, float)


def _apply(R: NDArray, C: NDArray, x: NDArray, cols: list[int]) -> tuple[NDArray, NDArray]:
    w = np.zeros(3)
    w[cols] = x[3:]
    return R @ exp_so3(w).T, C + x[:3]


def edge_step(
    P: NDArray,
    target_px: NDArray,
    normal: NDArray,
    R: NDArray,
    C: NDArray,
    *,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    dof: str,
    sigma_px: float,
    priors: Priors,
    huber_k: float = 2.0,
    iterations: int = 5,
) -> tuple[NDArray, NDArray, NDArray]:
    """Pose minimising point-to-edge distances (and priors) from the pose ``(R, C)``.

    Parameters
    ----------
    P:
        (N, 3) edge sample points on the mesh, ENU metres.
    target_px, normal:
        (N, 2) matched observed edge pixels (ideal, undistorted) and the unit image normals
        along which the distance is measured.
    R, C:
        Starting world-to-camera rotation and centre (ENU m).
    dof:
        ``"position"``, ``"4dof"`` or ``"6dof"``.
    sigma_px:
        Pixel sigma of one edge distance; Huber threshold ``huber_k`` sigmas.

    Returns
    -------
    EdgeFit
        The new pose, the final point-to-edge residuals (N,) in pixels and the parameter
        covariance of the final (Huber-weighted, whitened) Jacobian: C (m) then the free
        rotation components (rad), scaled by the a-posteriori variance factor when above 1.
    """
    cols = _ROT_COLS[dof]
    npar = 3 + len(cols)
    R = np.asarray(R, float)
    C = np.asarray(C, float)

    def resid(Rc: NDArray, Cc: NDArray) -> tuple[NDArray, NDArray]:
        Xc = (P - Cc) @ Rc.T
        z = np.maximum(Xc[:, 2], 1e-6)
        uv = np.column_stack((fx * Xc[:, 0] / z + cx, fy * Xc[:, 1] / z + cy))
        e = np.einsum("ij,ij->i", uv - target_px, normal)
        return e, _prior_residuals(priors, cols, Rc, Cc)

    for it in range(iterations + 1):
        e, pr = resid(R, C)
        a = np.abs(e) / sigma_px
        wt = np.where(a > huber_k, huber_k / np.maximum(a, 1e-12), 1.0)
        sw = np.sqrt(wt) / sigma_px
        r0 = np.concatenate((e * sw, pr))
        J = np.empty((len(r0), npar))
        for j in range(npar):
            dx = np.zeros(npar)
            dx[j] = 1e-6
            e1, p1 = resid(*_apply(R, C, dx, cols))
            J[:, j] = (np.concatenate((e1 * sw, p1)) - r0) / 1e-6
        if it == iterations:
            break  # J is the Jacobian at the returned pose
        dx, *_ = np.linalg.lstsq(J, -r0, rcond=None)
        R, C = _apply(R, C, dx, cols)
    e, pr = resid(R, C)
    dof_res = max(len(e) + len(pr) - npar, 1)
    vf = float((np.sum(wt * (e / sigma_px) ** 2) + np.sum(pr**2)) / dof_res)
    try:
        cov = np.linalg.inv(J.T @ J) * max(vf, 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((npar, npar), np.inf)
    return EdgeFit(R, C, e, cov, vf)


@dataclass
class EdgeFit:
    """Output of :func:`edge_step` (see there)."""

    R: NDArray[np.float64]
    C: NDArray[np.float64]
    residuals_px: NDArray[np.float64]
    covariance: NDArray[np.float64]
    variance_factor: float


def field_step(
    P: NDArray,
    intrinsics: Intrinsics,
    R: NDArray,
    C: NDArray,
    sd: NDArray,
    grad: tuple[NDArray, NDArray],
    *,
    dof: str,
    sigma_px: float,
    priors: Priors,
    huber_k: float = 2.0,
    iterations: int = 10,
) -> tuple[NDArray, NDArray]:
    """Pose minimising the observed mask's signed distance at the projected edge points.

    The residual of edge point ``P_i`` (ENU m) is ``sd(project(P_i))``, pixels: its distance
    to the observed silhouette edge, re-evaluated at every Gauss-Newton step (no fixed
    correspondence, so the iteration does not crawl along a weakly constrained direction).
    ``grad`` is the (u, v) gradient of ``sd`` per pixel. Cauchy-weighted (scale ``huber_k``
    sigmas), with the sensor priors. Returns the new ``(R, C)``.
    """
    cols = _ROT_COLS[dof]
    npar = 3 + len(cols)
    R = np.asarray(R, float)
    C = np.asarray(C, float)
    fx = intrinsics.fx

    def project(Rc: NDArray, Cc: NDArray) -> NDArray:
        Xc = (P - Cc) @ Rc.T
        z = np.maximum(Xc[:, 2], 1e-6)
        return intrinsics.distort_normalized(Xc[:, :2] / z[:, None])

    def priors_res(Rc: NDArray, Cc: NDArray) -> NDArray:
        return _prior_residuals(priors, cols, Rc, Cc)

    eps = 1e-6
    for _ in range(iterations):
        uv = project(R, C)
        e = sample(sd, uv)
        g = np.column_stack((sample(grad[0], uv), sample(grad[1], uv)))
        ok = np.isfinite(e) & np.all(np.isfinite(g), axis=1)
        if ok.sum() < npar:
            break
        # Cauchy weights: an extra or missing blob far from the twin's edge stops pulling.
        a = np.abs(e) / (huber_k * sigma_px)
        wt = 1.0 / (1.0 + a**2)
        sw = np.where(ok, np.sqrt(wt) / sigma_px, 0.0)
        e = np.nan_to_num(e)
        g = np.nan_to_num(g)
        pr = priors_res(R, C)
        r0 = np.concatenate((e * sw, pr))
        J = np.empty((len(r0), npar))
        for j in range(npar):
            dx = np.zeros(npar)
            dx[j] = eps
            R1, C1 = _apply(R, C, dx, cols)
            duv = (project(R1, C1) - uv) / eps
            J[: len(e), j] = np.einsum("ij,ij->i", g, duv) * sw
            J[len(e) :, j] = (priors_res(R1, C1) - pr) / eps
        dx, *_ = np.linalg.lstsq(J, -r0, rcond=None)
        # The distance field is only piecewise linear: limit a step to about 20 px at 50 m.
        scale = min(1.0, 20.0 / max(np.linalg.norm(dx[:3]) * fx / 50.0, 1e-12))
        R, C = _apply(R, C, dx * scale, cols)
        if np.linalg.norm(dx[:3]) < 1e-4 and np.linalg.norm(dx[3:]) < 1e-6:
            break
    return R, C
