"""Overlaps, drift and classification on small hand-made footprints (metres, EPSG:32633)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import shapely.affinity
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.crosscheck import CrosscheckParams
from pipeline.crosscheck.classify import classify
from pipeline.crosscheck.coverage import covered_ratio
from pipeline.crosscheck.drift import estimate_drift, median_ci
from pipeline.crosscheck.heights import compare_heights, height_tolerance
from pipeline.crosscheck.matching import mutual_best, overlaps, translate_each


def box(x: float, y: float, w: float = 10.0, h: float = 8.0) -> shapely.Polygon:
    return shapely.box(x, y, x + w, y + h)


def test_overlaps_ratios_both_ways() -> None:
    det = np.array([box(0, 0, 10, 10), box(100, 0)])
    rec = np.array([box(5, 0, 10, 10), box(10, 0, 5, 10), box(300, 0)])  # second only touches
    ov = overlaps(det, rec)
    assert ov.det.tolist() == [0] and ov.rec.tolist() == [0]
    assert ov.inter_m2[0] == pytest.approx(50.0)
    assert ov.iou[0] == pytest.approx(50 / 150)
    assert ov.det_ratio[0] == pytest.approx(0.5) and ov.rec_ratio[0] == pytest.approx(0.5)
    empty = overlaps(det, np.array([], dtype=object))
    assert len(empty) == 0


def test_overlaps_agree_with_geopandas_overlay() -> None:
    """Many-to-many pairs and intersection areas equal geopandas.overlay's (an independent
    implementation) on rotated, overlapping footprints; edge-touching pairs excluded by both."""
    gpd = pytest.importorskip("geopandas")
    rng = np.random.default_rng(7)
    n = 400
    cx, cy = rng.uniform(0, 300, (2, n))
    det = np.array(
        [
            shapely.affinity.rotate(box(x, y, *rng.uniform(4, 15, 2)), a)
            for x, y, a in zip(cx, cy, rng.uniform(0, 90, n), strict=True)
        ]
    )
    rec = translate_each(det, rng.normal(0, 3, n), rng.normal(0, 3, n))
    # a detection and a record that only touch along an edge
    det = np.concatenate([det, [box(1000, 0, 5, 5)]])
    rec = np.concatenate([rec, [box(1005, 0, 5, 5)]])
    ov = overlaps(det, rec)
    a = gpd.GeoDataFrame({"det": np.arange(len(det))}, geometry=list(det))
    b = gpd.GeoDataFrame({"rec": np.arange(len(rec))}, geometry=list(rec))
    inter = gpd.overlay(a, b, how="intersection", keep_geom_type=True)
    inter = inter[inter.area > 0].sort_values(["det", "rec"])
    assert len(ov) > n  # neighbours overlap too, not only each record's own detection
    assert ov.det.tolist() == inter["det"].tolist()
    assert ov.rec.tolist() == inter["rec"].tolist()
    np.testing.assert_allclose(ov.inter_m2, inter.area.to_numpy(), rtol=1e-9, atol=1e-9)


def test_translate_each_and_mutual_best() -> None:
    g = np.array([box(0, 0), shapely.Polygon(), box(0, 0, 1, 1)])
    moved = translate_each(g, np.array([1.0, 5.0, -2.0]), np.array([2.0, 5.0, 0.5]))
    assert shapely.equals(moved[0], box(1, 2)) and moved[1].is_empty
    assert shapely.equals(moved[2], box(-2, 0.5, 1, 1))
    # det 0 prefers rec 1, rec 1 prefers det 0; det 1 prefers rec 1 too but is not its best
    mb = mutual_best(np.array([0, 0, 1]), np.array([0, 1, 1]), np.array([0.2, 0.9, 0.5]), 2, 2)
    assert mb.tolist() == [False, True, False]


def _scene(shift=(0.0, 0.0)):
    """Detections and records with one of each class; records moved by ``shift``."""
    dets, recs, truth_d, truth_r = [], [], [], []
    # 30 matched on a grid (jitter-free), so the drift is well determined
    for i in range(30):
        x, y = (i % 6) * 40.0, (i // 6) * 40.0
        dets.append(box(x, y))
        truth_d.append("matched")
        recs.append(box(x, y))
        truth_r.append("matched")
    y0 = 300.0
    dets.append(box(0, y0))
    truth_d.append("offset")  # offset by 2.5 m east
    recs.append(box(2.5, y0))
    truth_r.append("offset")
    dets += [box(40, y0, 5, 8), box(45, y0, 5, 8)]
    truth_d += ["split", "split"]
    recs.append(box(40, y0))
    truth_r.append("split")  # one record, two detections
    dets.append(box(80, y0))
    truth_d.append("merged")  # one detection, two records
    recs += [box(80, y0, 5, 8), box(85, y0, 5, 8)]
    truth_r += ["merged", "merged"]
    dets.append(box(120, y0))
    truth_d.append("new")
    recs.append(box(160, y0))
    truth_r.append("missing")
    recs.append(box(1000, 1000))
    truth_r.append("out_of_coverage")
    # an L-shaped record, a square detection: 35 % of it lies outside the record (the inner
    # corner filled: an extension the register lacks); the record lies 76 % inside it
    dets.append(box(200, y0, 10, 10))
    truth_d.append("extended")
    recs.append(shapely.union(box(200, y0, 4, 10), box(200, y0, 16, 3)))
    truth_r.append("matched")
    # a record of which the survey sees only 40 % (a partial demolition, a poor detection)
    dets.append(box(280, y0, 10, 4))
    truth_d.append("changed")
    recs.append(box(280, y0, 10, 10))
    truth_r.append("changed")
    # a 100 m2 record seen as its building (IoU 0.8) plus a 6 m2 roof piece cut off by the
    # segmentation: the record is matched, the piece is a part of it, not a second building
    dets += [box(240, y0, 10, 8), box(243, y0 + 8.5, 4, 1.5)]
    truth_d += ["matched", "part"]
    recs.append(box(240, y0, 10, 10))
    truth_r.append("matched")
    recs = translate_each(
        np.array(recs), np.full(len(recs), shift[0]), np.full(len(recs), shift[1])
    )
    return np.array(dets), recs, np.array(truth_d), np.array(truth_r)


def test_classify_every_class() -> None:
    dets, recs, truth_d, truth_r = _scene()
    coverage = shapely.box(-50, -50, 400, 400)
    ov = overlaps(dets, recs)
    cls = classify(dets, recs, ov, covered_ratio(recs, coverage), CrosscheckParams())
    assert cls.det_class.tolist() == truth_d.tolist()
    assert cls.rec_class.tolist() == truth_r.tolist()
    off = np.flatnonzero(truth_d == "offset")[0]
    assert (cls.det_offset_e[off], cls.det_offset_n[off]) == pytest.approx((2.5, 0.0))
    merged = np.flatnonzero(truth_d == "merged")[0]
    assert cls.det_iou[merged] == pytest.approx(1.0)
    assert np.isnan(cls.det_iou[truth_d == "new"]).all()
    # the part names its building's record, with its own IoU; the record keeps its partner
    part = np.flatnonzero(truth_d == "part")[0]
    rec = cls.det_partner[part]
    assert cls.det_iou[part] == pytest.approx(0.06)
    assert cls.rec_partner[rec] == part - 1 and cls.rec_iou[rec] == pytest.approx(0.8)


def test_fragments_do_not_split_a_record() -> None:
    y0 = 0.0
    rec = np.array([box(0, y0, 10, 10)])
    halves = [box(0, y0, 5, 8.5), box(5, y0, 5, 8.5)]
    fragment = box(3, y0 + 9, 4, 1)  # 4 m2: 4 % of the record
    params = CrosscheckParams()
    # two halves (42.5 % each) split the record; the fragment inside it belongs to the split
    dets = np.array([*halves, fragment])
    cls = classify(dets, rec, overlaps(dets, rec), np.ones(1), params)
    assert cls.rec_class.tolist() == ["split"]
    assert cls.det_class.tolist() == ["split", "split", "split"]
    # one half and the fragment: no split; the half is the record's 1:1 partner (IoU 0.425:
    # changed), the fragment a part of it
    dets = np.array([halves[0], fragment])
    cls = classify(dets, rec, overlaps(dets, rec), np.ones(1), params)
    assert cls.rec_class.tolist() == ["changed"]
    assert cls.det_class.tolist() == ["changed", "part"]
    # a fragment inside a record of a merged group is a part of that building too
    recs = np.array([box(0, y0, 10, 10), box(10, y0, 10, 10)])
    dets = np.array([box(0, y0, 20, 8), box(3, y0 + 8.5, 4, 1.5)])
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert cls.rec_class.tolist() == ["merged", "merged"]
    assert cls.det_class.tolist() == ["merged", "part"]
    assert cls.det_partner[1] == 0
    # fragment_ratio 0 counts every detection inside the record
    zero = params.model_copy(update={"fragment_ratio": 0.0})
    dets = np.array([halves[0], fragment])
    cls = classify(dets, rec, overlaps(dets, rec), np.ones(1), zero)
    assert cls.rec_class.tolist() == ["split"]
    assert cls.det_class.tolist() == ["split", "split"]


def test_a_record_partly_inside_a_detection_of_another_record_is_merged_not_missing() -> None:
    """One building the register splits in two (records A, B), of which the segmentation
    found A and 40 % of B: B is no demolition candidate but part of the detection's group
    (seed 902 of the cross-check bench, a courtyard building on a slope). B's own detection,
    or less than ``min_overlap_ratio`` of it inside, leaves the classes as they were."""
    params = CrosscheckParams()
    recs = np.array([box(0, 0, 10, 10), box(10, 0, 10, 10)])
    found = box(0, 0, 14, 10)  # A whole, 40 % of B
    dets = np.array([found])
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert cls.det_class.tolist() == ["merged"]
    assert cls.rec_class.tolist() == ["merged", "merged"]
    assert cls.rec_partner.tolist() == [0, 0]
    assert cls.det_iou[0] == pytest.approx(140 / 200)
    # B has a detection of its own: A's detection reaching into it merges nothing
    dets = np.array([found, box(14, 0, 6, 10)])
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert cls.det_class.tolist() == ["matched", "matched"]
    assert cls.rec_class.tolist() == ["matched", "matched"]
    # 25 % of B inside (below min_overlap_ratio 0.3): B is missing, A matched
    dets = np.array([box(0, 0, 12.5, 10)])
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert cls.det_class.tolist() == ["matched"]
    assert cls.rec_class.tolist() == ["matched", "missing"]
    # no record mostly inside (40 % of each): a detection across two records' edges merges
    # nothing; it pairs with one record, the other stays missing
    dets = np.array([box(6, 0, 8, 10)])
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert "merged" not in cls.det_class.tolist() + cls.rec_class.tolist()
    assert cls.rec_class.tolist()[1] == "missing"


def test_a_record_inside_a_piece_of_a_split_record_is_merged_not_missing() -> None:
    """Record A (20 x 10 m) detected in two pieces, the second of which also covers all of
    the small record B beside A (seed 1204 of the cross-check bench): A is split, and B,
    lying wholly inside a detection, is covered with A, not a demolition candidate. Without
    that detection B would be missing."""
    params = CrosscheckParams()
    recs = np.array([box(0, 0, 20, 10), box(20, 2, 6, 6)])
    dets = np.array([box(0, 0, 11, 10), box(11, 0, 16, 10)])
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert cls.rec_class.tolist() == ["split", "merged"]
    assert cls.det_class.tolist() == ["split", "split"]
    assert cls.rec_partner.tolist() == [0, 1]
    assert cls.det_partner[1] == 0  # the larger intersection names the piece's record
    dets = dets[:1]
    cls = classify(dets, recs, overlaps(dets, recs), np.ones(2), params)
    assert cls.rec_class.tolist()[1] == "missing"


def test_drift_recovered_with_ci() -> None:
    dets, recs, truth_d, _ = _scene(shift=(1.2, -0.7))
    rng = np.random.default_rng(0)
    jitter = rng.normal(0, 0.1, (len(recs), 2))
    recs = translate_each(recs, jitter[:, 0], jitter[:, 1])
    d = estimate_drift(dets, recs, CrosscheckParams())
    e = d.estimate
    assert e.estimated and e.pairs >= 30
    assert abs(e.east_m - 1.2) < 0.1 and abs(e.north_m + 0.7) < 0.1
    assert e.east_ci_m[0] <= 1.2 <= e.east_ci_m[1]
    assert e.north_ci_m[0] <= -0.7 <= e.north_ci_m[1]
    # with the drift removed the scene classifies as before
    moved = translate_each(recs, np.full(len(recs), -e.east_m), np.full(len(recs), -e.north_m))
    cls = classify(dets, moved, overlaps(dets, moved), np.ones(len(recs)), CrosscheckParams())
    assert cls.det_class.tolist() == truth_d.tolist()


def test_large_drift_found_by_iterating() -> None:
    dets, recs, _, _ = _scene(shift=(4.0, 3.0))  # IoU of a 10x8 box drops to ~0.3
    d = estimate_drift(dets, recs, CrosscheckParams(drift_min_iou=0.2, drift_iterations=3))
    assert d.estimate.east_m == pytest.approx(4.0) and d.estimate.north_m == pytest.approx(3.0)


def test_too_few_pairs_means_no_drift() -> None:
    dets = np.array([box(0, 0)])
    d = estimate_drift(dets, dets, CrosscheckParams())
    assert not d.estimate.estimated and d.shift_m == (0.0, 0.0)


@settings(max_examples=30, deadline=None)
@given(st.integers(min_value=5, max_value=400), st.integers(min_value=0, max_value=2**31))
def test_median_ci_brackets_sample_median(n: int, seed: int) -> None:
    x = np.random.default_rng(seed).normal(0, 1, n)
    lo, hi = median_ci(x, 0.95)
    assert lo <= np.median(x) <= hi


def test_median_ci_coverage() -> None:
    rng = np.random.default_rng(1)
    hits = [
        lo <= 0.0 <= hi for lo, hi in (median_ci(rng.normal(0, 1, 40), 0.95) for _ in range(2000))
    ]
    assert 0.94 <= np.mean(hits) <= 0.985  # order statistics are conservative


def test_height_tolerance_rule() -> None:
    params = CrosscheckParams()
    rh = np.array([10.0, 30.0, 12.0, np.nan])
    tol = height_tolerance(
        rh, np.array([np.nan, np.nan, 4.0, np.nan]), np.array([0, 0, 1, 0], bool), params
    )
    assert tol[:3] == pytest.approx([1.5, 3.0, 3.0])  # 10 %, and one 3 m storey for levels
    delta, mis = compare_heights(np.array([11.6, 32.9, 14.9, 5.0]), rh, tol)
    assert mis.tolist() == [True, False, False, False]  # unknown record height: no mismatch
    assert delta[0] == pytest.approx(1.6) and np.isnan(delta[3])


def test_covered_ratio() -> None:
    cov = shapely.box(0, 0, 100, 100)
    r = covered_ratio(np.array([box(10, 10), box(95, 0, 10, 10), box(200, 200)]), cov)
    assert r.tolist() == pytest.approx([1.0, 0.5, 0.0])
    assert covered_ratio(np.array([box(0, 0)]), None).tolist() == [1.0]
