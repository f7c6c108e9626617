"""Real records (Alexandria GeoJSON, Delft BGT SpatiaLite) read and cross-checked.

Two kinds of checks:

- reading and logic on real footprint shapes, with the records themselves (moved and
  perturbed) as detections (fast);
- the real pipeline (``twin run`` to the crosscheck stage) on Alexandria (2 m DSM/DTM) and
  Delft (AHN3 lidar), checking what a user relies on in its output: consistent classes,
  a drift estimate inside its own interval that follows a known shift of the records, most
  records in coverage found, heights that agree (slow).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest

from pipeline.crosscheck import CrosscheckParams, RecordsMapping, crosscheck, read_records
from pipeline.crosscheck.evaluate import load_result
from pipeline.io.vector import decode_nested, read_layer

pytestmark = pytest.mark.realdata


def _perturbed(frame, shift, drop):
    dets = frame.rename(columns={"record_id": "id", "record_height": "height"})
    dets = dets[["id", "height", "geometry"]].copy()
    dets["geometry"] = dets.geometry.translate(-shift[0], -shift[1])  # records = dets + shift
    return dets.drop(index=drop).reset_index(drop=True)


def test_alexandria(shared_data: Path) -> None:
    path = shared_data / "alexandria" / "buildings.geojson"
    mapping = RecordsMapping(height_field="HEIGHT")
    rs = read_records(path, mapping=mapping, working_crs="EPSG:26918")
    s = rs.summary
    assert (s.features_read, s.records_used, s.height_missing) == (84, 84, 2)
    assert s.height_unparseable == 0 and s.source_crs == "EPSG:4326"
    dets = _perturbed(rs.frame, (0.8, -0.5), drop=[0, 1, 2])
    dets.loc[5, "height"] += 10.0
    res = crosscheck(dets, rs, coverage=shared_data / "alexandria" / "dsm.tif", mapping=mapping)
    r = res.report
    assert r.drift.east_m == pytest.approx(0.8, abs=0.01)
    assert r.drift.north_m == pytest.approx(-0.5, abs=0.01)
    assert r.record_counts.matched == 81 and r.detection_counts.new == 0
    assert r.record_counts.missing + r.record_counts.out_of_coverage == 3
    assert r.heights.mismatched == 1
    assert res.buildings.loc[5, "height_mismatch"]


def test_delft_spatialite(shared_data: Path) -> None:
    path = shared_data / "delft" / "bgt_pand.sqlite"
    mapping = RecordsMapping(id_field="gml_id")
    rs = read_records(path, mapping=mapping, working_crs="EPSG:28992")
    s = rs.summary
    assert s.driver == "SQLite" and s.source_crs == "EPSG:28992" and s.records_used == 160
    assert rs.frame.record_id.is_unique and s.height_field is None
    assert np.isnan(rs.frame.record_height).all()
    dets = _perturbed(rs.frame, (-0.3, 0.6), drop=[])
    res = crosscheck(dets, rs, mapping=mapping)
    assert res.report.drift.east_m == pytest.approx(-0.3, abs=0.01)
    assert res.report.drift.north_m == pytest.approx(0.6, abs=0.01)
    assert res.report.record_counts.matched == 160
    assert res.report.heights.compared == 0


# --- the real pipeline's own detections ------------------------------------------------

WORKFLOWS = {
    "alexandria": ("alexandria/buildings.geojson", RecordsMapping()),
    "delft": ("delft/bgt_pand.sqlite", RecordsMapping()),
}


@pytest.fixture(scope="module", params=sorted(WORKFLOWS))
def pipeline_run(request, shared_workflow, tmp_path_factory) -> tuple[str, Path]:
    """``twin run`` of a real dataset's ``twin workflow`` up to the crosscheck stage."""
    name = request.param
    out = tmp_path_factory.mktemp(f"xc_{name}")
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(shared_workflow(name))]
    cmd += ["--out", str(out), "--workers", "1"]
    cmd += ["--stages", "ingest,tile,segment,heights,crosscheck", "--log-level", "WARNING"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    return name, out


@pytest.mark.slow
def test_pipeline_classes_are_consistent(pipeline_run) -> None:
    _, out = pipeline_run
    res = load_result(out)
    rep, recs, b = res.report, res.records, res.buildings
    # every footprint has exactly one class, and the report counts the layers
    assert sum(rep.record_counts.model_dump().values()) == rep.records_total == len(recs)
    assert sum(rep.detection_counts.model_dump().values()) == rep.detections == len(b)
    assert recs["status"].value_counts().to_dict() == {
        k: v for k, v in rep.record_counts.model_dump().items() if v
    }
    # no record is both found and missing; every found record names a detection that exists
    alone = recs["status"].isin(["missing", "out_of_coverage"])
    assert recs.loc[alone, "detection_id"].isna().all()
    assert recs.loc[~alone, "detection_id"].notna().all()
    assert set(recs.loc[~alone, "detection_id"]) <= set(b["id"])
    new = b["match"] == "new"
    assert b.loc[new, "record_id"].isna().all() and b.loc[~new, "record_id"].notna().all()
    # the two sides agree on who is paired with whom
    paired = set(b.loc[~new, "id"])
    assert set(recs.loc[~alone, "detection_id"]) <= paired


@pytest.mark.slow
def test_pipeline_finds_most_records(pipeline_run) -> None:
    name, out = pipeline_run
    recs = load_result(out).records
    judged = recs[recs["status"] != "out_of_coverage"]
    found = (judged["status"] != "missing").mean()
    # measured: Alexandria 82/84, Delft 144/158 (the misses are sheds and one house row)
    assert found >= 0.85, (name, found)


@pytest.mark.slow
def test_pipeline_drift_is_stable(pipeline_run, shared_data: Path) -> None:
    """The drift lies in its own interval, and moves by exactly a shift added to the records."""
    name, out = pipeline_run
    rel, mapping = WORKFLOWS[name]
    rep = load_result(out).report
    d = rep.drift
    assert d.estimated and d.pairs >= 10
    assert d.east_ci_m[0] <= d.east_m <= d.east_ci_m[1]
    assert d.north_ci_m[0] <= d.north_m <= d.north_ci_m[1]
    dets = decode_nested(read_layer(out / "stages" / "heights" / "buildings.gpkg", "buildings"))
    rs = read_records(shared_data / rel, mapping=mapping, working_crs=rep.working_crs)
    moved = rs.frame.copy()
    moved["geometry"] = moved.geometry.translate(1.5, -1.0)
    again = crosscheck(dets, gpd.GeoDataFrame(moved), params=CrosscheckParams()).report.drift
    assert again.estimated
    # same groups, same median: equal up to the re-matching of a few borderline groups
    half_e = (d.east_ci_m[1] - d.east_ci_m[0]) / 2
    half_n = (d.north_ci_m[1] - d.north_ci_m[0]) / 2
    assert abs(again.east_m - (d.east_m + 1.5)) <= max(0.1, half_e / 2)
    assert abs(again.north_m - (d.north_m - 1.0)) <= max(0.1, half_n / 2)


@pytest.mark.slow
def test_pipeline_heights_agree_with_records(pipeline_run) -> None:
    name, out = pipeline_run
    h = load_result(out).report.heights
    if name == "delft":  # BGT has no heights
        assert h.compared == 0 and h.mismatched == 0
        return
    # Alexandria HEIGHT: 81 of 84 compared, median |delta| 0.39 m, 3 mismatches (measured)
    assert h.compared >= 0.9 * 84
    assert h.median_abs_delta_m < 1.0
    assert h.mismatched <= 0.1 * h.compared
