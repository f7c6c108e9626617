"""End-to-end cross-check: outputs, report, coverage, bad input, and the synthetic sample."""

from __future__ import annotations

import json
from pathlib import Path

import geopandas as gpd
import jsonschema
import numpy as np
import pytest
import rasterio
import shapely
from rasterio.transform import from_origin

from pipeline.crosscheck import (
    CrosscheckParams,
    CrosscheckReport,
    RecordsMapping,
    RecordsOutsideSurveyError,
    crosscheck,
    read_records,
    write_report,
)
from pipeline.crosscheck.coverage import coverage_from_raster
from pipeline.crosscheck.evaluate import score
from pipeline.errors import CRSError, InputDataError, UserInputError
from pipeline.io.vector import read_layer, write_gpkg

CRS = "EPSG:32633"
X0, Y0 = 500_000.0, 5_000_000.0


def _frames(n: int = 20, shift=(0.0, 0.0)) -> tuple[gpd.GeoDataFrame, gpd.GeoDataFrame]:
    xs = X0 + (np.arange(n) % 5) * 30.0
    ys = Y0 + (np.arange(n) // 5) * 30.0
    geoms = shapely.box(xs, ys, xs + 12, ys + 9)
    dets = gpd.GeoDataFrame(
        {"id": [f"b{i}" for i in range(n)], "height": np.linspace(4, 20, n)},
        geometry=geoms,
        crs=CRS,
    )
    rec_h = dets["height"].to_numpy() + 0.3
    rec_h[3] += 5.0  # one wrong height
    rec_h[4] = np.nan  # one unknown
    recs = gpd.GeoDataFrame(
        {"record_id": [f"r{i}" for i in range(n)], "record_height": rec_h},
        geometry=shapely.box(xs + shift[0], ys + shift[1], xs + 12 + shift[0], ys + 9 + shift[1]),
        crs=CRS,
    )
    return dets, recs


def test_outputs_and_report(tmp_path: Path) -> None:
    dets, recs = _frames(shift=(0.6, -0.4))
    dets.loc[19, "height"] = np.nan
    res = crosscheck(dets, recs, coverage=shapely.box(X0 - 50, Y0 - 50, X0 + 200, Y0 + 200))
    b = res.buildings
    for col in (
        "match",
        "record_id",
        "iou",
        "record_height",
        "height_delta",
        "offset_e",
        "offset_n",
        "height_mismatch",
    ):
        assert col in b.columns
    assert (b["match"] == "matched").all() and (b["record_id"] == "r" + b["id"].str[1:]).all()
    assert b["iou"].min() > 0.99  # drift removed before classifying
    assert b["height_mismatch"].tolist() == [i == 3 for i in range(20)]
    assert np.isnan(b.loc[4, "height_delta"]) and np.isnan(b.loc[19, "height_delta"])
    assert b.loc[0, "height_delta"] == pytest.approx(-0.3)
    r = res.report
    assert r.drift.east_m == pytest.approx(0.6) and r.drift.north_m == pytest.approx(-0.4)
    assert r.record_counts.matched == 20 and r.detection_counts.new == 0
    assert r.heights.compared == 18 and r.heights.mismatched == 1
    assert r.heights.no_record_height == 1 and r.heights.no_measured_height == 1
    assert r.ids.height_mismatch_records == ["r3"]
    assert (res.records["status"] == "matched").all()
    # the records layer keeps the records where they were read (drift not applied)
    assert shapely.equals(res.records.geometry.iloc[0], recs.geometry.iloc[0])
    out = write_report(r, tmp_path / "reports" / "crosscheck.json")
    back = CrosscheckReport.model_validate_json(out.read_text())
    assert back == r and "crosscheck:" in r.summary_line()
    schema = CrosscheckReport.model_json_schema(mode="serialization")
    jsonschema.validate(json.loads(out.read_text()), schema)
    assert not list((tmp_path / "reports").glob(".*tmp*"))
    # every building recorded: the unrecorded layer is empty, and still written and read back
    assert len(res.unrecorded) == 0
    gpkg = tmp_path / "buildings.gpkg"
    write_gpkg({"buildings": b, "records": res.records, "unrecorded": res.unrecorded}, gpkg)
    empty = read_layer(gpkg, "unrecorded")
    assert len(empty) == 0 and {"detection_id", "match", "area_m2"} <= set(empty.columns)


def test_multi_level_roof_agrees_with_either_level_around_its_height() -> None:
    """A two-level roof whose LoD1.2 height (p70) falls between its levels (3.6 and 15.6 m,
    p70 9.6 m: on the wall between them) agrees with a record of either level, not with a
    record that matches no roof surface; a p70 on a level is compared as before."""
    from pipeline.crosscheck.heights import closest_supported, level_range

    parts = [{"height": 3.6, "level": 0}, {"height": 15.6, "level": 1}]
    on_level = [{"height": 3.6, "level": 0}, {"height": 9.4, "level": 1}]
    low, high = level_range(np.array([9.6, 9.6, 5.0]), [parts, json.dumps(on_level), None])
    np.testing.assert_allclose(low, [3.6, 9.6, 5.0])
    np.testing.assert_allclose(high, [15.6, 9.6, 5.0])
    got = closest_supported(np.array([9.6] * 4), np.full(4, 3.6), np.full(4, 15.6),
                            np.array([15.4, 3.9, 10.0, np.nan]))  # fmt: skip
    np.testing.assert_allclose(got, [15.6, 3.6, 9.6, 9.6])

    dets, recs = _frames(n=5)
    dets["roof_parts"] = [None] * 5
    dets.at[1, "roof_parts"] = json.dumps(parts)
    dets.loc[1, "height"] = 9.6
    dets.loc[3, "height"] = recs.loc[3, "record_height"] - 5.0  # a wrong record, flat roof
    for record, mismatch in ((15.3, False), (3.9, False), (9.9, False), (22.0, True)):
        recs.loc[1, "record_height"] = record
        res = crosscheck(dets, recs)
        b = res.buildings.set_index("id")
        assert bool(b.loc["b1", "height_mismatch"]) is mismatch, record
        assert bool(b.loc["b3", "height_mismatch"])  # single-level roofs: unchanged
        r = res.records.set_index("record_id")
        assert bool(r.loc["r1", "height_mismatch"]) is mismatch, record
    assert b.loc["b1", "height_delta"] == pytest.approx(15.6 - 22.0)  # the closer level


def test_a_merged_multi_level_roof_agrees_with_either_level_around_its_height() -> None:
    """A register that splits a tower building in two (seed 901 of the cross-check bench: two
    levels at 18.5 and 30.5 m, p70 21.9 m on the wall between them) gives both records the
    upper level's height: the merged detection and both records agree with the survey, as a
    1:1 pair of that roof would; a record of neither level is still a mismatch."""
    parts = [{"height": 18.5, "level": 0}, {"height": 30.5, "level": 1}]
    dets = gpd.GeoDataFrame(
        {"id": ["b0"], "height": [21.9], "roof_parts": [json.dumps(parts)]},
        geometry=[shapely.box(X0, Y0, X0 + 12, Y0 + 8)],
        crs=CRS,
    )
    halves = [shapely.box(X0, Y0, X0 + 6, Y0 + 8), shapely.box(X0 + 6, Y0, X0 + 12, Y0 + 8)]
    for heights, mismatch in (([30.4, 30.4], [False, False]), ([30.4, 26.0], [False, True])):
        recs = gpd.GeoDataFrame(
            {"record_id": ["r0", "r1"], "record_height": heights}, geometry=halves, crs=CRS
        )
        res = crosscheck(dets, recs)
        assert res.buildings["match"].tolist() == ["merged"]
        r = res.records.set_index("record_id")
        assert r["status"].tolist() == ["merged", "merged"]
        assert r["height_mismatch"].tolist() == mismatch, heights
        assert r.loc["r0", "measured_height"] == pytest.approx(30.5)
    # the detection against its records' mean (28.2 m): the upper level is the closer reading
    assert not bool(res.buildings["height_mismatch"].iloc[0])
    assert res.buildings["height_delta"].iloc[0] == pytest.approx(30.5 - 28.2)


def test_a_split_record_reads_its_multi_level_detections_at_either_level() -> None:
    """A register that merges two buildings in one record with their mean height (seed 1104
    of the cross-check bench: truth 6.5 and 12.2 m, record 9.6 m), detected as two: the
    multi-level one's p70 (9.54 m) lies on the wall between its levels (6.28 and 15.25 m),
    so the record's area-weighted reading may take either level; the mean closest to the
    record counts (9.40 m here, not 11.03 m); a record no combination supports is still a
    mismatch."""
    from pipeline.crosscheck.heights import closest_supported_mean

    # one record of two detections: the readings give means 11.03, 9.40 or 13.885
    group, h = np.array([0, 0]), np.array([9.54, 12.52])
    lo, hi, w = np.array([6.28, 12.52]), np.array([15.25, 12.52]), np.array([1.0, 1.0])
    got = [closest_supported_mean(group, h, lo, hi, w, np.array([t]), 1)[0]
           for t in (9.6, 11.0, 14.0, np.nan)]  # fmt: skip
    np.testing.assert_allclose(got, [9.40, 11.03, 13.885, 11.03])
    # no member with a choice: the plain weighted mean
    flat = closest_supported_mean(group, h, h, h, w, np.array([9.6]), 1)
    np.testing.assert_allclose(flat, [11.03])

    parts = [{"height": 6.28, "level": 0}, {"height": 15.25, "level": 1}]
    dets = gpd.GeoDataFrame(
        {"id": ["b0", "b1"], "height": [9.54, 12.52], "roof_parts": [json.dumps(parts), None]},
        geometry=[shapely.box(X0, Y0, X0 + 8, Y0 + 8), shapely.box(X0 + 8, Y0, X0 + 16, Y0 + 8)],
        crs=CRS,
    )
    for record, mismatch in ((9.4, False), (17.0, True)):
        recs = gpd.GeoDataFrame(
            {"record_id": ["r0"], "record_height": [record]},
            geometry=[shapely.box(X0, Y0, X0 + 16, Y0 + 8)],
            crs=CRS,
        )
        r = crosscheck(dets, recs).records
        assert r["status"].tolist() == ["split"]
        assert r["height_mismatch"].tolist() == [mismatch], record
    assert r["measured_height"].iloc[0] == pytest.approx((15.25 + 12.52) / 2)


def test_no_drift_applied_offsets_everything() -> None:
    dets, recs = _frames(shift=(1.5, 0.0))
    res = crosscheck(dets, recs, params=CrosscheckParams(apply_drift=False))
    assert res.report.drift.estimated and not res.report.drift.applied
    assert (res.buildings["match"] == "offset").all()
    assert res.buildings["offset_e"].to_numpy() == pytest.approx(np.full(20, 1.5))


def test_records_outside_survey(tmp_path: Path) -> None:
    dets, recs = _frames()
    far = recs.copy()
    far["geometry"] = far.geometry.translate(50_000, 0)
    with pytest.raises(RecordsOutsideSurveyError) as exc:
        crosscheck(dets, far)
    assert "none of the 20 records" in str(exc.value) and isinstance(exc.value, UserInputError)
    res = crosscheck(
        dets,
        far,
        coverage=shapely.box(X0 - 50, Y0 - 50, X0 + 200, Y0 + 200),
        params=CrosscheckParams(fail_if_no_overlap=False),
    )
    assert res.report.record_counts.out_of_coverage == 20 and res.report.warnings


def test_missing_vs_out_of_coverage_and_raster_coverage(tmp_path: Path) -> None:
    dets, recs = _frames()
    dets = dets.iloc[:10]  # records 10..19 have no detection
    data = np.full((100, 200), 5.0, np.float32)
    data[60:, :] = -9999.0  # southern part (rows 60+) is nodata
    tif = tmp_path / "dsm.tif"
    with rasterio.open(
        tif,
        "w",
        driver="GTiff",
        width=200,
        height=100,
        count=1,
        dtype="float32",
        crs=CRS,
        transform=from_origin(X0 - 10, Y0 + 140, 1.0, 1.0),
        nodata=-9999.0,
    ) as dst:
        dst.write(data, 1)
    cov = coverage_from_raster(tif, CRS, simplify_m=0.0)
    assert cov.area == pytest.approx(60 * 200)
    res = crosscheck(dets, recs, coverage=tif)
    status = res.records.set_index("record_id")["status"]
    # valid rows span y in [Y0 + 80, Y0 + 140]: records r15-19 (y >= Y0 + 90) are judged,
    # r10-14 (y in Y0 + 60..69) lie outside; r0-9 have detections and are matched anyway
    assert (status[[f"r{i}" for i in range(15, 20)]] == "missing").all()
    assert (status[[f"r{i}" for i in range(10, 15)]] == "out_of_coverage").all()
    assert (status[[f"r{i}" for i in range(10)]] == "matched").all()
    res2 = crosscheck(dets, recs, coverage=shapely.box(X0 - 10, Y0 - 10, X0 + 200, Y0 + 70))
    s2 = res2.records.set_index("record_id")["status"]
    assert (s2[[f"r{i}" for i in range(10, 15)]] == "missing").all()
    assert (s2[[f"r{i}" for i in range(15, 20)]] == "out_of_coverage").all()
    assert res2.report.ids.records["out_of_coverage"] == sorted(f"r{i}" for i in range(15, 20))


def test_bad_detections() -> None:
    dets, recs = _frames()
    with pytest.raises(CRSError):
        crosscheck(dets.to_crs(4326), recs)
    dup = dets.copy()
    dup.loc[1, "id"] = "b0"
    with pytest.raises(InputDataError) as exc:
        crosscheck(dup, recs)
    assert exc.value.field == "detections.id"


def test_records_reprojected_and_no_records() -> None:
    dets, recs = _frames(shift=(0.5, 0.5))
    res = crosscheck(dets, recs.to_crs(4326))
    assert res.report.drift.east_m == pytest.approx(0.5, abs=1e-3)
    empty = crosscheck(dets, recs.iloc[:0])
    assert empty.report.detection_counts.new == 20 and empty.report.warnings


@pytest.mark.parametrize("seed", [7, 23])
def test_sample_scores(tmp_path: Path, seed: int) -> None:
    from pipeline.sample import generate_sample

    paths = generate_sample(
        tmp_path / "s", seed=seed, extent_m=240.0, gsd_m=1.0, records_shift_m=(1.2, -0.7)
    )
    crs = json.loads(paths.truth_discrepancies.read_text())["crs"]
    mapping = RecordsMapping(id_field="record_id")
    records = read_records(paths.records, mapping=mapping, working_crs=crs)
    dets = gpd.read_file(paths.truth_buildings)  # truth footprints stand in for detections
    dets["id"] = dets["id"].astype(str)
    res = crosscheck(dets, records, coverage=paths.dsm, mapping=mapping)
    s = score(res, paths.truth_discrepancies)
    assert s["drift_error_m"] < 0.2
    for kind, v in s["kinds"].items():
        assert v["precision"] >= 0.95 and v["recall"] >= 0.95, (kind, v)
    assert s["offset_vector_error_m_max"] is None or s["offset_vector_error_m_max"] < 0.5
