"""Coarse start pose for silhouette alignment: a grid of GPS offsets, each with its best shift.

A GPS error moves and scales the twin's silhouette in the image (parallax), a compass error
shifts it sideways, a GPS height error shifts it up or down. The grid search renders the twin
every 16th pixel from horizontal offsets within the GPS uncertainty and, for each, finds the
image shift maximising mask IoU by FFT correlation; the best shift becomes a heading change
(sideways) and a camera height change (up/down; the IMU tilt is trusted at this stage).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.ar.camera import exp_so3
from pipeline.ar.masks import best_shift
from pipeline.ar.render import RayScene, render
from pipeline.ar.results import PoseProblem


def _block_mean(mask: NDArray[np.bool_], f: int, shape: tuple[int, int]) -> NDArray:
    """Building fraction of each f x f block, on a grid of ``shape`` (edge-padded)."""
    h, w = shape[0] * f, shape[1] * f
    m = np.pad(
        mask.astype(np.float32),
        ((0, max(h - mask.shape[0], 0)), (0, max(w - mask.shape[1], 0))),
        mode="edge",
    )[:h, :w]
    return m.reshape(shape[0], f, shape[1], f).mean(axis=(1, 3))


def _turn(intr, R: NDArray, du: float) -> NDArray:
    """Rotation about the world up axis moving the image content by ``du`` px (right > 0)."""
    th = np.arctan2(du, intr.fx)
    for sgn in (1.0, -1.0):
        Rn = R @ exp_so3([0.0, 0.0, sgn * th]).T
        # Where does the old optical axis land now?
        x = Rn @ R[2]
        if abs(x[2]) > 1e-9 and np.sign(intr.fx * x[0] / x[2]) == np.sign(du):
            return Rn
    return R


def coarse_pose(
    scene: RayScene, tpl: PoseProblem, observed: NDArray[np.bool_], factor: int = 16
) -> tuple[NDArray, NDArray, float, int]:
    """Best start pose over a grid of horizontal GPS offsets, each with its best image shift.

    Candidates: east/north offsets within 2.5 GPS sigma (at most 12 m), every
    ``max(1, min(2, sigma / 2))`` m; for each, the twin is rendered every ``factor`` pixels and
    the image shift (compass / tilt error) maximising mask IoU is found by FFT correlation. The
    shift becomes a camera rotation. Returns (R, C, IoU, number of candidates).
    """
    intr = tpl.intrinsics
    off = (factor - 1) / 2.0
    sens = render(scene, intr, tpl.R_sensor, tpl.C_gps, factor, off)
    obs = _block_mean(observed, factor, sens.mask.shape)
    depth = (sens.points[sens.mask] - tpl.C_gps) @ tpl.R_sensor[2]
    near = float(np.percentile(depth, 10)) if len(depth) else 30.0
    sh = tpl.horizontal_sigma_m
    max_du = intr.fx * np.tan(np.radians(3.0 * tpl.heading_sigma_deg)) / factor + 2
    max_dv = (
        intr.fy
        * (np.tan(np.radians(3.0 * tpl.tilt_sigma_deg)) + 3.0 * tpl.vertical_sigma_m / max(near, 5))
        / factor
        + 2
    )
    r = min(2.5 * sh, 12.0)
    st = max(1.0, min(2.0, sh / 2.0))
    g = np.arange(-np.floor(r / st), np.floor(r / st) + 1) * st
    de, dn = np.meshgrid(g, g)
    keep = np.hypot(de, dn) <= r + 1e-9
    cands = np.column_stack((de[keep], dn[keep]))
    best = (-np.inf, np.zeros(2), np.zeros(2), 0.0)
    for dxy in cands:
        C = tpl.C_gps + [dxy[0], dxy[1], 0.0]
        rend = render(scene, intr, tpl.R_sensor, C, factor, off)
        shift, iou_c = best_shift(rend.mask.astype(np.float32), obs, max_du, max_dv)
        score = iou_c - 0.002 * float(dxy @ dxy) / sh**2  # ties go to the GPS fix
        if score > best[0]:
            best = (score, dxy, shift, iou_c)
    _, dxy, shift, iou_c = best
    # The vertical shift is mostly a GPS height error (tilt is well known): move the camera.
    near_depth = float(np.median(depth)) if len(depth) else 30.0
    du, dv = shift * factor
    dz = float(
        np.clip(dv * near_depth / intr.fy, -3 * tpl.vertical_sigma_m, 3 * tpl.vertical_sigma_m)
    )
    R0 = _turn(intr, tpl.R_sensor, du)
    return R0, tpl.C_gps + [dxy[0], dxy[1], dz], float(iou_c), len(cands)
