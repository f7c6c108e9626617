"""Resampling between the working grid and the model's grid (same origin, other pixel size).

Going to a coarser model grid averages the valid pixels under each model pixel (NaN-aware area
average); going back is bilinear. Both grids share the window's upper-left corner, so model
pixel ``(i, j)`` covers working pixels ``[i * f, (i + 1) * f)`` with ``f = model_gsd / gsd``.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np


def model_shape(shape: tuple[int, int], gsd_m: float, model_gsd_m: float) -> tuple[int, int]:
    """(rows, cols) of the model grid covering a window of ``shape`` at ``gsd_m`` metres."""
    f = model_gsd_m / gsd_m
    return max(1, round(shape[0] / f)), max(1, round(shape[1] / f))


def to_model_grid(
    layers: Mapping[str, np.ndarray], gsd_m: float, model_gsd_m: float
) -> dict[str, np.ndarray]:
    """NaN-aware area-average of every (H, W) float32 layer onto the model grid.

    A model pixel is NaN when fewer than half of the working pixels under it are valid.
    """
    if abs(model_gsd_m - gsd_m) < 1e-9:
        return dict(layers)
    out: dict[str, np.ndarray] = {}
    for name, a in layers.items():
        rows, cols = model_shape(a.shape, gsd_m, model_gsd_m)
        valid = np.isfinite(a)
        interp = cv2.INTER_AREA if model_gsd_m > gsd_m else cv2.INTER_LINEAR
        if valid.all():
            out[name] = cv2.resize(a, (cols, rows), interpolation=interp)
            continue
        filled = np.where(valid, a, 0.0).astype(np.float32)
        s = cv2.resize(filled, (cols, rows), interpolation=interp)
        w = cv2.resize(valid.astype(np.float32), (cols, rows), interpolation=interp)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = s / w
        r[w < 0.5] = np.nan
        out[name] = r.astype(np.float32)
    return out


def to_window_grid(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of model-grid array(s) ``(..., h, w)`` back to the window ``shape``.

    The half-pixel-centre convention of OpenCV keeps pixel centres aligned for a common corner.
    """
    rows, cols = shape
    if a.shape[-2:] == (rows, cols):
        return a
    if a.ndim == 2:
        return cv2.resize(a, (cols, rows), interpolation=cv2.INTER_LINEAR)
    return np.stack([cv2.resize(b, (cols, rows), interpolation=cv2.INTER_LINEAR) for b in a])
