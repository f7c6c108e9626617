"""Fusion of the model's building probability with physical cues.

Every cue is a soft gate in [0, 1] (a logistic step, so the fused value stays a probability):

``g_height = clip((ndsm - min_height_m) / (2 * height_softness_m) + 0.5, 0, 1)``
    buildings stand at least ``min_height_m`` above the ground (working grid, full resolution,
    so edges stay sharp);
``g_veg = 1 - sigmoid((exg - exg_max) / exg_softness)``
    vegetation is green (excess green of chromatic coordinates; only with imagery);
``g_ndvi = 1 - sigmoid((ndvi - ndvi_max) / ndvi_softness)``
    vegetation reflects near infrared (NDVI = (NIR - red) / (NIR + red); only with a NIR
    image; 1 where NIR or red is nodata);
``g_multi = 1 - sigmoid((split - multi_return_max) / multi_return_softness)``
    lidar pulses are split by leaves and branches, not by roofs: ``split`` is the median over
    ``multi_return_window_m`` (2.5 m) of the cells' share of split pulses (the ingest's
    ``multi_return`` layer of point-cloud surveys), on the working grid; only with that layer;
``g_rough = 1 - sigmoid((rough - roughness_max_m) / (roughness_max_m / 4))``
    roofs are locally planar: ``rough`` is the median over ``roughness_window_m`` (2.25 m) of
    |nDSM - 3x3 median| (:func:`roughness_mad_m`), high in tree crowns and zero on planes,
    along straight walls and steps, and (after the window median) on 1-px ridge lines. It is
    computed on the coarser of the working and the model grid: on a 0.5 m lidar nDSM
    upsampled to the 0.25 m model grid the interpolated values lie on planes between the
    samples, which hid tree crowns (Montpellier: median 0.09 m in class-5 crowns there vs
    0.41 m on the 0.5 m samples; see docs/segmentation.md, "Real data").

``fused``  ``p = p_model * g_height`` (``* g_rough``, ``* g_ndvi`` and ``* g_multi`` if
           ``roughness_in_fused``, ``ndvi_in_fused``, ``multi_return_in_fused``, on by
           default: the RGB model trained on samples calls real tree crowns buildings;
           ``* g_veg`` if ``exg_in_fused``, off by default: the excess-green gate removed
           green roofs)
``model``  ``p = p_model``
``rule``   ``p = g_height * g_rough * g_veg * g_ndvi * g_multi`` -- the nDSM rule for surveys
           without a model or without imagery (a gate without its layer is 1).
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from pipeline.segmentation.channels import _nan_fill, excess_green, ndvi
from pipeline.segmentation.params import SegmentParams


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (0.5 * (1.0 + np.tanh(0.5 * x))).astype(np.float32)


def height_gate(ndsm: np.ndarray, params: SegmentParams) -> np.ndarray:
    """Soft nDSM >= min_height_m gate: linear ramp 0..1 over ``min_height_m +- softness``.

    A ramp instead of a logistic: the same shape to within a few percent, and several times
    cheaper on full-resolution windows. NaN nDSM -> 0.
    """
    s = np.float32(params.height_softness_m)
    g = np.subtract(ndsm, np.float32(params.min_height_m), dtype=np.float32)
    g /= 2 * s
    g += np.float32(0.5)
    # in place, no temporaries (full-resolution windows); fmax maps NaN to 0
    np.fmax(g, np.float32(0.0), out=g)
    np.minimum(g, np.float32(1.0), out=g)
    return g


def vegetation_gate(layers: Mapping[str, np.ndarray], params: SegmentParams) -> np.ndarray | None:
    """Soft ``exg <= exg_max`` gate, or None without imagery or with the gate off."""
    if params.exg_max is None or not all(b in layers for b in ("red", "green", "blue")):
        return None
    exg = excess_green(layers["red"], layers["green"], layers["blue"])
    return 1.0 - _sigmoid((exg - params.exg_max) / params.exg_softness)


def ndvi_gate(layers: Mapping[str, np.ndarray], params: SegmentParams) -> np.ndarray | None:
    """Soft ``ndvi <= ndvi_max`` gate (1 where NDVI is unknown), or None without NIR or off."""
    if params.ndvi_max is None or not all(b in layers for b in ("nir", "red")):
        return None
    index = ndvi(layers["nir"], layers["red"])
    g = 1.0 - _sigmoid((index - np.float32(params.ndvi_max)) / np.float32(params.ndvi_softness))
    g[~np.isfinite(index)] = 1.0
    return g


def multi_return_gate(share: np.ndarray, params: SegmentParams, gsd_m: float) -> np.ndarray | None:
    """Soft gate on the window median of the split-pulse share (pixels of ``gsd_m``), or None.

    Cells without a pulse (NaN) count as 0 (no evidence of vegetation). The median ignores the
    band of split pulses along roof edges and steps, where a footprint straddles roof and
    ground (about one 0.5 m cell wide).
    """
    if params.multi_return_max is None:
        return None
    k = _window_px(params.multi_return_window_m, gsd_m)
    # uint8 steps of 1/250 at any window size (the measured gate; see docs/multireturn.md)
    q = np.rint(np.clip(_nan_fill(share), 0.0, 1.0) * 250.0).astype(np.uint8)
    split = cv2.medianBlur(q, k).astype(np.float32) / np.float32(250.0)
    centre, s = np.float32(params.multi_return_max), np.float32(params.multi_return_softness)
    return 1.0 - _sigmoid((split - centre) / s)


def _median(a: np.ndarray, k: int) -> np.ndarray:
    # cv2's float median is limited to 5 px; larger windows on uint8 centimetres (<= 2.55 m)
    if k <= 5:
        return cv2.medianBlur(a, k)
    cm = np.clip(a * 100.0, 0, 255).astype(np.uint8)
    return cv2.medianBlur(cm, k).astype(np.float32) / 100.0


def roughness_mad_m(ndsm: np.ndarray, gsd_m: float, window_m: float = 2.25) -> np.ndarray:
    """Windowed median of |nDSM - 3x3 median|, metres (NaN filled with 0), on pixels of gsd_m.

    Zero on planes (sloped too), on both sides of a straight wall or step (the 3x3 median is
    the value of the majority side) and, after the ``window_m`` median, on 1-px ridge lines;
    high in tree crowns. (|nDSM - 3x3 mean|, :func:`~pipeline.segmentation.channels.
    roughness_m`, is high in a band along every wall and step: on a 0.5 m grid that band is
    wider than half the window and cut Delft's terraced blocks apart.)
    """
    z = _nan_fill(ndsm)
    dev = np.abs(z - cv2.medianBlur(z, 3))
    return _median(dev, _window_px(window_m, gsd_m))


def _window_px(window_m: float, gsd_m: float) -> int:
    return max(3, int(round(window_m / gsd_m)) // 2 * 2 + 1)


def roughness_gate(
    ndsm: np.ndarray, params: SegmentParams, gsd_m: float = 0.25
) -> np.ndarray | None:
    """Soft planarity gate on :func:`roughness_mad_m` (pixels of ``gsd_m``), or None when off."""
    if params.roughness_max_m is None:
        return None
    rough = roughness_mad_m(ndsm, gsd_m, params.roughness_window_m)
    s = params.roughness_max_m / 4.0
    return 1.0 - _sigmoid((rough - params.roughness_max_m) / s)


def model_grid_gates(
    layers: Mapping[str, np.ndarray],
    params: SegmentParams,
    *,
    rule: bool,
    gsd_m: float = 0.25,
    native: tuple[np.ndarray, float] | None = None,
    multi_return: np.ndarray | None = None,
) -> np.ndarray | None:
    """Product of the gates on the model grid (vegetation, NDVI, roughness, split pulses), or None.

    ``native``: optional (nDSM, pixel size m) of the working grid. When it is coarser than the
    model grid, the roughness gate is computed there and resized (bilinear) to the model grid:
    upsampled values carry no roughness of their own. Only while the window spans at least 5
    native samples (pixels up to ~0.6 m for 2.25 m): with 3 the window median cannot remove a
    1-sample corner or ridge, and on a 2 m grid (Alexandria) every corner of a house was
    "rough"; coarser grids keep the model-grid gate (which then passes nearly everything).
    ``multi_return``: the split-pulse share on the working grid (pixel size ``native[1]``),
    gated there and resized (bilinear) like the roughness.
    """
    gates = [
        vegetation_gate(layers, params) if rule or params.exg_in_fused else None,
        ndvi_gate(layers, params) if rule or params.ndvi_in_fused else None,
    ]
    if rule or params.roughness_in_fused:
        ndsm = layers["ndsm"]
        if (
            native is not None
            and native[1] > gsd_m * (1.0 + 1e-6)
            and _window_px(params.roughness_window_m, native[1]) >= 5
        ):
            g = roughness_gate(native[0], params, native[1])
            if g is not None:
                g = cv2.resize(g, (ndsm.shape[1], ndsm.shape[0]), interpolation=cv2.INTER_LINEAR)
            gates.append(g)
        else:
            gates.append(roughness_gate(ndsm, params, gsd_m))
    if multi_return is not None and native is not None and (rule or params.multi_return_in_fused):
        g = multi_return_gate(multi_return, params, native[1])
        if g is not None and g.shape != layers["ndsm"].shape:
            h, w = layers["ndsm"].shape
            g = cv2.resize(g, (w, h), interpolation=cv2.INTER_LINEAR)
        gates.append(g)
    gates = [g for g in gates if g is not None]
    if not gates:
        return None
    out = gates[0]
    for g in gates[1:]:
        out = out * g
    return out
