"""Reading building records: formats, field mapping, height parsing, repair, reprojection."""

from __future__ import annotations

import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
import shapely
import yaml
from pydantic import ValidationError
from pyproj import Transformer

from pipeline.crosscheck import RecordsFormatError, RecordsMapping, read_records
from pipeline.crosscheck.records import parse_lengths
from pipeline.errors import CRSError, InputIOError, UserInputError

UTM = "EPSG:32618"
LON, LAT = -77.05, 38.81


def _square(lon: float, lat: float, d: float = 0.0001) -> dict:
    ring = [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]
    return {"type": "Polygon", "coordinates": [ring]}


def _geojson(path: Path, features: list[dict]) -> Path:
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


def _feature(props: dict, geom: dict | None, i: int = 0) -> dict:
    return {"type": "Feature", "properties": props, "geometry": geom}


def test_parse_lengths_text_values() -> None:
    raw = pd.Series(["12 m", "3;4", "12,5", "40 ft", " 7 ", "-5", "2000", None, "", "ca. 10"])
    p = parse_lengths(raw, max_value=1000.0)
    expected = [12.0, np.nan, 12.5, 40 * 0.3048, 7.0, np.nan, np.nan, np.nan, np.nan, np.nan]
    np.testing.assert_allclose(p.values, expected, equal_nan=True)
    assert p.unparseable == 2  # "3;4", "ca. 10"
    assert p.out_of_range == 2  # -5, 2000
    assert "3;4" in p.examples and "-5" in p.examples


def test_parse_lengths_numeric_and_levels() -> None:
    p = parse_lengths(pd.Series([10.0, -1.0, 0.0, 1e6, np.nan, np.inf]), max_value=1000.0)
    np.testing.assert_allclose(p.values, [10.0] + [np.nan] * 5, equal_nan=True)
    assert (p.unparseable, p.out_of_range) == (0, 4)
    lv = parse_lengths(pd.Series(["3", "3 m", "2.5"]), max_value=300, allow_units=False)
    np.testing.assert_allclose(lv.values, [3.0, np.nan, 2.5], equal_nan=True)
    assert lv.unparseable == 1


def test_geojson_heights_levels_and_counts(tmp_path: Path) -> None:
    feats = [
        _feature({"rid": "a", "height": "12 m"}, _square(LON, LAT)),
        _feature({"rid": "b", "height": "3;4"}, _square(LON + 0.001, LAT)),
        _feature({"rid": "c", "height": "-4", "building:levels": "4"}, _square(LON, LAT + 0.001)),
        _feature({"rid": "d", "height": "1500"}, _square(LON + 0.002, LAT)),
        _feature({"rid": "e", "building:levels": "2"}, _square(LON + 0.003, LAT)),
        _feature({"rid": "f"}, None),
        _feature({"rid": "g"}, {"type": "Point", "coordinates": [LON, LAT]}),
    ]
    path = _geojson(tmp_path / "r.geojson", feats)
    rs = read_records(path, mapping=RecordsMapping(id_field="rid"), working_crs=UTM)
    f = rs.frame.set_index("record_id")
    assert list(f.index) == ["a", "b", "c", "d", "e"]
    assert f.at["a", "record_height"] == 12.0 and f.at["a", "height_source"] == "height"
    assert np.isnan(f.at["b", "record_height"])
    assert f.at["c", "record_height"] == 12.0 and f.at["c", "height_source"] == "levels"
    assert np.isnan(f.at["d", "record_height"])
    assert f.at["e", "record_height"] == 6.0
    s = rs.summary
    assert (s.height_unparseable, s.height_out_of_range) == (1, 2)
    assert (s.height_from_levels, s.height_missing) == (2, 2)
    assert (s.geometry_dropped_empty, s.geometry_dropped_not_polygon) == (1, 1)
    assert s.features_read == 7 and s.records_used == 5
    assert rs.frame.crs.to_epsg() == 32618


def test_reprojection_matches_pyproj(tmp_path: Path) -> None:
    path = _geojson(tmp_path / "r.geojson", [_feature({"height": 5}, _square(LON, LAT))])
    rs = read_records(path, mapping=RecordsMapping(), working_crs=UTM)
    x, y = Transformer.from_crs(4326, 32618, always_xy=True).transform(LON, LAT)
    coords = shapely.get_coordinates(rs.frame.geometry.iloc[0])
    assert np.min(np.hypot(coords[:, 0] - x, coords[:, 1] - y)) < 1e-6
    assert rs.frame.record_id.tolist() == ["0"]  # FID when no id field


def test_invalid_geometry_repaired_and_counted(tmp_path: Path) -> None:
    bowtie = {
        "type": "Polygon",
        "coordinates": [
            [[LON, LAT], [LON + 1e-4, LAT + 1e-4], [LON + 1e-4, LAT], [LON, LAT + 1e-4], [LON, LAT]]
        ],
    }
    path = _geojson(tmp_path / "r.geojson", [_feature({"id": "x"}, bowtie)])
    rs = read_records(path, mapping=RecordsMapping(id_field="id"), working_crs=UTM)
    assert rs.summary.geometry_repaired == 1
    g = rs.frame.geometry.iloc[0]
    assert g.is_valid and g.geom_type in ("Polygon", "MultiPolygon") and g.area > 10


def test_missing_file_and_no_geometry(tmp_path: Path) -> None:
    with pytest.raises(InputIOError) as exc:
        read_records(tmp_path / "nope.geojson", mapping=RecordsMapping(), working_crs=UTM)
    assert "nope.geojson" in str(exc.value)
    csv = tmp_path / "table.csv"
    csv.write_text("id,height\n1,12\n")
    with pytest.raises(RecordsFormatError) as exc2:
        read_records(csv, mapping=RecordsMapping(), working_crs=UTM)
    assert exc2.value.field == "geometry" and "table.csv" in str(exc2.value)
    assert isinstance(exc2.value, UserInputError)


def test_mapped_field_absent(tmp_path: Path) -> None:
    path = _geojson(tmp_path / "r.geojson", [_feature({"HEIGHT": 7}, _square(LON, LAT))])
    with pytest.raises(RecordsFormatError) as exc:
        read_records(path, mapping=RecordsMapping(height_field="hoehe"), working_crs=UTM)
    assert exc.value.field == "height_field" and "HEIGHT" in str(exc.value)
    # default 'height' matches 'HEIGHT' case-insensitively
    rs = read_records(path, mapping=RecordsMapping(), working_crs=UTM)
    assert rs.frame.record_height.tolist() == [7.0] and rs.summary.height_field == "HEIGHT"
    # a default field that is absent is only noted
    path2 = _geojson(tmp_path / "r2.geojson", [_feature({"x": 1}, _square(LON, LAT))])
    rs2 = read_records(path2, mapping=RecordsMapping(), working_crs=UTM)
    assert rs2.summary.height_field is None and any("height_field" in n for n in rs2.notes)


@pytest.mark.filterwarnings("ignore:'crs' was not provided")
def test_crs_errors(tmp_path: Path) -> None:
    df = gpd.GeoDataFrame({"h": [3.0]}, geometry=[shapely.box(0, 0, 10, 10)])  # no CRS
    shp = tmp_path / "nocrs.shp"
    pyogrio.write_dataframe(df, shp)
    with pytest.raises(CRSError) as exc:
        read_records(shp, mapping=RecordsMapping(), working_crs=UTM)
    assert exc.value.field == "source_crs"
    rs = read_records(shp, mapping=RecordsMapping(source_crs=UTM), working_crs=UTM)
    assert rs.frame.geometry.iloc[0].area == pytest.approx(100.0)
    with pytest.raises(CRSError):
        read_records(shp, mapping=RecordsMapping(source_crs=UTM), working_crs="EPSG:4326")


def test_gpkg_layers_and_duplicates(tmp_path: Path) -> None:
    gpkg = tmp_path / "r.gpkg"
    df = gpd.GeoDataFrame(
        {"rid": ["a", "a", "b"], "height": [3.0, 4.0, 5.0]},
        geometry=[shapely.box(0, 0, 10, 10), shapely.box(20, 0, 30, 10), shapely.box(40, 0, 50, 9)],
        crs=UTM,
    )
    pyogrio.write_dataframe(df, gpkg, layer="one")
    pyogrio.write_dataframe(df.iloc[:1], gpkg, layer="two")
    with pytest.raises(RecordsFormatError) as exc:
        read_records(gpkg, mapping=RecordsMapping(id_field="rid"), working_crs=UTM)
    assert exc.value.field == "layer"
    rs = read_records(gpkg, mapping=RecordsMapping(id_field="rid", layer="one"), working_crs=UTM)
    assert rs.frame.record_id.tolist() == ["a", "a#2", "b"]
    assert rs.summary.duplicate_ids_renamed == 1


def test_flatgeobuf(tmp_path: Path) -> None:
    fgb = tmp_path / "r.fgb"
    df = gpd.GeoDataFrame({"height": ["9 m"]}, geometry=[shapely.box(0, 0, 10, 10)], crs=UTM)
    pyogrio.write_dataframe(df, fgb)
    rs = read_records(fgb, mapping=RecordsMapping(), working_crs=UTM)
    assert rs.frame.record_height.tolist() == [9.0]


OSM_XML = """<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6" generator="test">
  <node id="1" lat="38.8100" lon="-77.0500"/><node id="2" lat="38.8100" lon="-77.0498"/>
  <node id="3" lat="38.8102" lon="-77.0498"/><node id="4" lat="38.8102" lon="-77.0500"/>
  <node id="5" lat="38.8110" lon="-77.0500"/><node id="6" lat="38.8110" lon="-77.0496"/>
  <node id="7" lat="38.8114" lon="-77.0496"/><node id="8" lat="38.8114" lon="-77.0500"/>
  <node id="9" lat="38.8111" lon="-77.0499"/><node id="10" lat="38.8111" lon="-77.0497"/>
  <node id="11" lat="38.8113" lon="-77.0497"/><node id="12" lat="38.8113" lon="-77.0499"/>
  <node id="13" lat="38.8120" lon="-77.0500"/><node id="14" lat="38.8120" lon="-77.0498"/>
  <node id="15" lat="38.8122" lon="-77.0498"/>
  <way id="100"><nd ref="1"/><nd ref="2"/><nd ref="3"/><nd ref="4"/><nd ref="1"/>
    <tag k="building" v="yes"/><tag k="height" v="12 m"/></way>
  <way id="101"><nd ref="5"/><nd ref="6"/><nd ref="7"/><nd ref="8"/><nd ref="5"/></way>
  <way id="102"><nd ref="9"/><nd ref="10"/><nd ref="11"/><nd ref="12"/><nd ref="9"/></way>
  <way id="103"><nd ref="13"/><nd ref="14"/><nd ref="15"/><nd ref="13"/>
    <tag k="landuse" v="grass"/></way>
  <relation id="200"><member type="way" ref="101" role="outer"/>
    <member type="way" ref="102" role="inner"/>
    <tag k="type" v="multipolygon"/><tag k="building" v="apartments"/>
    <tag k="building:levels" v="4"/><tag k="height" v="3;4"/></relation>
</osm>
"""


def test_osm_xml_ways_and_multipolygon(tmp_path: Path) -> None:
    assert "OSM" in pyogrio.list_drivers()
    path = tmp_path / "city.osm"
    path.write_text(OSM_XML)
    rs = read_records(path, mapping=RecordsMapping(), working_crs=UTM)
    f = rs.frame.set_index("record_id")
    assert sorted(f.index) == ["relation/200", "way/100"]
    assert f.at["way/100", "record_height"] == 12.0
    # relation: height "3;4" unparseable -> falls back to 4 levels x 3 m
    assert f.at["relation/200", "record_height"] == 12.0
    assert f.at["relation/200", "height_source"] == "levels"
    assert rs.summary.height_unparseable == 1 and rs.summary.not_building_dropped == 1
    rel = f.at["relation/200", "geometry"]
    assert (
        len(shapely.get_parts(rel)) == 1
        and shapely.get_num_interior_rings(shapely.get_parts(rel)[0]) == 1
    )
    outer = shapely.Polygon(shapely.get_exterior_ring(shapely.get_parts(rel)[0]))
    assert 0.6 * outer.area < rel.area < 0.9 * outer.area  # the courtyard is cut out


def test_osm_pbf_reads_like_osm_xml(tmp_path: Path) -> None:
    """The same data as PBF (what Geofabrik and planet extracts ship) gives the same records."""
    osmium = pytest.importorskip("osmium", reason="pyosmium writes the PBF fixture (dev extra)")
    xml = tmp_path / "city.osm"
    xml.write_text(OSM_XML)
    pbf = tmp_path / "city.osm.pbf"
    writer = osmium.SimpleWriter(str(pbf))
    try:
        for obj in osmium.FileProcessor(str(xml)):
            writer.add(obj)
    finally:
        writer.close()
    assert pbf.read_bytes()[4:15] == b"\n\tOSMHeader"  # a PBF blob header, not XML
    from_xml = read_records(xml, mapping=RecordsMapping(), working_crs=UTM)
    from_pbf = read_records(pbf, mapping=RecordsMapping(), working_crs=UTM)
    a = from_xml.frame.set_index("record_id").sort_index()
    b = from_pbf.frame.set_index("record_id").sort_index()
    assert list(b.index) == ["relation/200", "way/100"]
    assert b["record_height"].tolist() == a["record_height"].tolist() == [12.0, 12.0]
    assert b["height_source"].tolist() == ["levels", "height"]
    # PBF stores coordinates at 100 nanodegrees, as the XML fixture writes them
    assert shapely.equals_exact(
        np.array(a.geometry.tolist()), np.array(b.geometry.tolist()), tolerance=0.02
    ).all()
    assert from_pbf.summary.driver == "OSM"
    assert from_pbf.summary.height_unparseable == 1
    assert from_pbf.summary.not_building_dropped == 1


def _assert_run_stops_at_start(
    tmp_path: Path,
    capfd: pytest.CaptureFixture[str],
    records: Path,
    expected: str,
    mapping: dict[str, str] | None = None,
) -> str:
    """The run exits 2 with one line naming ``records`` and ``expected``, before ingest;
    returns what it wrote to standard error."""
    from survey_factory import make_survey

    from pipeline.cli import main

    wf = make_survey(tmp_path / "s", width=40, height=40)
    doc = yaml.safe_load(wf.read_text())
    doc["inputs"]["records"] = str(records)
    if mapping is not None:
        doc["inputs"]["records_mapping"] = mapping
    wf.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = tmp_path / "o"
    assert main(["run", str(wf), "--out", str(out), "--workers", "1"]) == 2
    err = capfd.readouterr().err
    assert str(records) in err and expected in err and "Traceback" not in err
    assert not (out / "rasters").exists()  # nothing was ingested
    return err


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("not,a,vector\n", "cannot open as a vector source"),
        ("id,height\n1,12 m\n", "no geometry column"),
    ],
)
def test_run_rejects_unusable_records_before_the_first_stage(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], content: str, expected: str
) -> None:
    """A records file OGR cannot open, or one without geometries, stops the run at its start
    (exit code 2, one line naming the file), not after ingest, segment and heights ran."""
    records = tmp_path / ("records.geojson" if "vector" in content else "records.csv")
    records.write_text(content)
    _assert_run_stops_at_start(tmp_path, capfd, records, expected)


def test_run_rejects_a_mapped_field_the_records_lack_before_the_first_stage(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """An explicitly mapped field is looked up in the layer's metadata at the run's start."""
    records = _geojson(tmp_path / "r.geojson", [_feature({"HEIGHT": 7}, _square(LON, LAT))])
    expected = "height_field: field 'hoehe' not found; fields are ['HEIGHT']"
    _assert_run_stops_at_start(tmp_path, capfd, records, expected, {"height_field": "hoehe"})


@pytest.mark.filterwarnings("ignore:'crs' was not provided")
def test_run_rejects_records_without_crs_before_the_first_stage(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Records declaring no CRS, with no ``source_crs`` in the mapping, stop the run's start."""
    records = tmp_path / "nocrs.shp"
    df = gpd.GeoDataFrame({"h": [3.0]}, geometry=[shapely.box(0, 0, 10, 10)])
    pyogrio.write_dataframe(df, records)
    _assert_run_stops_at_start(tmp_path, capfd, records, "source_crs: the records declare no CRS")


def test_records_are_checked_only_when_the_crosscheck_runs(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Records that the selected stages do not read do not stop them (``--stages ingest``
    with a records file lacking geometries runs); a missing records file stops a run that
    includes the cross-check at its start."""
    from survey_factory import make_survey

    from pipeline.cli import main

    records = tmp_path / "records.csv"
    records.write_text("id,height\n1,12 m\n")
    wf = make_survey(tmp_path / "s1", width=40, height=40)
    doc = yaml.safe_load(wf.read_text())
    doc["inputs"]["records"] = str(records)
    wf.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = tmp_path / "o1"
    assert main(["run", str(wf), "--out", str(out), "--workers", "1", "--stages", "ingest"]) == 0
    assert (out / "rasters" / "ndsm.tif").is_file()
    err = _assert_run_stops_at_start(
        tmp_path, capfd, tmp_path / "gone.geojson", "records file does not exist"
    )
    assert "inputs.records" in err


def test_run_rejects_records_far_from_the_survey_before_the_first_stage(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Records on another continent (Alexandria, VA, against a survey in UTM zone 33N): the
    layer's extent misses the survey's, so the run stops before ingest, with both extents in
    degrees; with ``fail_if_no_overlap: false`` the run goes on and judges none of them."""
    from survey_factory import make_survey

    from pipeline.runner import RunOptions, run_workflow

    records = _geojson(tmp_path / "r.geojson", [_feature({"height": 7}, _square(LON, LAT))])
    expected = "none of the 1 records lies in the survey: records span [-77.05, 38.81"
    err = _assert_run_stops_at_start(tmp_path, capfd, records, expected)
    assert "the survey [15.0, 45.15" in err and "(lon/lat degrees)" in err
    wf = make_survey(tmp_path / "s2", width=40, height=40)
    doc = yaml.safe_load(wf.read_text())
    doc["inputs"]["records"] = str(records)
    doc["stages"]["crosscheck"] = {"fail_if_no_overlap": False}
    wf.write_text(yaml.safe_dump(doc, sort_keys=False))
    stages = "ingest,tile,segment,heights,crosscheck"
    res = run_workflow(wf, RunOptions(out=tmp_path / "o2", workers=1, stages=stages))
    report = json.loads((res.out_dir / "reports" / "crosscheck.json").read_text())
    assert report["record_counts"]["out_of_coverage"] == 1


def test_mapping_forbids_unknown_keys() -> None:
    with pytest.raises(ValidationError):
        RecordsMapping(heigth_field="x")  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        RecordsMapping(storey_height_m=0)
