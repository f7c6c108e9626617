"""Fusion of the model's building probability with physical cues.

Every cue is a soft gate in [0, 1] (a logistic step, so the fused value stays a probability):

``g_height = clip((ndsm - min_height_m) / (2 * height_softness_m) + 0.5, 0, 1)``
    buildings stand at least ``min_height_m`` above the ground (working grid, full resolution,
    so edges stay sharp);
``g_veg = 1 - sigmoid((exg - exg_max) / exg_softness)``
    vegetation is green (excess green of chromatic coordinates; only with imagery);
``g_rough = 1 - sigmoid((rough - roughness_max_m) / (roughness_max_m / 4))``
    roofs are locally planar: ``rough`` is the median over ``roughness_window_m`` (2.25 m) of
    |nDSM - 3x3 mean| (model grid), high in tree crowns and low on roofs even at their edges.

``fused``  ``p = p_model * g_height`` (``* g_veg`` if ``exg_in_fused``, ``* g_rough`` if
           ``roughness_in_fused``; both off by default: the model sees colour and nDSM, and
           the excess-green gate removed green roofs)
``model``  ``p = p_model``
``rule``   ``p = g_height * g_rough * g_veg`` -- the nDSM rule for surveys without a model
           or without imagery (then ``g_veg = 1``).
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from pipeline.segmentation.channels import excess_green, roughness_m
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


def roughness_gate(
    ndsm: np.ndarray, params: SegmentParams, gsd_m: float = 0.25
) -> np.ndarray | None:
    """Soft planarity gate on the windowed median roughness, or None when off."""
    if params.roughness_max_m is None:
        return None
    k = max(3, int(round(params.roughness_window_m / gsd_m)) // 2 * 2 + 1)
    rough = roughness_m(ndsm)
    # cv2's float median is limited to 5 px; larger windows on uint8 centimetres (<= 2.55 m)
    if k <= 5:
        rough = cv2.medianBlur(rough, k)
    else:
        cm = np.clip(rough * 100.0, 0, 255).astype(np.uint8)
        rough = cv2.medianBlur(cm, k).astype(np.float32) / 100.0
    s = params.roughness_max_m / 4.0
    return 1.0 - _sigmoid((rough - params.roughness_max_m) / s)


def model_grid_gates(
    layers: Mapping[str, np.ndarray], params: SegmentParams, *, rule: bool, gsd_m: float = 0.25
) -> np.ndarray | None:
    """Product of the gates computed on the model grid (vegetation, roughness), or None."""
    gates = [vegetation_gate(layers, params) if rule or params.exg_in_fused else None]
    if rule or params.roughness_in_fused:
        gates.append(roughness_gate(layers["ndsm"], params, gsd_m))
    gates = [g for g in gates if g is not None]
    if not gates:
        return None
    out = gates[0]
    for g in gates[1:]:
        out = out * g
    return out
