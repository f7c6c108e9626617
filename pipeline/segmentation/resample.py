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
    layers: Mapping[str, np.ndarray],
    gsd_m: float,
    model_gsd_m: float,
    *,
    valid: Mapping[str, np.ndarray | None] | None = None,
) -> dict[str, np.ndarray]:
    """NaN-aware area-average of every (H, W) layer onto the model grid (float32).

    A model pixel is NaN when fewer than half of the working pixels under it are valid.
    ``valid`` optionally gives, per layer name, its precomputed validity mask (None = all
    valid), which skips the ``isfinite`` pass; uint8 layers must come with one (they have no
    NaN). All-valid layers take one ``cv2.resize`` (INTER_AREA), uint8 ones without a float
    copy (averages rounded to whole digital numbers, < 0.5 DN).
    """
    valid = valid or {}
    if abs(model_gsd_m - gsd_m) < 1e-9:
        same = {}
        for k, v in layers.items():
            same[k] = np.array(v, np.float32)
            ok = valid.get(k)
            if ok is not None:
                same[k][~ok] = np.nan
        return same
    out: dict[str, np.ndarray] = {}
    # one weight resize per distinct validity mask; the mask is kept with its weights so that
    # its id cannot be reused by a later temporary mask (np.isfinite of another layer)
    weights: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for name, a in layers.items():
        rows, cols = model_shape(a.shape, gsd_m, model_gsd_m)
        ok = valid[name] if name in valid else np.isfinite(a)
        interp = cv2.INTER_AREA if model_gsd_m > gsd_m else cv2.INTER_LINEAR
        if ok is None or ok.all():
            out[name] = cv2.resize(a, (cols, rows), interpolation=interp).astype(
                np.float32, copy=False
            )
            continue
        ok_u8 = ok.view(np.uint8) if ok.dtype == bool else ok.astype(np.uint8)
        if a.dtype == np.uint8:
            # zeroed nodata, averaged in uint8 (rounded to whole DN, like the all-valid path)
            s = cv2.resize(a * ok_u8, (cols, rows), interpolation=interp).astype(np.float32)
        else:
            filled = np.array(a, np.float32)
            np.copyto(filled, np.float32(0.0), where=~ok)
            s = cv2.resize(filled, (cols, rows), interpolation=interp)
        if id(ok) not in weights:
            # valid fraction in 1/255 steps (uint8 resize: half the cost of float32)
            w8 = cv2.resize(ok_u8 * np.uint8(255), (cols, rows), interpolation=interp)
            weights[id(ok)] = (ok, w8.astype(np.float32) / np.float32(255.0))
        w = weights[id(ok)][1]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = s / w
        r[w < 0.5] = np.nan
        out[name] = r.astype(np.float32, copy=False)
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
