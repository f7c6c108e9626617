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


def test_ndvi_gate_stops_vegetation_and_passes_roofs_and_unknown_pixels() -> None:
    from pipeline.segmentation.channels import ndvi
    from pipeline.segmentation.fusion import model_grid_gates, ndvi_gate
    from pipeline.segmentation.params import SegmentParams

    red = np.array([[100, 60, 40, 0, np.nan]], np.float32)
    nir = np.array([[80, 70, 120, 0, 90]], np.float32)
    index = ndvi(nir, red)
    np.testing.assert_allclose(index[0, :3], [-20 / 180, 10 / 130, 0.5], rtol=1e-6)
    assert np.isnan(index[0, 3:]).all()  # 0 / 0 and a nodata band
    g = ndvi_gate({"nir": nir, "red": red}, SegmentParams())
    assert g[0, 0] > 0.98 and g[0, 2] < 0.01  # roof passes, crown stops
    # NDVI 0.077, just under the 0.1 centre: the logistic of (0.1 - 0.077) / 0.025
    assert abs(g[0, 1] - 1.0 / (1.0 + np.exp(-(0.1 - 10 / 130) / 0.025))) < 1e-5
    assert (g[0, 3:] == 1.0).all()  # no evidence: no gate
    assert ndvi_gate({"red": red}, SegmentParams()) is None
    assert ndvi_gate({"nir": nir, "red": red}, SegmentParams(ndvi_max=None)) is None
    # applied to the model too by default; ndvi_in_fused=False leaves the model's probability
    flat = {"nir": nir, "red": red, "ndsm": np.full_like(red, 5.0)}
    fused = model_grid_gates(flat, SegmentParams(roughness_max_m=None), rule=False)
    assert fused is not None and fused[0, 2] < 0.01
    off = SegmentParams(roughness_max_m=None, ndvi_in_fused=False)
    assert model_grid_gates(flat, off, rule=False) is None


def test_nir_layer_removes_a_smooth_crown_the_ndsm_rule_keeps() -> None:
    """Two planar 5 m blocks, grey in RGB: the nDSM rule keeps both; with NIR (band + alpha,
    as the ingest writes it) the one reflecting near infrared (NDVI 0.36) is vegetation."""
    from affine import Affine

    from pipeline.segmentation import load_model
    from pipeline.segmentation.tiles import segment_arrays

    gsd = 0.25
    ndsm = np.zeros((160, 160), np.float32)
    ndsm[20:80, 20:80] = 5.0  # roof, 15 m x 15 m
    ndsm[90:150, 90:150] = 5.0  # smooth crown (photogrammetric), same size
    ortho = np.full((4, 160, 160), 120, np.uint8)
    ortho[3] = 255
    nir = np.zeros((2, 160, 160), np.uint8)
    nir[0] = 110  # NDVI -0.04
    nir[0, 90:150, 90:150] = 255  # NDVI 0.36
    nir[1] = 255
    transform = Affine(gsd, 0, 1000.0, 0, -gsd, 2000.0)
    card, session = load_model("ndsm-rule")
    base = {"ortho": ortho, "ndsm": ndsm}
    both, _ = segment_arrays(base, transform, "EPSG:32633", card=card, session=session)
    assert len(both) == 2
    kept, _ = segment_arrays(
        {**base, "nir": nir}, transform, "EPSG:32633", card=card, session=session
    )
    assert len(kept) == 1
    c = kept.geometry.iloc[0].centroid
    assert abs(c.x - (1000.0 + 50 * gsd)) < 1.0 and abs(c.y - (2000.0 - 50 * gsd)) < 1.0
    # NIR nodata (alpha 0) over the crown: no evidence, the rule keeps it
    nir[1, 90:150, 90:150] = 0
    again, _ = segment_arrays(
        {**base, "nir": nir}, transform, "EPSG:32633", card=card, session=session
    )
    assert len(again) == 2


def test_split_pulse_gate_stops_crowns_and_ignores_roof_edges() -> None:
    """The lidar gate: a crown of split pulses is vegetation; a roof whose 1-cell edge band
    splits pulses (footprints straddling roof and ground) and cells without a pulse pass."""
    from pipeline.segmentation.fusion import model_grid_gates, multi_return_gate
    from pipeline.segmentation.params import SegmentParams

    gsd = 0.5
    share = np.zeros((60, 60), np.float32)
    share[10:30, 10:30] = 0.0
    share[10:30, [10, 29]] = share[[10, 29], 10:30] = 1.0  # the roof's edge band
    share[35:55, 35:55] = 0.6  # crown
    share[15:20, 15:20] = np.nan  # no pulse landed
    g = multi_return_gate(share, SegmentParams(), gsd)
    assert float(g[11:29, 11:29].min()) > 0.99  # roof incl. its edge and the empty cells
    assert float(g[37:53, 37:53].max()) < 0.01  # crown
    assert multi_return_gate(share, SegmentParams(multi_return_max=None), gsd) is None
    # resized to a finer model grid; only in the rule unless multi_return_in_fused
    ndsm = np.full((120, 120), 5.0, np.float32)
    p = SegmentParams(roughness_max_m=None)
    fused = model_grid_gates(
        {"ndsm": ndsm}, p, rule=False, gsd_m=0.25, native=(ndsm[::2, ::2], gsd), multi_return=share
    )
    assert fused.shape == ndsm.shape and float(fused[80:100, 80:100].max()) < 0.01
    off = p.model_copy(update={"multi_return_in_fused": False})
    assert (
        model_grid_gates(
            {"ndsm": ndsm}, off, rule=False, gsd_m=0.25, native=(ndsm[::2, ::2], gsd),
            multi_return=share,
        )
        is None
    )  # fmt: skip
