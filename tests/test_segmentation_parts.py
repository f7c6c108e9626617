"""Channels, resampling, tiled inference, fusion, clean-up, vectorising, ids (no model file)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from affine import Affine
from segmentation_doubles import PointwiseSession
from segmentation_doubles import card as _card
from shapely.geometry import Polygon, box

from pipeline.segmentation.channels import (
    MissingChannelError,
    build_channels,
    excess_green,
    layers_from_rasters,
    slope_deg,
)
from pipeline.segmentation.cleanup import clean_mask
from pipeline.segmentation.fusion import height_gate, vegetation_gate
from pipeline.segmentation.ids import building_ids
from pipeline.segmentation.infer import hann_weight, predict, window_starts
from pipeline.segmentation.instances import label_instances
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.resample import to_model_grid, to_window_grid
from pipeline.segmentation.vectorise import (
    dominant_orientation,
    outline_misfit,
    outlines,
    regularise,
)


def test_layers_and_channels() -> None:
    ortho = np.zeros((4, 10, 10), np.uint8)
    ortho[0], ortho[1], ortho[2], ortho[3] = 50, 150, 40, 255
    ortho[3, 0, 0] = 0
    ndsm = np.full((10, 10), 3.0, np.float32)
    ndsm[5, 5] = -9999
    layers = layers_from_rasters({"ortho": ortho, "ndsm": ndsm})
    assert np.isnan(layers["red"][0, 0]) and np.isnan(layers["ndsm"][5, 5])
    stack, valid = build_channels(layers, ["red", "ndsm", "exg", "dsm_slope"], 0.25)
    assert stack.shape == (4, 10, 10) and stack.dtype == np.float32
    assert not valid[0, 0] and not valid[5, 5] and valid[2, 2]
    assert stack[2, 2, 2] == pytest.approx((300 - 90) / 240, abs=1e-3)
    with pytest.raises(MissingChannelError):
        build_channels({"ndsm": ndsm}, ["red"], 0.25)


def test_slope_of_a_plane() -> None:
    y, x = np.mgrid[0:20, 0:20].astype(np.float32)
    z = 0.25 * x * 0.5  # 0.5 m per metre at 0.25 m pixels -> 26.57 degrees
    assert np.median(slope_deg(z, 0.25)[2:-2, 2:-2]) == pytest.approx(26.565, abs=0.1)


def test_exg_green_vs_grey() -> None:
    g = excess_green(np.array([40.0]), np.array([120.0]), np.array([30.0]))
    grey = excess_green(np.array([100.0]), np.array([100.0]), np.array([100.0]))
    assert g[0] > 0.4 and abs(grey[0]) < 1e-3


def test_resample_nan_aware_and_back() -> None:
    a = np.ones((100, 100), np.float32)
    a[:50] = np.nan
    m = to_model_grid({"a": a}, 0.1, 0.25)["a"]
    assert m.shape == (40, 40)
    assert np.isnan(m[:19]).all() and np.allclose(m[21:], 1.0)
    back = to_window_grid(np.nan_to_num(m), (100, 100))
    assert back.shape == (100, 100)


def test_window_starts_cover_and_hann() -> None:
    for n in (10, 32, 33, 100, 257):
        s = window_starts(n, 32, 24)
        assert s[0] == 0 and (s[-1] + 32 == n or n <= 32)
        assert all(b - a <= 24 for a, b in zip(s, s[1:], strict=False))
    w = hann_weight(32)
    assert w.shape == (32, 32) and w.min() > 0 and w[16, 16] == pytest.approx(w.max(), rel=0.02)


def _session() -> PointwiseSession:
    """Logits +-4 with building where channel 0 > 0.5 (0/1 inputs)."""
    return PointwiseSession(scale=8.0, shift=-4.0)


def test_predict_blends_seamlessly_and_batches() -> None:
    card = _card()
    x = np.zeros((1, 70, 90), np.float32)
    x[0, 10:60, 20:80] = 1.0
    sess = _session()
    p = predict(x, np.ones((70, 90), bool), card, sess, batch_windows=4)
    assert p.shape == (2, 70, 90)
    np.testing.assert_allclose(p.sum(0), 1.0, atol=1e-5)
    assert (p[1][x[0] > 0] > 0.99).all() and (p[1][x[0] == 0] < 0.01).all()
    assert max(sess.calls) <= 4 and sum(sess.calls) == len(window_starts(70, 32, 24)) * len(
        window_starts(90, 32, 24)
    )


def test_predict_skips_nodata_windows() -> None:
    sess = _session()
    valid = np.zeros((64, 64), bool)
    p = predict(np.zeros((1, 64, 64), np.float32), valid, _card(), sess)
    assert sess.calls == [] and (p == 0).all()


def test_height_and_vegetation_gates() -> None:
    params = SegmentParams()
    g = height_gate(np.array([0.0, 2.0, 5.0, np.nan], np.float32), params)
    assert g[0] == 0 and g[1] == pytest.approx(0.5) and g[2] == 1 and g[3] == 0
    layers = {
        "red": np.array([40.0, 120.0]),
        "green": np.array([120.0, 120.0]),
        "blue": np.array([30.0, 120.0]),
    }
    v = vegetation_gate(layers, params)
    assert v[0] < 0.01 and v[1] > 0.99
    assert vegetation_gate({"ndsm": np.zeros(2)}, params) is None


def test_clean_mask_fills_small_holes_keeps_courtyards_drops_specks() -> None:
    m = np.zeros((200, 200), bool)
    m[20:120, 20:120] = True  # 25 m x 25 m at 0.25 m
    m[60:64, 60:64] = False  # 1 m2 hole -> filled
    m[80:110, 80:110] = False  # 56 m2 courtyard -> kept
    m[150:155, 150:155] = True  # 1.6 m2 speck -> dropped
    out = clean_mask(m, 0.25, open_radius_m=0.3, min_area_m2=15, max_hole_m2=20)
    assert out[61, 61] and not out[95, 95] and not out[152, 152] and out[30, 30]


def test_label_instances_splits_on_edge_class_and_steps() -> None:
    m = np.zeros((60, 100), bool)
    m[10:50, 10:90] = True  # two 10 m x 10 m buildings wall to wall at column 50
    interior = m.copy()
    interior[:, 48:52] = False
    lab, _ = label_instances(m, 0.25, interior=interior, min_area_m2=15)
    assert len(np.unique(lab[m])) == 2 and (lab[~m] == 0).all() and (lab[m] > 0).all()
    ndsm = np.where(m, 6.0, 0.0).astype(np.float32)
    ndsm[:, 50:] *= 2
    lab2, _ = label_instances(m, 0.25, ndsm=ndsm, step_m=2.5, min_area_m2=15)
    assert len(np.unique(lab2[m])) == 2
    assert len(np.unique(label_instances(m, 0.25, min_area_m2=15)[0][m])) == 1


def test_regularise_snaps_noisy_rotated_rectangle_within_tolerance() -> None:
    rng = np.random.default_rng(0)
    rect = shapely.affinity.rotate(box(0, 0, 20, 10), 23, origin=(0, 0))
    ring = np.asarray(shapely.segmentize(rect, 0.5).exterior.coords)
    noisy = Polygon(ring[:-1] + rng.normal(0, 0.08, ring[:-1].shape))
    out = regularise(noisy.simplify(0.2), tolerance_m=0.5, right_angle_tolerance_deg=15)
    coords = np.asarray(out.exterior.coords)
    assert len(coords) == 5
    d = np.diff(coords, axis=0)
    ang = np.mod(np.degrees(np.arctan2(d[:, 1], d[:, 0])), 90)
    assert np.ptp(ang) < 1e-6 and ang[0] == pytest.approx(23, abs=0.5)  # right angles
    assert shapely.hausdorff_distance(out, rect) < 0.3
    assert math.degrees(dominant_orientation(coords)) == pytest.approx(23, abs=0.5)


def test_regularise_keeps_the_axes_of_a_rectangle_with_corner_notches() -> None:
    # the segment stage's labels of a 13.2 m x 11.2 m block (seen on a synthetic test): two
    # corners lack a pixel or two; the simplification then ends the west edge on notch pixels,
    # its edges tilt by 0.4-1 degrees, and so did the dominant orientation the outline was
    # squared to (rotated 0.4 degrees: 2.23 m2 off the block). The pixel outline's rectangle
    # keeps the axes. Left: the west edge's offset, the mean of the tilted edge (0.1 m inside).
    lab = np.zeros((132, 152), np.int32)
    lab[10:122, 10:142] = 1
    lab[10, 10:12] = 0  # north-west corner: 2 px
    lab[120, 10] = 0  # south-west corner: a staircase of 3 px
    lab[121, 10:12] = 0
    t = Affine(0.1, 0, 1000, 0, -0.1, 2000)
    truth = box(1001.0, 1987.8, 1014.2, 1999.0)
    (poly,), _ = outlines(
        lab,
        t,
        simplify_m=0.2,
        regularise_outline=True,
        tolerance_m=0.5,
        right_angle_tolerance_deg=15,
    )
    coords = np.asarray(poly.exterior.coords)
    ang = np.mod(np.degrees(np.arctan2(*np.diff(coords, axis=0)[:, ::-1].T)), 90)
    assert np.all((ang < 1e-6) | (ang > 90 - 1e-6))  # axis-aligned
    assert shapely.area(shapely.symmetric_difference(poly, truth)) < 1.8


def test_outline_misfit_is_the_mean_distance_between_boundaries() -> None:
    # a courtyard block against one whose walls all moved 0.2 m out (the courtyard grew):
    # every sample of the reference's boundary lies 0.2 m from the candidate's
    hole = Polygon([(6, 4), (14, 4), (14, 8), (6, 8)])
    ref = Polygon([(0, 0), (20, 0), (20, 12), (0, 12)], [hole.exterior.coords])
    outer = Polygon(ref.exterior).buffer(0.2, join_style="mitre")
    moved = Polygon(outer.exterior.coords, [hole.buffer(0.2, join_style="mitre").exterior.coords])
    tilted = shapely.affinity.rotate(ref, 1.0)
    misfit = outline_misfit([ref, moved, tilted], ref)
    assert misfit[0] == pytest.approx(0.0, abs=1e-12)
    assert misfit[1] == pytest.approx(0.2, abs=1e-9)
    # it ranks the candidates as their symmetric difference with the reference does
    sym = [shapely.area(shapely.symmetric_difference(p, ref)) for p in (ref, moved, tilted)]
    assert np.argsort(misfit).tolist() == np.argsort(sym).tolist()


def test_regularise_refuses_to_move_edges_beyond_tolerance() -> None:
    tri = Polygon([(0, 0), (10, 0), (5, 3)])  # no right angles anywhere
    out = regularise(tri, tolerance_m=0.1, right_angle_tolerance_deg=45)
    assert out.equals(tri)


def test_outlines_of_an_l_with_courtyard() -> None:
    lab = np.zeros((120, 120), np.int32)
    lab[10:110, 10:110] = 1
    lab[40:70, 40:70] = 0  # courtyard
    lab[10:30, 80:110] = 0  # notch -> L-ish
    t = Affine(0.1, 0, 1000, 0, -0.1, 2000)
    polys, keys = outlines(
        lab,
        t,
        simplify_m=0.2,
        regularise_outline=True,
        tolerance_m=0.5,
        right_angle_tolerance_deg=15,
    )
    assert list(keys) == [1] and len(polys[0].interiors) == 1
    assert polys[0].area == pytest.approx(100 - 9 - 6, abs=0.2)


def test_ids_are_stable_and_unique() -> None:
    a = [box(0, 0, 10, 10), box(20, 0, 30, 10)]
    b = [box(20.01, 0, 30, 10.02), box(0, 0, 10, 10)]
    assert building_ids(a) == building_ids(b)[::-1]
    inner = [box(0, 0, 30, 30).difference(box(10, 10, 20, 20)), box(11, 11, 19, 19)]
    ids = building_ids(inner)
    assert ids[1] == ids[0] + "-2"


def test_global_window_grid_makes_overlapping_tiles_agree() -> None:
    rng = np.random.default_rng(1)
    full = (rng.random((1, 150, 150)) > 0.5).astype(np.float32)
    card = _card()
    a = predict(
        full[:, :100, :100], np.ones((100, 100), bool), card, _session(), origin_px=(1000, 2000)
    )
    b = predict(
        full[:, 37:, 41:], np.ones((113, 109), bool), card, _session(), origin_px=(1037, 2041)
    )
    # a region whose contributing windows lie inside both stacks
    np.testing.assert_array_equal(a[:, 72:80, 72:80], b[:, 35:43, 31:39])
