"""Real records (Alexandria GeoJSON, Delft BGT SpatiaLite) read and cross-checked.

There are no real detections yet (the segmentation stage does not exist): detections here
are the records themselves, moved and perturbed, which checks reading, reprojection, the
drift estimate and the classes on real footprint shapes, not detection quality.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.crosscheck import RecordsMapping, crosscheck, read_records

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
