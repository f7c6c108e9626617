"""Three-point (or more) registration of an object coordinate system to the world.

``world = scale * R @ object + t`` (similarity, Umeyama 1991) or with ``scale = 1`` (rigid,
Kabsch), least squares over >= 3 point pairs. Object coordinates are metres in the object's
own frame (x right, y forward, z up, origin at the centre of its base); world coordinates are
ENU metres (:class:`pipeline.ar.frames.LocalENU`).

Refused (:class:`RegistrationError`): fewer than 3 pairs, non-finite values, near-collinear
object or world points (the rotation about their line is free), and a best fit that is a
mirror image (det -1: left-handed axes or swapped x/y). A mirror cannot be detected from 3
points (any 3 points are coplanar and the plane's mirror maps them exactly); it takes 4+
non-coplanar points, one more reason to give 4 or more.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.errors import UserInputError


class RegistrationError(UserInputError):
    """A point-pair registration that cannot be trusted (collinear, reflected, too few)."""


@dataclass(frozen=True)
class Registration:
    """A fitted object-to-world transform and its quality.

    Attributes
    ----------
    scale:
        World metres per object unit (1.0 for rigid).
    R:
        Object-to-world (ENU) rotation.
    t:
        World position (ENU m) of the object origin.
    residuals_m:
        Per-pair 3D residual |world - transformed object|, metres.
    tilt_deg:
        Angle between the object's z axis and world up, degrees.
    yaw_deg:
        Compass heading of the object's +y axis (clockwise from north), degrees.
    redundancy:
        Equations minus unknowns (3 n - 7 for similarity, 3 n - 6 for rigid).
    warnings:
        Human-readable cautions (e.g. only 3 points).
    """

    scale: float
    R: NDArray[np.float64]
    t: NDArray[np.float64]
    residuals_m: NDArray[np.float64]
    tilt_deg: float
    yaw_deg: float
    redundancy: int
    warnings: list[str] = field(default_factory=list)

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m**2)))

    @property
    def max_m(self) -> float:
        return float(np.max(self.residuals_m))

    def apply(self, object_points: ArrayLike) -> NDArray[np.float64]:
        """Object coordinates (N, 3) -> world ENU (N, 3) metres."""
        return self.scale * np.asarray(object_points, float).reshape(-1, 3) @ self.R.T + self.t


def _collinearity(points: NDArray) -> float:
    s = np.linalg.svd(points - points.mean(0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def register_points(
    object_points: ArrayLike,
    world_points: ArrayLike,
    *,
    with_scale: bool = True,
    collinear_tol: float = 0.02,
    field_name: str = "three_point",
) -> Registration:
    """Fit ``world = scale R object + t`` to point pairs.

    Parameters
    ----------
    object_points:
        (N, 3) object-frame coordinates, metres, N >= 3.
    world_points:
        (N, 3) world ENU coordinates, metres.
    with_scale:
        Similarity (Umeyama) if True, rigid (Kabsch, scale 1) if False.
    collinear_tol:
        Refuse when the second singular value of the centred points is below this fraction of
        the first (0.02: points within ~1 deg of a line).

    Raises
    ------
    RegistrationError
        Too few pairs, non-finite values, near-collinear points or a mirror-image fit.
    """
    X = np.asarray(object_points, float).reshape(-1, 3)
    Y = np.asarray(world_points, float).reshape(-1, 3)
    n = len(X)
    if n != len(Y):
        raise RegistrationError(
            f"{n} object points but {len(Y)} world points; they must pair up", field=field_name
        )
    if n < 3:
        raise RegistrationError(f"needs at least 3 point pairs, got {n}", field=field_name)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise RegistrationError("non-finite coordinates", field=field_name)
    for name, pts in (("object_points", X), ("world_points", Y)):
        c = _collinearity(pts)
        if c < collinear_tol:
            raise RegistrationError(
                f"{name} are (nearly) collinear (spread ratio {c:.3g} < {collinear_tol:g}): the "
                "rotation about their line is undetermined; choose points not on one line",
                field=f"{field_name}.{name}",
            )
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    cov = Yc.T @ Xc / n
    U, D, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    coplanar = D[2] <= 1e-9 * D[0]
    if d < 0 and not coplanar:
        raise RegistrationError(
            "the best fit is a mirror image (determinant -1): object axes left-handed, or x/y "
            "swapped between object and world points",
            field=field_name,
        )
    S = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = U @ S @ Vt
    var_x = float(np.mean(np.sum(Xc**2, axis=1)))
    scale = float(np.trace(np.diag(D) @ S) / var_x) if with_scale else 1.0
    t = my - scale * R @ mx
    res = np.linalg.norm(Y - (scale * X @ R.T + t), axis=1)
    unknowns = 7 if with_scale else 6
    warnings = []
    if n == 3:
        warnings.append(
            f"3 points leave little redundancy ({3 * n - unknowns} equations beyond the "
            f"{unknowns} unknowns) and cannot reveal a mirror image or a single bad point; "
            "use 4 or more, not all on one plane"
        )
    tilt = float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))
    yaw = float(np.degrees(np.arctan2(R[0, 1], R[1, 1])) % 360.0)
    return Registration(scale, R, t, res, tilt, yaw, 3 * n - unknowns, warnings)
