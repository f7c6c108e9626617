"""Inputs and typed results of the pose-correction estimators."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.camera import Intrinsics, check_rotation

MIN_POINTS = {"paper": 1, "known-rotation": 2, "4dof": 2, "pnp": 3}
DOF_OF: dict[str, Literal["position", "4dof", "6dof"]] = {
    "known-rotation": "position",
    "4dof": "4dof",
    "pnp": "6dof",
}

Refusal = Literal[
    "underdetermined",
    "degenerate geometry",
    "inconsistent with GPS prior",
    "inconsistent with IMU tilt",
    "inconsistent with compass",
    "points behind the camera",
    "invalid pixels",
    "poor fit",
    "sensor rotation too uncertain",
    # building-mask alignment (pipeline.ar.silhouette)
    "empty mask",
    "no overlap with the twin",
    "alignment did not converge",
]


@dataclass(frozen=True)
class PoseProblem:
    """One camera frame: 2D-3D correspondences plus the sensor pose and its accuracy.

    All world coordinates are ENU metres, usually with the origin at the GPS position.

    Parameters
    ----------
    intrinsics:
        Camera intrinsics (pixels, distortion).
    pixels:
        Observed pixels (N, 2), distorted as the camera sees them.
    world:
        Twin points (N, 3), ENU metres, ellipsoidal heights.
    R_sensor:
        World-to-camera rotation from compass + IMU.
    C_gps:
        GPS camera centre, ENU metres.
    pixel_sigma_px:
        Pixel noise of the correspondences, 1 sigma.
    horizontal_sigma_m, vertical_sigma_m:
        GPS accuracy, 1 sigma PER AXIS (east and north share ``horizontal_sigma_m``).
    heading_sigma_deg, tilt_sigma_deg:
        Compass heading and IMU tilt (pitch/roll) accuracy, 1 sigma, degrees.
    camera_up_m, camera_up_sigma_m:
        Optional known camera height (ENU up, e.g. DTM height + device height above ground).
    """

    intrinsics: Intrinsics
    pixels: NDArray[np.float64]
    world: NDArray[np.float64]
    R_sensor: NDArray[np.float64]
    C_gps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    pixel_sigma_px: float = 1.0
    horizontal_sigma_m: float = 5.0
    vertical_sigma_m: float = 3.0
    heading_sigma_deg: float = 5.0
    tilt_sigma_deg: float = 1.0
    camera_up_m: float | None = None
    camera_up_sigma_m: float = 0.2

    def with_correspondences(
        self, pixels: ArrayLike, world: ArrayLike, pixel_sigma_px: float | None = None
    ) -> PoseProblem:
        """The same sensors and camera with other correspondences (and pixel sigma)."""
        sigma = self.pixel_sigma_px if pixel_sigma_px is None else pixel_sigma_px
        return replace(self, pixels=pixels, world=world, pixel_sigma_px=sigma)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pixels", np.asarray(self.pixels, float).reshape(-1, 2))
        object.__setattr__(self, "world", np.asarray(self.world, float).reshape(-1, 3))
        object.__setattr__(self, "R_sensor", check_rotation(self.R_sensor, field="orientation"))
        object.__setattr__(self, "C_gps", np.asarray(self.C_gps, float).reshape(3))

    @property
    def n(self) -> int:
        return len(self.pixels)


@dataclass
class PoseEstimate:
    """Result of one estimator: a corrected pose with its uncertainty, or a refusal.

    Attributes
    ----------
    method:
        Estimator that produced it (``"known-rotation"``, ``"4dof"``, ``"pnp"``, ``"paper"``,
        with ``"+ransac"`` / ``"+huber"`` when robust).
    refusal:
        ``None`` on success, else one of :data:`Refusal`; ``detail`` says why.
    position_enu:
        Corrected camera centre, ENU metres.
    correction_enu:
        ``position_enu - C_gps``, metres.
    covariance_enu:
        3x3 covariance of ``position_enu`` (m^2) from the final Jacobian.
    heading_correction_deg:
        Corrected minus sensor compass heading, degrees (clockwise positive).
    reprojection_rms_px:
        RMS of the inliers' 2D reprojection errors, pixels.
    inliers:
        Indices into the problem's correspondences used in the final fit.
    """

    method: str
    refusal: str | None = None
    detail: str = ""
    position_enu: NDArray[np.float64] | None = None
    correction_enu: NDArray[np.float64] | None = None
    R: NDArray[np.float64] | None = None
    covariance_enu: NDArray[np.float64] | None = None
    heading_correction_deg: float | None = None
    heading_sigma_deg: float | None = None
    tilt_correction_deg: float | None = None
    reprojection_rms_px: float | None = None
    inliers: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.refusal is None

    @property
    def horizontal_sigma_m(self) -> float | None:
        """sqrt of the larger eigenvalue of the horizontal covariance block, metres."""
        if self.covariance_enu is None:
            return None
        return float(np.sqrt(np.max(np.linalg.eigvalsh(self.covariance_enu[:2, :2]))))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists and floats)."""

        def arr(a: NDArray | None) -> list | None:
            return None if a is None else np.asarray(a, float).round(6).tolist()

        d: dict[str, Any] = {"method": self.method, "status": "ok" if self.ok else "refused"}
        if not self.ok:
            d["refusal"] = self.refusal
            d["detail"] = self.detail
        d.update(
            position_enu_m=arr(self.position_enu),
            correction_enu_m=arr(self.correction_enu),
            heading_correction_deg=_r(self.heading_correction_deg),
            heading_sigma_deg=_r(self.heading_sigma_deg),
            tilt_correction_deg=_r(self.tilt_correction_deg),
            covariance_enu_m2=arr(self.covariance_enu),
            sigma_enu_m=None
            if self.covariance_enu is None
            else np.sqrt(np.diag(self.covariance_enu)).round(6).tolist(),
            reprojection_rms_px=_r(self.reprojection_rms_px),
            inliers=[int(i) for i in self.inliers],
            notes=list(self.notes),
        )
        return d


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 6)


_NO_ANSWER = (
    "position_enu",
    "correction_enu",
    "R",
    "covariance_enu",
    "heading_correction_deg",
    "heading_sigma_deg",
    "tilt_correction_deg",
)


def refused(method: str, refusal: Refusal, detail: str, **kw: Any) -> PoseEstimate:
    """A refusal: keeps diagnostics (RMS, inliers, notes) but never a pose."""
    for k in _NO_ANSWER:
        kw.pop(k, None)
    return PoseEstimate(method=method, refusal=refusal, detail=detail, **kw)
