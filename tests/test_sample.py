"""Tests of the synthetic sample-survey generator (pipeline.sample)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
import shapely
import yaml
from pyproj import Transformer
from rasterio import features
from shapely.geometry import shape

from pipeline.errors import UserInputError
from pipeline.sample import SamplePaths, generate_sample
from pipeline.sample.grid import Grid
from pipeline.sample.roofs import rasterise_roof
from pipeline.sample.scene import make_scene

EXTENT = 160.0
GSD = 0.25
SEED = 3


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> SamplePaths:
    return generate_sample(tmp_path_factory.mktemp("s"), seed=SEED, extent_m=EXTENT, gsd_m=GSD)


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _truth(paths: SamplePaths) -> list[dict]:
    return _load(paths.truth_buildings)["features"]


def _hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    a = generate_sample(tmp_path / "a", seed=5, extent_m=80, gsd_m=0.5)
    b = generate_sample(tmp_path / "b", seed=5, extent_m=80, gsd_m=0.5)
    c = generate_sample(tmp_path / "c", seed=6, extent_m=80, gsd_m=0.5)
    ha, hb, hc = _hashes(a.dsm.parent), _hashes(b.dsm.parent), _hashes(c.dsm.parent)
    assert len(ha) == 9
    assert ha == hb
    assert ha["dsm.tif"] != hc["dsm.tif"]
    assert ha["truth/buildings.geojson"] != hc["truth/buildings.geojson"]


def test_files_only_final_names(sample: SamplePaths) -> None:
    folder = sample.dsm.parent
    names = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    assert names == [
        "dsm.tif",
        "dtm.tif",
        "odm_orthophoto.tif",
        "records.geojson",
        "registrations.json",
        "truth/buildings.geojson",
        "truth/discrepancies.json",
        "truth/registrations.json",
        "workflow.yaml",
    ]


def test_rasters_grid_crs_dtypes_nodata(sample: SamplePaths) -> None:
    n = int(EXTENT / GSD)
    with (
        rasterio.open(sample.orthophoto) as o,
        rasterio.open(sample.dsm) as s,
        rasterio.open(sample.dtm) as t,
    ):
        for ds in (o, s, t):
            assert ds.crs.to_epsg() == 5186
            assert (ds.width, ds.height) == (n, n)
            assert ds.res == (GSD, GSD)
            assert ds.transform == o.transform
            assert ds.block_shapes[0] == (256, 256)
            assert ds.compression.name == "deflate"
        left, bottom, right, top = o.bounds
        assert abs((left + right) / 2 - 200_000) < 1 and abs((top + bottom) / 2 - 550_000) < 1
        assert o.count == 4 and o.dtypes == ("uint8",) * 4
        assert o.colorinterp[3].name == "alpha"
        assert s.dtypes == ("float32",) and t.dtypes == ("float32",)
        assert s.nodata == -9999 and t.nodata == -9999
        alpha = o.read(4)
        dsm, dtm = s.read(1), t.read(1)
    assert set(np.unique(alpha)) <= {0, 255}
    np.testing.assert_array_equal(alpha == 0, dsm == -9999)
    np.testing.assert_array_equal(dsm == -9999, dtm == -9999)
    valid = alpha == 255
    assert valid.mean() > 0.8
    assert dtm[valid].min() >= 30.0 and dtm[valid].max() <= 120.0
    # DSM = terrain + objects: never meaningfully below the DTM
    assert np.percentile(dsm[valid] - dtm[valid], 0.1) > -0.2


def test_workflow_yaml(sample: SamplePaths) -> None:
    text = sample.workflow.read_text()
    assert text.startswith(
        f"# twin-pipeline workflow for a synthetic sample survey (seed {SEED})\n"
    )
    assert yaml.safe_load(text) == {
        "name": f"sample-seed{SEED}",
        "inputs": {
            "orthophoto": "odm_orthophoto.tif",
            "dsm": "dsm.tif",
            "dtm": "dtm.tif",
            "records": "records.geojson",
            "records_mapping": {"id_field": "record_id"},
            "registrations": "registrations.json",
        },
        "tiling": {"tile_size_m": 80.0, "overlap_m": 8.0},
        "stages": {"export": {"geoid_grid": "egm96_15.gtx"}},
        "output": "out",
    }


def test_truth_properties_and_geometry(sample: SamplePaths) -> None:
    doc = _load(sample.truth_buildings)
    assert doc["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::5186"
    feats = doc["features"]
    assert feats
    keys = ["id", "shape", "roof_type", "height", "eave_height", "ridge_height", "ground_z",
            "roof_z_p70", "storeys"]  # fmt: skip
    polys = []
    for f in feats:
        p = f["properties"]
        assert list(p) == keys
        assert p["shape"] in {"rectangle", "L", "T", "U", "courtyard"}
        assert p["roof_type"] in {"flat", "gable", "hip", "shed", "multi-level"}
        assert 3.0 <= p["height"] <= 35.0
        assert p["eave_height"] <= p["ridge_height"] + 1e-6
        assert abs(p["roof_z_p70"] - p["ground_z"] - p["height"]) < 2e-3
        g = shape(f["geometry"])
        assert g.is_valid and 55.0 <= g.area <= 1550.0
        polys.append(g)
    # non-overlapping (touching walls allowed), not axis-aligned
    tree = shapely.STRtree(polys)
    a, b = tree.query(polys, predicate="intersects")
    for i, j in zip(a, b, strict=True):
        if i < j:
            assert polys[i].intersection(polys[j]).area < 0.01
    with rasterio.open(sample.dsm) as ds:
        gdal_crs = ds.crs
    pyogrio = pytest.importorskip("pyogrio")
    assert pyogrio.read_info(sample.truth_buildings)["crs"] == gdal_crs.to_string()


def test_building_count_scales_with_area() -> None:
    for extent in (120.0, 300.0):
        area_factor = extent * extent / 160_000.0
        for seed in range(3):
            n = len(make_scene(seed, 199_000.0, 549_000.0, extent).buildings)
            assert 30 * area_factor <= n <= 150 * area_factor, (extent, seed, n)


def test_all_shapes_and_roof_types_over_seeds() -> None:
    shapes, roofs, holes, touching, angles = set(), set(), 0, 0, []
    for seed in range(4):
        scene = make_scene(seed, 199_000.0, 549_000.0, 200.0)
        polys = [b.footprint.polygon for b in scene.buildings]
        for b in scene.buildings:
            shapes.add(b.footprint.shape)
            roofs.add(b.roof.roof_type)
            holes += len(b.footprint.polygon.interiors)
            angles.append(np.degrees(b.footprint.theta) % 90)
            if b.roof.roof_type == "multi-level":
                assert len({p.eave for p in b.roof.parts}) >= 2
        tree = shapely.STRtree(polys)
        a, c = tree.query(polys, predicate="touches")
        touching += int((a < c).sum())
    assert shapes == {"rectangle", "L", "T", "U", "courtyard"}
    assert roofs == {"flat", "gable", "hip", "shed", "multi-level"}
    assert holes > 0 and touching > 0
    angles = np.array(angles)
    assert np.mean((angles < 2) | (angles > 88)) < 0.2


def _scene_and_grid():
    x0, y0 = 200_000 - EXTENT / 2, 550_000 + EXTENT / 2
    scene = make_scene(SEED, x0, y0 - EXTENT, EXTENT)
    n = int(round(EXTENT / GSD))
    return scene, Grid(x0, y0, GSD, n, n)


def test_truth_height_is_p70_of_true_roof(sample: SamplePaths) -> None:
    scene, grid = _scene_and_grid()
    truth = {f["properties"]["id"]: f["properties"] for f in _truth(sample)}
    assert len(truth) == len(scene.buildings) >= 5
    for b in scene.buildings:
        roof = rasterise_roof(b.footprint, b.roof, grid)
        z = roof.z_rel[np.isfinite(roof.z_rel)]
        # pixel count matches the footprint area
        assert abs(z.size * GSD**2 - b.footprint.polygon.area) < 0.05 * b.footprint.polygon.area
        assert truth[b.id]["height"] == pytest.approx(np.percentile(z, 70), abs=1e-3)
        assert truth[b.id]["ground_z"] == pytest.approx(b.ground_z, abs=1e-3)


def test_truth_heights_match_dsm(sample: SamplePaths) -> None:
    """p70 of DSM - ground_z inside eroded footprints is the true roof's, within the noise."""
    scene, grid = _scene_and_grid()
    with rasterio.open(sample.dsm) as ds:
        dsm, transform = ds.read(1), ds.transform
    truth = {f["properties"]["id"]: f["properties"] for f in _truth(sample)}
    errors, flat_errors = [], []
    for b in scene.buildings:
        inner = b.footprint.polygon.buffer(-0.75)
        if inner.is_empty:
            continue
        m = features.geometry_mask([inner], dsm.shape, transform, invert=True)
        roof = rasterise_roof(b.footprint, b.roof, grid)
        true_rel = np.full(dsm.shape, np.nan, np.float32)
        h, w = roof.z_rel.shape
        true_rel[roof.row0 : roof.row0 + h, roof.col0 : roof.col0 + w] = roof.z_rel
        ref = np.percentile(true_rel[m], 70)
        est = np.percentile(dsm[m] - truth[b.id]["ground_z"], 70)
        errors.append(abs(est - ref))
        if b.roof.roof_type == "flat":
            flat_errors.append(abs(est - truth[b.id]["height"]))
    errors = np.array(errors)
    assert errors.size >= 5
    # DSM noise is a few cm (more where a tree crown overhangs the roof)
    assert np.median(errors) < 0.05
    assert np.mean(errors < 0.25) >= 0.9
    # on a flat roof the eroded p70 is the deck: the truth height within noise
    assert all(e < 0.1 for e in flat_errors)


def test_dtm_interpolated_under_buildings_and_trees(sample: SamplePaths) -> None:
    scene = make_scene(SEED, 200_000 - EXTENT / 2, 550_000 - EXTENT / 2, EXTENT)
    with rasterio.open(sample.dtm) as t, rasterio.open(sample.dsm) as s:
        dtm, dsm, transform = t.read(1), s.read(1), t.transform
    n = dtm.shape[0]
    xs = transform.c + (np.arange(n) + 0.5) * GSD
    ys = transform.f - (np.arange(n) + 0.5) * GSD
    terrain = scene.terrain.grid(xs, ys)
    valid = dtm != -9999
    polys = [b.footprint.polygon for b in scene.buildings]
    under = features.geometry_mask(polys, dtm.shape, transform, invert=True) & valid
    outside = ~features.geometry_mask([p.buffer(1.5) for p in polys], dtm.shape, transform,
                                      invert=True) & valid  # fmt: skip
    diff_under = dtm[under] - terrain[under]
    # a smooth fill near the true ground, but not the true ground itself
    assert np.abs(diff_under).max() < 1.0
    assert np.abs(diff_under).mean() > 0.005
    # away from buildings the DTM is the terrain plus a few cm, trees and cars removed
    assert np.abs(dtm[outside] - terrain[outside]).max() < 0.2
    trees = outside & (dsm - terrain > 2.0)
    assert trees.sum() > 100
    assert np.abs(dtm[trees] - terrain[trees]).max() < 0.2
    assert np.all(dsm[under] - dtm[under] > 2.0)


def _records(paths: SamplePaths) -> dict[str, dict]:
    return {f["properties"]["record_id"]: f for f in _load(paths.records)["features"]}


def test_records_format(sample: SamplePaths) -> None:
    doc = _load(sample.records)
    assert "crs" not in doc
    for f in doc["features"]:
        p = f["properties"]
        assert isinstance(p["record_id"], str)
        assert ("height" in p) != ("building:levels" in p)
        if "height" in p:
            assert isinstance(p["height"], float)
        else:
            assert isinstance(p["building:levels"], int)
        lon, lat = np.array(shapely.get_coordinates(shape(f["geometry"]))).mean(axis=0)
        assert 126.0 < lon < 128.0 and 37.0 < lat < 38.0
        assert shape(f["geometry"]).exterior.is_ccw if f["geometry"]["type"] == "Polygon" else True


def test_discrepancy_bookkeeping(tmp_path: Path) -> None:
    paths = generate_sample(tmp_path, seed=1, extent_m=220.0, gsd_m=0.5)
    disc = _load(paths.truth_discrepancies)
    truth = {f["properties"]["id"]: f for f in _truth(paths)}
    records = _records(paths)
    to_xy = Transformer.from_crs("EPSG:4326", "EPSG:5186", always_xy=True)

    def rec_geom(rid: str):
        g = shape(records[rid]["geometry"])
        return shapely.transform(g, lambda c: np.column_stack(to_xy.transform(c[:, 0], c[:, 1])))

    entries = disc["discrepancies"]
    kinds = [e["kind"] for e in entries]
    assert disc["counts"] == {k: kinds.count(k) for k in disc["counts"]}
    assert set(kinds) == {"missing", "demolished", "offset", "wrong_height", "split", "merged"}
    n = len(truth)
    assert 0.05 * n <= kinds.count("missing") <= 0.15 * n
    rec_geoms = {rid: rec_geom(rid) for rid in records}
    rec_tree_ids = list(rec_geoms)
    rec_tree = shapely.STRtree([rec_geoms[r] for r in rec_tree_ids])
    claimed: dict[int, int] = {}
    for e in entries:
        ids = e["building_ids"]
        for i in ids:
            claimed[i] = claimed.get(i, 0) + 1
        if e["kind"] == "missing":
            assert e["record_id"] is None and len(ids) == 1
            fp = shape(truth[ids[0]]["geometry"])
            hits = rec_tree.query(fp, predicate="intersects")
            assert all(
                rec_geoms[rec_tree_ids[h]].intersection(fp).area < 0.05 * fp.area for h in hits
            )
            continue
        g = rec_geoms[e["record_id"]]
        if e["kind"] == "demolished":
            assert ids == []
            assert not any(shape(t["geometry"]).intersects(g) for t in truth.values())
        elif e["kind"] == "offset":
            fp = shape(truth[ids[0]]["geometry"])
            d = np.array(g.centroid.coords[0]) - np.array(fp.centroid.coords[0])
            np.testing.assert_allclose(d, e["offset_m"], atol=0.01)
            assert 1.0 <= np.hypot(*e["offset_m"]) <= 3.0
        elif e["kind"] == "wrong_height":
            assert abs(records[e["record_id"]]["properties"]["height"] - e["true_height"][0]) > 3.0
        elif e["kind"] == "merged":
            assert len(ids) == 2
            area = sum(shape(truth[i]["geometry"]).area for i in ids)
            assert abs(g.area - area) < 0.01 * area
    splits = [e for e in entries if e["kind"] == "split"]
    for e in splits:
        same = [s for s in splits if s["building_ids"] == e["building_ids"]]
        assert len(same) == 2
        area = shape(truth[e["building_ids"][0]]["geometry"]).area
        assert abs(sum(rec_geoms[s["record_id"]].area for s in same) - area) < 0.01 * area
    # every building has at most one kind of error (a split one is listed for both halves)
    assert all(c in (1, 2) for c in claimed.values())
    # records not listed match a building of the truth
    listed = {e["record_id"] for e in entries}
    for rid, g in rec_geoms.items():
        if rid in listed:
            continue
        best = max(shape(t["geometry"]).intersection(g).area / g.area for t in truth.values())
        assert best > 0.9


def test_records_shift_applied(tmp_path: Path) -> None:
    a = generate_sample(tmp_path / "a", seed=2, extent_m=80, gsd_m=0.5)
    b = generate_sample(tmp_path / "b", seed=2, extent_m=80, gsd_m=0.5, records_shift_m=(4.0, -2.5))
    assert _load(b.truth_discrepancies)["records_shift_m"] == [4.0, -2.5]
    assert a.dsm.read_bytes() == b.dsm.read_bytes()
    assert a.truth_buildings.read_bytes() == b.truth_buildings.read_bytes()
    to_xy = Transformer.from_crs("EPSG:4326", "EPSG:5186", always_xy=True)
    ra, rb = _records(a), _records(b)
    assert ra.keys() == rb.keys()
    for rid in ra:
        ca = np.mean(shapely.get_coordinates(shape(ra[rid]["geometry"])), axis=0)
        cb = np.mean(shapely.get_coordinates(shape(rb[rid]["geometry"])), axis=0)
        d = np.subtract(to_xy.transform(*cb), to_xy.transform(*ca))
        np.testing.assert_allclose(d, [4.0, -2.5], atol=0.01)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"extent_m": 0.0}, "extent_m"),
        ({"extent_m": -5.0}, "extent_m"),
        ({"extent_m": float("nan")}, "extent_m"),
        ({"gsd_m": 0.0}, "gsd_m"),
        ({"extent_m": 50.0, "gsd_m": 6.0}, "gsd_m"),
        ({"crs": "EPSG:4326"}, "crs"),
        ({"crs": "not a crs"}, "crs"),
        ({"records_shift_m": (1.0,)}, "records_shift_m"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_arguments(tmp_path: Path, kwargs: dict, field: str) -> None:
    with pytest.raises(UserInputError) as info:
        generate_sample(tmp_path, **kwargs)
    assert info.value.field == field
    assert not any(tmp_path.iterdir())


def test_other_projected_crs(tmp_path: Path) -> None:
    paths = generate_sample(tmp_path, seed=0, extent_m=60, gsd_m=0.5, crs="EPSG:32652")
    with rasterio.open(paths.dsm) as ds:
        assert ds.crs.to_epsg() == 32652
        lon, lat = Transformer.from_crs(32652, 4326, always_xy=True).transform(
            (ds.bounds.left + ds.bounds.right) / 2, (ds.bounds.top + ds.bounds.bottom) / 2
        )
    assert 120.0 <= lon <= 132.0
