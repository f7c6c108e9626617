"""Levenberg-Marquardt on pixel residuals for a camera pose in ENU, with optional priors.

Pose parameterisation (shared by every estimator)::

    X_c = R (P - C),   R <- R Exp(dw)^T,   C <- C + dC

``dw`` is a rotation vector in the WORLD (ENU) frame, so its z component is a change of heading
about the up axis (counter-clockwise seen from above: the compass heading decreases) and its x,
y components are changes of tilt. ``dof`` picks the free parameters: ``"position"`` (C, rotation
trusted), ``"4dof"`` (C and heading; gravity from the IMU), ``"6dof"`` (C and full rotation).

Residuals are whitened: pixel residuals / ``sigma_px`` (times sqrt of the Huber weight), and
optional prior residuals: heading and tilt relative to the sensor rotation, each divided by its
sigma (radians), and a known camera height. The covariance of the parameters is the inverse of
J^T J of the final whitened Jacobian, scaled by the a-posteriori variance factor when it exceeds 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.ar.camera import exp_so3

Dof = Literal["position", "4dof", "6dof"]
_ROT_COLS = {"position": [], "4dof": [2], "6dof": [0, 1, 2]}


@dataclass(frozen=True)
class Priors:
    """Soft constraints for :func:`refine` (angles in radians, heights in metres)."""

    R_sensor: NDArray[np.float64] | None = None
    heading_sigma_rad: float | None = None
    tilt_sigma_rad: float | None = None
    camera_up_m: float | None = None  # known ENU up coordinate of the camera centre
    camera_up_sigma_m: float = 0.2


@dataclass
class Refined:
    """Output of :func:`refine`."""

    R: NDArray[np.float64]
    C: NDArray[np.float64]
    covariance: NDArray[np.float64]  # parameter covariance, (p, p): C (m) then rotation (rad)
    residuals_px: NDArray[np.float64]  # (N, 2) predicted - observed, ideal pixels
    weights: NDArray[np.float64]  # final Huber weights (N,)
    variance_factor: float
    condition: float  # of the whitened normal matrix
    iterations: int
    converged: bool
    in_front: bool  # every used point has positive depth at the solution
    cost: float = float("inf")  # final objective (whitened, Huber-aware, with priors)
    dof: int = 0  # residual rows (pixels x 2 + prior rows) minus parameters


def log_so3(R: NDArray) -> NDArray[np.float64]:
    """Rotation vector (radians) of a rotation matrix."""
    w, _ = cv2.Rodrigues(np.asarray(R, float))
    return w.reshape(3)


def reprojection(
    R: NDArray, C: NDArray, P: NDArray, xy: NDArray, fx: float, fy: float
) -> tuple[NDArray, NDArray]:
    """Residuals predicted - observed in ideal pixels (N, 2) and depths (N,)."""
    Xc = (P - C) @ R.T
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.column_stack((fx * (Xc[:, 0] / z - xy[:, 0]), fy * (Xc[:, 1] / z - xy[:, 1])))
    return r, z


def _huber_weights(e: NDArray, k: float | None) -> NDArray:
    if k is None:
        return np.ones_like(e)
    w = np.ones_like(e)
    big = e > k
    w[big] = k / e[big]
    return w


def _huber_cost(e: NDArray, k: float | None) -> float:
    if k is None:
        return float(np.sum(e**2))
    small = e <= k
    return float(np.sum(e[small] ** 2) + np.sum(2 * k * e[~small] - k**2))


def refine(
    P: NDArray,
    xy: NDArray,
    fx: float,
    fy: float,
    R: NDArray,
    C: NDArray,
    *,
    dof: Dof,
    sigma_px: float = 1.0,
    priors: Priors | None = None,
    huber_k: float | None = None,
    max_iter: int = 30,
) -> Refined:
    """Minimise whitened reprojection (+ prior) residuals by Levenberg-Marquardt.

    Parameters
    ----------
    P:
        World points (N, 3), ENU metres.
    xy:
        Observed undistorted normalised coordinates (N, 2).
    fx, fy:
        Focal lengths (pixels), to express residuals in pixels.
    R, C:
        Starting pose (world-to-camera rotation, centre in ENU metres).
    dof:
        ``"position"``, ``"4dof"`` or ``"6dof"``.
    sigma_px:
        Pixel noise (1 sigma, pixels).
    priors:
        Optional soft constraints (heading, tilt, camera height).
    huber_k:
        Huber threshold in units of ``sigma_px`` on each point's 2D residual norm; ``None`` for
        plain least squares.
    """
    problem = _Problem(P, xy, fx, fy, sigma_px, priors or Priors(), huber_k, _ROT_COLS[dof])
    R = np.asarray(R, float).copy()
    C = np.asarray(C, float).copy()
    out = problem.evaluate(R, C)
    if out is None:
        return _failed(R, C, P, xy, fx, fy, problem.p)
    R, C, out, it, converged = _levenberg_marquardt(problem, R, C, out, max_iter)
    cov, vf, condition = _covariance(out, problem)
    _, z = reprojection(R, C, P, xy, fx, fy)
    return Refined(
        R,
        C,
        cov,
        out.r_px,
        out.w,
        vf,
        condition,
        it,
        converged,
        bool(np.all(z > 0)),
        out.cost,
        int(out.J.shape[0] - problem.p),
    )


@dataclass(frozen=True)
class _Step:
    """The objective at one pose: cost, pixel residuals, Huber weights, and the whitened
    Jacobian and residual vector (pixel rows then prior rows)."""

    cost: float
    r_px: NDArray
    w: NDArray
    J: NDArray
    r: NDArray


@dataclass(frozen=True)
class _Problem:
    """The whitened least-squares problem of :func:`refine`."""

    P: NDArray
    xy: NDArray
    fx: float
    fy: float
    sigma_px: float
    priors: Priors
    huber_k: float | None
    cols: list[int]  # free rotation components (world frame)

    @property
    def p(self) -> int:
        return 3 + len(self.cols)

    def _prior_rows(self, Rc: NDArray, Cc: NDArray) -> tuple[list[float], list[NDArray]]:
        """Whitened prior residuals and their Jacobian rows: heading and tilt against the
        sensor rotation, the camera's known height."""
        pri, cols, p = self.priors, self.cols, self.p
        extra_r: list[float] = []
        extra_J: list[NDArray] = []
        if pri.R_sensor is not None and (pri.heading_sigma_rad or pri.tilt_sigma_rad) and cols:
            phi = log_so3(Rc.T @ pri.R_sensor)
            for k in cols:
                s = pri.heading_sigma_rad if k == 2 else pri.tilt_sigma_rad
                if s:
                    extra_r.append(phi[k] / s)
                    row = np.zeros(p)
                    row[3 + cols.index(k)] = 1.0 / s
                    extra_J.append(row)
        if pri.camera_up_m is not None:
            extra_r.append((Cc[2] - pri.camera_up_m) / pri.camera_up_sigma_m)
            row = np.zeros(p)
            row[2] = 1.0 / pri.camera_up_sigma_m
            extra_J.append(row)
        return extra_r, extra_J

    def evaluate(self, Rc: NDArray, Cc: NDArray) -> _Step | None:
        """The objective at pose (Rc, Cc); None when a point is behind the camera."""
        Xc = (self.P - Cc) @ Rc.T
        z = Xc[:, 2]
        if np.any(z <= 1e-6):
            return None
        x, y = Xc[:, 0] / z, Xc[:, 1] / z
        r_px = np.column_stack((self.fx * (x - self.xy[:, 0]), self.fy * (y - self.xy[:, 1])))
        e = np.linalg.norm(r_px, axis=1) / self.sigma_px
        w = _huber_weights(e, self.huber_k)
        extra_r, extra_J = self._prior_rows(Rc, Cc)
        cost = _huber_cost(e, self.huber_k) + float(np.sum(np.square(extra_r)))
        J = _jacobian(Rc, x, y, z, self.fx, self.fy)[:, [0, 1, 2] + [3 + k for k in self.cols]]
        sw = np.repeat(np.sqrt(w), 2)
        Jw = J * (sw / self.sigma_px)[:, None]
        rw = (r_px / self.sigma_px).reshape(-1) * sw
        if extra_r:
            Jw = np.vstack((Jw, np.array(extra_J)))
            rw = np.concatenate((rw, np.array(extra_r)))
        return _Step(cost, r_px, w, Jw, rw)


def _levenberg_marquardt(
    problem: _Problem, R: NDArray, C: NDArray, out: _Step, max_iter: int
) -> tuple[NDArray, NDArray, _Step, int, bool]:
    """Damped Gauss-Newton steps from (R, C) until the step or the gain vanishes; returns
    the pose, its objective, the iterations and whether it converged."""
    cols = problem.cols
    lam = 1e-4
    converged = False
    it = 0
    for _ in range(max_iter):
        it += 1
        H = out.J.T @ out.J
        g = out.J.T @ out.r
        D = np.diag(np.maximum(np.diag(H), 1e-12))
        try:
            delta = -np.linalg.solve(H + lam * D, g)
        except np.linalg.LinAlgError:
            break
        Cn = C + delta[:3]
        wv = np.zeros(3)
        wv[cols] = delta[3:]
        Rn = R @ exp_so3(wv).T
        trial = problem.evaluate(Rn, Cn)
        small = np.max(np.abs(delta[:3])) < 1e-7 and np.max(np.abs(delta[3:]), initial=0) < 1e-9
        if small and lam <= 1e-3:
            # An undamped step this small: at the minimum to float precision (the cost may
            # then rise by rounding only, which must not start a damping loop).
            if trial is not None and trial.cost <= out.cost:
                R, C, out = Rn, Cn, trial
            converged = True
            break
        if trial is not None and trial.cost <= out.cost:
            relgain = (out.cost - trial.cost) / max(out.cost, 1e-30)
            R, C, out = Rn, Cn, trial
            lam = max(lam / 10.0, 1e-12)
            if small or relgain < 1e-10:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e10:
                converged = True  # no further descent possible: at a minimum numerically
                break
    return R, C, out, it, converged


def _covariance(out: _Step, problem: _Problem) -> tuple[NDArray, float, float]:
    """Parameter covariance (inverse normal matrix times the variance factor when it
    exceeds 1), the variance factor, and the normal matrix's condition number."""
    p = problem.p
    H = out.J.T @ out.J
    ev = np.linalg.eigvalsh(H)
    condition = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    dof_resid = 2 * float(np.sum(out.w > 0.999)) - p
    chi2 = float(np.sum((np.linalg.norm(out.r_px, axis=1) / problem.sigma_px) ** 2 * out.w))
    vf = max(1.0, chi2 / dof_resid) if dof_resid > 0 else 1.0
    try:
        cov = np.linalg.inv(H) * vf
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    return cov, vf, condition


def _failed(R, C, P, xy, fx, fy, p) -> Refined:
    r, z = reprojection(R, C, P, xy, fx, fy)
    return Refined(
        R, C, np.full((p, p), np.inf), r, np.ones(len(P)), 1.0, float("inf"), 0, False, False
    )


def _jacobian(R: NDArray, x: NDArray, y: NDArray, z: NDArray, fx: float, fy: float) -> NDArray:
    """Jacobian (2N, 6) of ideal pixels w.r.t. (C, world rotation vector), rows u0, v0, u1...

    With ``X_c = R Exp(w)^T (P - C)``: dX_c/dC = -R and dX_c/dw = R [P - C]x = [X_c]x R, and
    d(u, v)/dX_c [X_c]x has the classic closed form in the normalised coordinates (x, y).
    """
    n = len(x)
    Jp = np.empty((n, 2, 3))
    Jp[:, 0, 0] = fx / z
    Jp[:, 0, 1] = 0.0
    Jp[:, 0, 2] = -fx * x / z
    Jp[:, 1, 0] = 0.0
    Jp[:, 1, 1] = fy / z
    Jp[:, 1, 2] = -fy * y / z
    Jr = np.empty((n, 2, 3))
    Jr[:, 0, 0] = fx * x * y
    Jr[:, 0, 1] = -fx * (1.0 + x * x)
    Jr[:, 0, 2] = fx * y
    Jr[:, 1, 0] = fy * (1.0 + y * y)
    Jr[:, 1, 1] = -fy * x * y
    Jr[:, 1, 2] = -fy * x
    J = np.empty((2 * n, 6))
    J[:, :3] = -(Jp.reshape(2 * n, 3) @ R)
    J[:, 3:] = Jr.reshape(2 * n, 3) @ R
    return J


def pixel_jacobian(
    R: NDArray, C: NDArray, P: NDArray, fx: float, fy: float, sigma_px: float
) -> NDArray[np.float64]:
    """Whitened Jacobian (2N, 6) of the pixels w.r.t. ``(C, world rotation vector)``."""
    Xc = (P - C) @ R.T
    z = Xc[:, 2]
    return _jacobian(R, Xc[:, 0] / z, Xc[:, 1] / z, z, fx, fy) / sigma_px


def consider_covariance(
    ref: Refined,
    P: NDArray,
    fx: float,
    fy: float,
    *,
    dof: Dof,
    sigma_px: float,
    rotation_sigma_rad: NDArray,
) -> tuple[NDArray[np.float64], float]:
    """Covariance and fit chi-square including the uncertainty of the rotation held fixed.

    ``rotation_sigma_rad`` gives 1-sigma of the world rotation vector (tilt about east, tilt
    about north, heading about up). The components that ``dof`` does not estimate are
    "considered": their error propagates into the estimate through the final Jacobian, and
    the returned chi-square (``cost`` adjusted) expects the residuals they cause.
    """
    cols = _ROT_COLS[dof]
    fixed = [k for k in range(3) if k not in cols]
    if not fixed or not np.all(np.isfinite(ref.covariance)):
        return ref.covariance, ref.cost
    J = pixel_jacobian(ref.R, ref.C, P, fx, fy, sigma_px)
    sw = np.repeat(np.sqrt(ref.weights), 2)
    J = J * sw[:, None]
    Jt = J[:, [0, 1, 2] + [3 + k for k in cols]]
    Jc = J[:, [3 + k for k in fixed]]
    cov0 = ref.covariance / ref.variance_factor
    G = cov0 @ Jt.T @ Jc  # d(theta)/d(fixed rotation)
    sc = np.maximum(np.asarray(rotation_sigma_rad, float)[fixed], 1e-9)
    cov = ref.covariance + G @ np.diag(sc**2) @ G.T
    # Residuals expected under the considered rotation error too: after the fit they are
    # r ~ N(0, Q (I + Jc Sc Jc^T) Q) with Q the projector off the estimated parameters; the
    # chi-square with that covariance (Woodbury) equals, to first order, the cost of also
    # estimating the fixed components under their priors.
    r = (ref.residuals_px / sigma_px).reshape(-1) * sw
    Jq = Jc - Jt @ G
    b = Jq.T @ r
    reduction = float(b @ np.linalg.solve(np.diag(sc**-2) + Jq.T @ Jq, b))
    return cov, ref.cost - reduction
