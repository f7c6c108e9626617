"""Fusion gates: the roughness gate passes roofs, walls and ridges and stops tree crowns."""

from __future__ import annotations

import cv2
import numpy as np


def test_roughness_is_zero_on_roofs_walls_and_ridges_high_in_crowns() -> None:
    """|nDSM - 3x3 median| with a window median: 0 on a pitched roof, its ridge and its walls
    on a 0.5 m grid (the mean stencil's band along walls was wider than half the window)."""
    from pipeline.segmentation.channels import roughness_m
    from pipeline.segmentation.fusion import model_grid_gates, roughness_mad_m
    from pipeline.segmentation.params import SegmentParams

    gsd = 0.5
    y, x = np.mgrid[0:40, 0:40].astype(np.float32)
    ndsm = np.zeros((40, 40), np.float32)
    roof = (y >= 8) & (y < 32) & (x >= 8) & (x < 32)
    ndsm[roof] = 8.0 - 0.5 * np.abs(y[roof] - 20.0) * gsd  # 27 degree pitch, ridge at y = 20
    rough = roughness_mad_m(ndsm, gsd)
    assert float(rough[roof].max()) < 0.05
    old = cv2.medianBlur(roughness_m(ndsm), 5)
    assert float((old[roof] > 0.15).mean()) > 0.1  # the band the old stencil left on walls
    crown = np.random.default_rng(0).normal(0.0, 0.5, (40, 40)).astype(np.float32) + 6.0
    assert float(np.median(roughness_mad_m(crown, gsd))) > 0.2
    # native (0.5 m) samples upsampled to a 0.25 m model grid: the gate is taken on the samples
    p = SegmentParams()
    up = cv2.resize(crown, (80, 80), interpolation=cv2.INTER_LINEAR)
    g_native = model_grid_gates({"ndsm": up}, p, rule=True, gsd_m=0.25, native=(crown, gsd))
    g_model = model_grid_gates({"ndsm": up}, p, rule=True, gsd_m=0.25)
    assert g_native.shape == up.shape and float(g_native.mean()) < float(g_model.mean())
