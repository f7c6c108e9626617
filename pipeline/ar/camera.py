"""Pinhole camera: intrinsics (paper eq. 8), orientation, projection (eq. 9-10), back-projection.

Conventions (written down once, used everywhere in :mod:`pipeline.ar`)
----------------------------------------------------------------------
* World frame: local ENU (x east, y north, z up), metres (:class:`pipeline.ar.frames.LocalENU`).
* Camera frame: x right, y down, z forward (OpenCV), metres.
* ``R`` is the world-to-camera rotation: ``X_c = R @ (P - C)`` with ``C`` the camera centre in
  ENU. Its rows are the camera x (right), y (down), z (forward) axes expressed in ENU; this is
  the Observation's ``R_enu_to_camera``. The paper's eq. (5) block is ``[R 0; 0 1]``.
* Yaw-pitch-roll (degrees), Z-Y-X order (paper eq. 1-4), aerospace (Tait-Bryan) angles of a
  body frame forward-right-down relative to north-east-down:
  ``R_ned_from_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

  - ``yaw_deg`` IS the compass heading of the optical axis: clockwise from true north, 0 = north,
    90 = east. (The mathematician's ENU yaw, counter-clockwise from east, is ``90 - yaw_deg``.)
  - ``pitch_deg`` > 0 tilts the optical axis up (above the horizon).
  - ``roll_deg`` > 0 rotates the image clockwise as seen from behind the camera (right side down).
  - Camera axes from body axes: camera z = body forward, camera x = body right, camera y = body
    down. So yaw = pitch = roll = 0 is a level camera looking north, x east, y down.
* Pixels: (u, v) with u to the right and v down, origin at the centre of the top-left pixel
  (OpenCV). Distortion: OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.errors import UserInputError

# ENU -> NED is a swap of x/y and a sign flip of z (its own inverse).
_NED_FROM_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Camera (right, down, forward) from body (forward, right, down).
_CAM_FROM_BODY = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _rx(a: float) -> NDArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> NDArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> NDArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_ypr(yaw_deg: float, pitch_deg: float, roll_deg: float) -> NDArray[np.float64]:
    """World(ENU)-to-camera rotation ``R`` from yaw (= heading), pitch, roll in degrees.

    See the module docstring for the convention (Z-Y-X, heading clockwise from north, pitch up,
    roll right side down).
    """
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ned_from_body = _rz(y) @ _ry(p) @ _rx(r)
    return _CAM_FROM_BODY @ ned_from_body.T @ _NED_FROM_ENU


def ypr_from_rotation(R: ArrayLike) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_from_ypr`: ``(yaw_deg, pitch_deg, roll_deg)``, yaw in [0, 360).

    At pitch = +-90 degrees yaw and roll are not separable; roll is then reported as 0.
    """
    Rm = check_rotation(R)
    ned_from_body = (_CAM_FROM_BODY.T @ Rm @ _NED_FROM_ENU).T
    pitch = -np.arcsin(np.clip(ned_from_body[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) < 1e-9:
        roll = 0.0
        yaw = np.arctan2(-ned_from_body[0, 1], ned_from_body[1, 1])
    else:
        roll = np.arctan2(ned_from_body[2, 1], ned_from_body[2, 2])
        yaw = np.arctan2(ned_from_body[1, 0], ned_from_body[0, 0])
    return float(np.degrees(yaw) % 360.0), float(np.degrees(pitch)), float(np.degrees(roll))


def heading_deg(R: ArrayLike) -> float:
    """Compass heading (deg clockwise from north, [0, 360)) of the optical axis of ``R``."""
    z = check_rotation(R)[2]
    return float(np.degrees(np.arctan2(z[0], z[1])) % 360.0)


def check_rotation(R: ArrayLike, *, tol: float = 1e-5, field: str = "R") -> NDArray[np.float64]:
    """Return ``R`` as a proper rotation, refusing anything that is not one.

    Parameters
    ----------
    R:
        3x3 matrix.
    tol:
        Largest accepted ``max |R R^T - I|``. Within it, ``R`` is projected to the nearest
        rotation (SVD) so that 7-digit inputs are exact rotations downstream.

    Raises
    ------
    UserInputError
        Not 3x3, not finite, not orthonormal within ``tol``, or a reflection (det = -1).
    """
    Rm = np.asarray(R, dtype=float)
    if Rm.shape != (3, 3):
        raise UserInputError(f"rotation must be 3x3, got shape {Rm.shape}", field=field)
    if not np.all(np.isfinite(Rm)):
        raise UserInputError("rotation matrix has non-finite entries", field=field)
    err = float(np.max(np.abs(Rm @ Rm.T - np.eye(3))))
    if err > tol:
        raise UserInputError(
            f"rotation matrix is not orthonormal (max |R R^T - I| = {err:.3g} > {tol:g}); rows "
            "must be the camera x (right), y (down), z (forward) unit axes in ENU",
            field=field,
        )
    if np.linalg.det(Rm) < 0:
        raise UserInputError(
            "rotation matrix has determinant -1 (a reflection, e.g. a left-handed frame or "
            "y up instead of down); expected a proper rotation (det +1)",
            field=field,
        )
    u, _, vt = np.linalg.svd(Rm)
    return u @ vt


def exp_so3(w: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix of the rotation vector ``w`` (radians, axis * angle), Rodrigues."""
    w = np.asarray(w, float)
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + np.sin(th) / th * W + (1.0 - np.cos(th)) / th**2 * (W @ W)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (pixels) with optional OpenCV distortion.

    ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (paper eq. 8, zero skew).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        vals = np.array([self.fx, self.fy, self.cx, self.cy], float)
        if not np.all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise UserInputError(
                "fx, fy must be positive and cx, cy finite (pixels)", field="camera"
            )
        if self.width <= 0 or self.height <= 0:
            raise UserInputError("width and height must be positive (pixels)", field="camera")
        if len(self.distortion) not in (0, 4, 5, 8):
            raise UserInputError(
                "distortion must be OpenCV (k1, k2, p1, p2[, k3[, k4, k5, k6]]): 4, 5 or 8 values",
                field="camera.distortion",
            )

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 camera matrix (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return bool(self.distortion) and any(d != 0.0 for d in self.distortion)

    def normalize(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Observed pixels (N, 2) -> undistorted normalised image coordinates (x/z, y/z)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        if self.has_distortion:
            und = cv2.undistortPoints(
                uv.reshape(-1, 1, 2), self.K, np.asarray(self.distortion, float)
            )
            return und.reshape(-1, 2)
        return np.column_stack(((uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy))

    def undistort_pixels(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Observed pixels -> the pixels an ideal (distortion-free) camera with ``K`` would see."""
        xy = self.normalize(uv)
        return np.column_stack((self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy))

    def distort_normalized(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Normalised coordinates (N, 2) -> observed pixels, applying the distortion."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        if self.has_distortion:
            pts = np.column_stack((xy, np.ones(len(xy))))
            uv, _ = cv2.projectPoints(
                pts, np.zeros(3), np.zeros(3), self.K, np.asarray(self.distortion, float)
            )
            return uv.reshape(-1, 2)
        return np.column_stack((self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy))


@dataclass(frozen=True)
class PinholeCamera:
    """A posed pinhole camera in the ENU world.

    Parameters
    ----------
    intrinsics:
        :class:`Intrinsics`.
    R:
        World(ENU)-to-camera rotation (checked).
    C:
        Camera centre in ENU, metres.
    """

    intrinsics: Intrinsics
    R: NDArray[np.float64]
    C: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", check_rotation(self.R))
        object.__setattr__(self, "C", np.asarray(self.C, float).reshape(3))

    def to_camera(self, P: ArrayLike) -> NDArray[np.float64]:
        """World points (N, 3) ENU m -> camera coordinates (N, 3) m (eq. 9 without K)."""
        return (np.asarray(P, float).reshape(-1, 3) - self.C) @ self.R.T

    def project(self, P: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World points (N, 3) ENU m -> (pixels (N, 2), depth z (N,) m), eq. (9)-(10).

        Points with depth <= 0 are behind the camera: their pixels are NaN.
        """
        Xc = self.to_camera(P)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[:, :2] / z[:, None]
        xy[z <= 0] = np.nan
        return self.intrinsics.distort_normalized(xy), z

    def back_project(self, uv: ArrayLike, depth: ArrayLike) -> NDArray[np.float64]:
        """Pixels (N, 2) and depth along the optical axis z (N,) m -> world points (N, 3) ENU m."""
        xy = self.intrinsics.normalize(uv)
        z = np.asarray(depth, float).reshape(-1)
        Xc = np.column_stack((xy * z[:, None], z))
        return Xc @ self.R + self.C

    def ray(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Unit viewing directions in ENU (N, 3) of pixels (N, 2)."""
        xy = self.intrinsics.normalize(uv)
        d = np.column_stack((xy, np.ones(len(xy)))) @ self.R
        return d / np.linalg.norm(d, axis=1, keepdims=True)
