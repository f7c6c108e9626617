"""Cross-check behaviour with imperfect (segmentation-like) detections, and the scoring of
pipeline detections against a sample's truth (metres, EPSG:32633)."""

from __future__ import annotations

import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from rasterio.transform import from_origin

from pipeline.crosscheck import CrosscheckParams, crosscheck, zonal
from pipeline.crosscheck.classify import classify
from pipeline.crosscheck.diagnose import cause_counts, diagnose
from pipeline.crosscheck.drift import estimate_drift
from pipeline.crosscheck.evaluate import score, truth_links
from pipeline.crosscheck.heights import separate_records
from pipeline.crosscheck.matching import overlaps, translate_each
from pipeline.crosscheck.zonal import part_heights

CRS = "EPSG:32633"
X0, Y0 = 500_000.0, 5_000_000.0


def box(x: float, y: float, w: float = 10.0, h: float = 8.0) -> shapely.Polygon:
    return shapely.box(X0 + x, Y0 + y, X0 + x + w, Y0 + y + h)


def test_missing_corner_is_not_an_offset() -> None:
    # a 20 x 8 m record; the detection lacks a 3 m end and sits 0.3 m off: its centroid
    # moves 1.8 m, and shifting the record by that lifts the IoU only from 0.82 to 0.85
    rec = np.array([box(0, 0, 20, 8), box(100, 0, 20, 8)])
    det = np.array([box(-0.3, 0, 17, 8), box(101.5, 0, 20, 8)])  # second: a true 1.5 m offset
    cls = classify(det, rec, overlaps(det, rec), np.ones(2), CrosscheckParams())
    assert cls.rec_class.tolist() == ["matched", "offset"]
    assert np.hypot(cls.rec_offset_e[0], cls.rec_offset_n[0]) == pytest.approx(1.8)
    # without the test of what the shift explains, the corner would read as an offset
    loose = CrosscheckParams(offset_explained_ratio=1e-9)
    cls = classify(det, rec, overlaps(det, rec), np.ones(2), loose)
    assert cls.rec_class.tolist() == ["offset", "offset"]


def test_bleed_into_a_neighbour_is_not_an_offset() -> None:
    # terraced pairs (6 x 10 m house against a 10 x 10 m one). At x = 0 the detection of
    # the small house runs 1 m into its neighbour and lacks 0.7 m of its far end: its
    # centroid moves 0.85 m and the shift lifts the IoU from 0.76 to 0.95, yet the record is
    # right. At x = 100 the record is 1.5 m off and the detection bleeds 0.3 m: an offset.
    rec = np.array([box(0, 0, 6, 10), box(6, 0, 10, 10), box(98.5, 0, 6, 10), box(106, 0, 10, 10)])
    det = np.array(
        [box(0.7, 0, 6.3, 10), box(7, 0, 9, 10), box(100, 0, 6.3, 10), box(106.3, 0, 9.7, 10)]
    )
    cls = classify(det, rec, overlaps(det, rec), np.ones(4), CrosscheckParams())
    assert cls.rec_class.tolist() == ["matched", "matched", "offset", "matched"]
    assert cls.rec_offset_e[2] == pytest.approx(-1.65)


def _terraces(n_rows: int, shift: tuple[float, float]):
    """Rows of 4 terraced houses: one detection per row, one record per house (+ shift)."""
    dets, recs = [], []
    for k in range(n_rows):
        y = k * 30.0
        dets.append(box(0, y, 32, 9))
        recs += [box(8 * i + shift[0], y + shift[1], 8, 9) for i in range(4)]
    return np.array(dets), np.array(recs)


def test_drift_from_merged_rows_without_any_clean_pair() -> None:
    dets, recs = _terraces(8, (1.2, -0.7))
    d = estimate_drift(dets, recs, CrosscheckParams())
    assert d.estimate.estimated and d.estimate.pairs == 8
    assert (d.estimate.east_m, d.estimate.north_m) == pytest.approx((1.2, -0.7))
    lo, hi = d.estimate.east_ci_m
    assert lo - 1e-6 <= 1.2 <= hi + 1e-6


def test_drift_groups_need_agreeing_unions() -> None:
    # a row detection that also holds an unrecorded 32 x 20 m yard: its union disagrees
    dets, recs = _terraces(6, (0.5, 0.5))
    dets[0] = shapely.union(dets[0], box(0, -20, 32, 20))
    d = estimate_drift(dets, recs, CrosscheckParams(drift_min_iou=0.5))
    assert d.estimate.pairs == 5
    assert (d.estimate.east_m, d.estimate.north_m) == pytest.approx((0.5, 0.5))


def _ndsm(path: Path, heights: list[tuple[shapely.Polygon, float]]) -> Path:
    """A 0.5 m nDSM over the test area with given heights inside polygons (0 elsewhere)."""
    from rasterio import features

    transform = from_origin(X0 - 10, Y0 + 60, 0.5, 0.5)
    shape = (140, 140)
    arr = np.zeros(shape, np.float32)
    for geom, h in heights:
        mask = features.geometry_mask([geom], shape, transform, invert=True)
        arr[mask] = h
    with rasterio.open(
        path, "w", driver="GTiff", width=shape[1], height=shape[0], count=1,
        dtype="float32", crs=CRS, transform=transform, nodata=np.nan,
    ) as dst:  # fmt: skip
        dst.write(arr, 1)
    return path


def test_part_heights_percentile_and_empty(tmp_path: Path) -> None:
    nd = _ndsm(tmp_path / "ndsm.tif", [(box(0, 0, 10, 10), 6.0), (box(10, 0, 10, 10), 12.0)])
    parts = np.array([box(0, 0, 10, 10), box(5, 0, 10, 10), shapely.Polygon(), None])
    h = part_heights(parts, nd, 70)
    assert h[0] == pytest.approx(6.0) and h[1] == pytest.approx(12.0)
    assert np.isnan(h[2:]).all()
    # overlapping parts are each measured whole
    h = part_heights(np.array([box(0, 0, 20, 10), box(10, 0, 10, 10)]), nd, 20)
    assert h.tolist() == pytest.approx([6.0, 12.0])
    # parts outside the raster get no height
    assert np.isnan(part_heights(np.array([box(500, 500)]), nd, 70)).all()


def test_part_heights_in_chunks_equal_one_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(3)
    cells = [(box(x, y, 5, 5), float(h)) for (x, y), h in zip(
        np.stack(np.meshgrid(np.arange(0, 40, 5), np.arange(0, 20, 5)), -1).reshape(-1, 2),
        rng.uniform(3, 20, 32), strict=True,
    )]  # fmt: skip
    nd = _ndsm(tmp_path / "ndsm.tif", cells)
    parts = np.array([box(x, y, 7.5, 6) for x, y in rng.uniform(0, 30, (40, 2))])
    whole = part_heights(parts, nd, 70)
    assert np.isfinite(whole).sum() >= 30
    # chunks of 16 px (a tenth of the raster a side): the same heights from many reads
    monkeypatch.setattr(zonal, "CHUNK_PX", 16)
    np.testing.assert_array_equal(part_heights(parts, nd, 70), whole)


def test_merged_records_measured_in_their_own_part(tmp_path: Path) -> None:
    # the segmentation merged a 6 m and a 12 m house; the blob's height (10 m) fits only one
    a, b = box(0, 0, 10, 10), box(10, 0, 10, 10)
    nd = _ndsm(tmp_path / "ndsm.tif", [(a, 6.0), (b, 12.0)])
    dets = gpd.GeoDataFrame({"id": ["d"], "height": [10.0]}, geometry=[box(0, 0, 20, 10)], crs=CRS)
    recs = gpd.GeoDataFrame(
        {"record_id": ["a", "b"], "record_height": [6.2, 11.2]}, geometry=[a, b], crs=CRS
    )
    whole = crosscheck(dets, recs).records
    assert whole["status"].tolist() == ["merged", "merged"]
    assert whole["height_mismatch"].tolist() == [True, False]  # 10 vs 6.2 m
    parts = crosscheck(dets, recs, ndsm=nd)
    assert parts.records["measured_height"].tolist() == pytest.approx([6.0, 12.0])
    assert not parts.records["height_mismatch"].any()
    # records of different heights, each measured under its own footprint: the register's
    # two buildings, merged by the segmentation; the detection still covers both
    assert parts.records["status"].tolist() == ["matched", "matched"]
    assert parts.buildings["match"].tolist() == ["merged"]
    assert parts.report.record_counts.merged == 0 and parts.report.record_counts.matched == 2
    # a register that splits one two-level building gives both parts the whole's height:
    # the detection's reading supports them, so no mismatch either, and they stay merged
    recs["record_height"] = [10.2, 10.2]
    split = crosscheck(dets, recs, ndsm=nd).records
    assert split["measured_height"].tolist() == pytest.approx([10.0, 10.0])
    assert not split["height_mismatch"].any()
    assert split["status"].tolist() == ["merged", "merged"]
    # records of one height that both readings contradict: merged, both mismatches
    recs["record_height"] = [3.0, 3.5]
    wrong = crosscheck(dets, recs, ndsm=nd).records
    assert wrong["status"].tolist() == ["merged", "merged"]
    assert wrong["height_mismatch"].tolist() == [True, True]
    # separate buildings by the register's heights, each judged in its own part only: a
    # 10.2 m record over the 6 m house is wrong even though the blob reads 10 m
    recs["record_height"] = [10.2, 3.0]
    wrong = crosscheck(dets, recs, ndsm=nd).records
    assert wrong["status"].tolist() == ["matched", "matched"]
    assert wrong["measured_height"].tolist() == pytest.approx([6.0, 12.0])
    assert wrong["height_mismatch"].tolist() == [True, True]


def test_one_to_one_record_measured_in_its_own_part(tmp_path: Path) -> None:
    # the segmentation joined an unrecorded 12 m shed (5 m of 19 m: 26 % of the detection,
    # under extended_ratio) to a recorded 6 m house: the detection's 12 m belongs to the
    # shed, the house's part is 6 m
    house, shed = box(0, 0, 14, 10), box(14, 0, 5, 10)
    nd = _ndsm(tmp_path / "ndsm.tif", [(house, 6.0), (shed, 12.0)])
    dets = gpd.GeoDataFrame({"id": ["d"], "height": [12.0]}, geometry=[box(0, 0, 19, 10)], crs=CRS)
    recs = gpd.GeoDataFrame({"record_id": ["h"], "record_height": [6.2]}, geometry=[house], crs=CRS)
    assert crosscheck(dets, recs).records["height_mismatch"].tolist() == [True]
    res = crosscheck(dets, recs, ndsm=nd)
    assert res.records["status"].tolist() == ["matched"]
    assert res.buildings["match"].tolist() == ["matched"]
    assert res.records["measured_height"].tolist() == pytest.approx([6.0])
    assert not res.records["height_mismatch"].any()
    # the detection as a whole still disagrees with the record
    assert res.buildings["height_mismatch"].tolist() == [True]
    # a record both readings contradict stays a mismatch; without a record height the
    # detection's height is kept
    recs["record_height"] = [20.0]
    assert crosscheck(dets, recs, ndsm=nd).records["height_mismatch"].tolist() == [True]
    recs["record_height"] = [np.nan]
    res = crosscheck(dets, recs, ndsm=nd)
    assert res.records["measured_height"].tolist() == pytest.approx([12.0])


def _unrecorded(folder: Path, building_id: int) -> Path:
    """A sample's discrepancy list with one building lacking a record (kind ``missing``)."""
    disc = folder / "discrepancies.json"
    entry = {"record_id": None, "building_ids": [building_id], "kind": "missing", "offset_m": None}
    disc.write_text(
        json.dumps({"crs": CRS, "records_shift_m": [0.0, 0.0], "discrepancies": [entry]})
    )
    return disc


def test_extended_detection_holds_an_unrecorded_building(tmp_path: Path) -> None:
    # an unrecorded 12 m building (9 m of 23 m: 39 % of the detection) joined to a recorded
    # 6 m house: the detection is 'extended', the house's record 'matched' and measured in
    # its own part alone; the unrecorded part counts as the sample kind 'missing'
    house, annex = box(0, 0, 14, 10), box(14, 0, 9, 10)
    nd = _ndsm(tmp_path / "ndsm.tif", [(house, 6.0), (annex, 12.0)])
    dets = gpd.GeoDataFrame({"id": ["d"], "height": [12.0]}, geometry=[box(0, 0, 23, 10)], crs=CRS)
    recs = gpd.GeoDataFrame({"record_id": ["h"], "record_height": [6.2]}, geometry=[house], crs=CRS)
    res = crosscheck(dets, recs, ndsm=nd)
    assert res.buildings["match"].tolist() == ["extended"]
    assert res.buildings["record_id"].tolist() == ["h"]
    assert res.records["status"].tolist() == ["matched"]
    assert res.records["measured_height"].tolist() == pytest.approx([6.0])
    # its height includes what the record lacks: no mismatch claimed for the detection, and
    # no own offset (its centroid moved with the unrecorded part)
    assert res.buildings["height_mismatch"].tolist() == [False]
    assert np.isnan(res.buildings["offset_e"].iloc[0])
    assert res.report.detection_counts.extended == 1
    assert res.report.ids.detections["extended"] == ["d"]
    # the unrecorded part: the annex beyond the house grown by 0.5 m, 8.5 x 10 m
    u = res.unrecorded
    assert u[["detection_id", "match"]].values.tolist() == [["d", "extended"]]
    assert u["area_m2"].tolist() == pytest.approx([85.0])
    assert shapely.equals(u.geometry.iloc[0], box(14.5, 0, 8.5, 10))
    recs["record_height"] = [np.nan]  # without a record height: still its own part
    assert crosscheck(dets, recs, ndsm=nd).records["measured_height"].tolist() == [6.0]
    # the same with a record for the annex too is a merged pair; a part another record covers
    # is not unrecorded
    both = gpd.GeoDataFrame(
        {"record_id": ["h", "a"], "record_height": [6.2, 12.0]}, geometry=[house, annex], crs=CRS
    )
    assert crosscheck(dets, both).buildings["match"].tolist() == ["merged"]
    half = gpd.GeoDataFrame(
        {"record_id": ["h", "a"], "record_height": [6.2, 12.0]},
        # the annex in a record reaching beyond the detection (45 % inside)
        geometry=[house, box(14, -12, 9, 22)],
        crs=CRS,
    )
    # no other detection in that record: merged (the segmentation found part of it), not
    # a matched house beside a demolished record
    got = crosscheck(dets, half)
    assert got.buildings["match"].tolist() == ["merged"]
    assert got.records["status"].tolist() == ["merged", "merged"]
    # the rest of that record detected on its own: not merged (45 % < contain_ratio)
    rest = gpd.GeoDataFrame(
        {"id": ["d", "d2"], "height": [12.0, 12.0]},
        geometry=[box(0, 0, 23, 10), box(14, -12, 9, 12)],
        crs=CRS,
    )
    assert crosscheck(rest, half).buildings["match"].tolist() == ["matched", "matched"]
    off = crosscheck(dets, recs, params=CrosscheckParams(extended_ratio=None))
    assert off.buildings["match"].tolist() == ["matched"]  # IoU 0.61
    # scored against a truth where the annex is an unrecorded building
    truth = gpd.GeoDataFrame({"id": [1, 2]}, geometry=[house, annex], crs=CRS)
    miss = score(res, _unrecorded(tmp_path, 2), truth)["kinds"]["missing"]
    assert (miss["tp"], miss["precision"], miss["recall"]) == (1, 1.0, 1.0)


def test_split_record_measured_in_its_part(tmp_path: Path) -> None:
    # one two-level building (12 m over 70 %, 4 m over 30 %) that the segmentation cut at the
    # level change; its record carries the whole roof's LoD1.2 height (p70: 12 m), which the
    # detections' area-weighted mean (9.6 m) misses
    upper, lower = box(0, 0, 14, 10), box(14, 0, 6, 10)
    nd = _ndsm(tmp_path / "ndsm.tif", [(upper, 12.0), (lower, 4.0)])
    dets = gpd.GeoDataFrame(
        {"id": ["u", "l"], "height": [12.0, 4.0]}, geometry=[upper, lower], crs=CRS
    )
    recs = gpd.GeoDataFrame(
        {"record_id": ["r"], "record_height": [12.2]}, geometry=[box(0, 0, 20, 10)], crs=CRS
    )
    whole = crosscheck(dets, recs).records
    assert whole["status"].tolist() == ["split"]
    assert whole["measured_height"].tolist() == pytest.approx([9.6])
    assert whole["height_mismatch"].tolist() == [True]
    res = crosscheck(dets, recs, ndsm=nd).records
    assert res["measured_height"].tolist() == pytest.approx([12.0])
    assert res["height_mismatch"].tolist() == [False]
    # a register that merged a 12 m and a 4 m building into one record of their
    # area-weighted height keeps that reading
    recs["record_height"] = [9.5]
    res = crosscheck(dets, recs, ndsm=nd).records
    assert res["measured_height"].tolist() == pytest.approx([9.6])
    assert res["height_mismatch"].tolist() == [False]


def test_separate_records_by_their_heights() -> None:
    # detection 0: records 0-1 (6 and 12 m); detection 1: records 2-4, of which 3 and 4 carry
    # one height (a register-split building beside a 5 m house: only the house is separate);
    # detection 2: records 5-6, record 6 without a height; detection 3: records 7-8, 1.5 m
    # apart, within tolerance of each other; links given out of order
    link_det = np.array([1, 0, 0, 1, 1, 2, 2, 3, 3])
    link_rec = np.array([2, 0, 1, 3, 4, 5, 6, 7, 8])
    rec_h = np.array([6.0, 12.0, 5.0, 15.0, 15.4, 6.0, np.nan, 6.0, 7.5])
    tol = np.maximum(1.5, 0.1 * np.nan_to_num(rec_h))
    ok = separate_records(link_det, link_rec, rec_h, tol)
    assert ok.tolist() == [True, True, True] + [False] * 6
    # a wider tolerance (heights from storeys) joins 6 and 9 m records
    tol[:2] = [3.5, 3.5]
    rec_h[1] = 9.0
    assert separate_records(link_det, link_rec, rec_h, tol)[:2].tolist() == [False, False]
    # ... unless both give storeys (2 and 3): two counts of one register compare exactly;
    # a storey count against a height keeps the storey's tolerance
    storeys = np.full(len(rec_h), np.nan)
    storeys[:2] = [2, 3]
    assert separate_records(link_det, link_rec, rec_h, tol, storeys)[:2].tolist() == [True] * 2
    storeys[:2] = [3, np.nan]
    assert separate_records(link_det, link_rec, rec_h, tol, storeys)[:2].tolist() == [False] * 2
    storeys[:2] = [3, 3]  # one count on both: a register that split one building
    assert separate_records(link_det, link_rec, rec_h, tol, storeys)[:2].tolist() == [False] * 2
    assert not separate_records(link_det[:0], link_rec[:0], rec_h, tol).any()


def test_score_and_diagnose_with_own_detections(tmp_path: Path) -> None:
    """Detections with their own ids: linked to truth buildings, errors attributed."""
    truth_geoms = [box(40 * i, 0) for i in range(6)] + [box(0, 40), box(10, 40)]
    truth = gpd.GeoDataFrame(
        {"id": list(range(1, 9)), "height": [8.0] * 8}, geometry=truth_geoms, crs=CRS
    )
    # records for buildings 1-5 and one for each of 7 and 8; building 6 has no record
    recs = gpd.GeoDataFrame(
        {"record_id": [f"R{i}" for i in [1, 2, 3, 4, 5, 7, 8]], "record_height": 8.0},
        geometry=[truth_geoms[i] for i in [0, 1, 2, 3, 4, 6, 7]],
        crs=CRS,
    )
    # the segmentation: 1-4 fine, 5 missed, 6 found (not recorded), 7+8 merged, a tree
    det_geoms = [*truth_geoms[:4], truth_geoms[5], box(0, 40, 20, 8), box(300, 300, 5, 5)]
    dets = gpd.GeoDataFrame(
        {"id": [f"d{i}" for i in range(7)], "height": 8.0}, geometry=det_geoms, crs=CRS
    )
    disc = _unrecorded(tmp_path, 6)
    assert truth_links(dets, truth) == {f"d{i}": str(i + 1) for i in range(4)} | {"d4": "6"}
    res = crosscheck(dets, recs)
    s = score(res, disc, truth)
    miss = s["kinds"]["missing"]
    assert miss["tp"] == 1 and miss["false_positives"] == ["det:d6"]  # the tree
    assert s["kinds"]["demolished"]["false_positives"] == ["R5"]  # building 5 not detected
    assert s["kinds"]["split"]["false_positives"] == ["R7", "R8"]  # 7 + 8 merged by the seg
    rows = diagnose(res, s, disc, truth)
    assert cause_counts(rows) == {
        "segmentation:false_detection": 1,
        "segmentation:merged": 2,
        "segmentation:missed": 1,
    }


def test_noisy_outline_offsets_unchanged() -> None:
    """Real offsets survive segmentation-like outline noise (+-0.3 m edges)."""
    rng = np.random.default_rng(3)
    n = 40
    xs = (np.arange(n) % 8) * 40.0
    ys = (np.arange(n) // 8) * 40.0
    rec = np.array([box(x, y, 14, 9) for x, y in zip(xs, ys, strict=True)])
    off = np.zeros((n, 2))
    off[::5] = [2.0, 0.0]  # 8 offsets of 2 m
    det = translate_each(rec, -off[:, 0], -off[:, 1])
    det = shapely.buffer(det, rng.uniform(-0.3, 0.3, n), join_style="mitre")
    cls = classify(det, rec, overlaps(det, rec), np.ones(n), CrosscheckParams())
    assert ((cls.rec_class == "offset") == (off[:, 0] > 0)).all()
