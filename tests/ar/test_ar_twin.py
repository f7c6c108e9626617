"""``pipeline.ar.twin``: the exported twin as an AR client reads it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pyproj
import pytest
from ar.ar_twin_factory import (
    BOXES,
    CRS,
    EGM96,
    NODATA_FROM_X,
    X0,
    Y0,
    build_twin,
    dtm_H,
    to_lonlat,
)

from pipeline.ar.frames import GeoidGrid, LocalENU
from pipeline.ar.twin import Twin
from pipeline.errors import UserInputError

pytestmark = pytest.mark.skipif(not EGM96.is_file(), reason="apt-get install -y proj-data")


def test_open_out_or_twin_folder(out, twin):
    assert twin.out_dir == out and twin.twin_dir == out / "twin"
    alone = Twin.open(out / "twin")
    assert alone.out_dir == out  # the manifest beside twin/ is found either way
    assert twin.heights_in_ecef == "orthometric-converted"
    assert twin.geoid is not None and twin.geoid.path.name == "egm96_15.gtx"
    assert len(twin.tiles) == 1


def test_buildings_attributes(twin):
    b = twin.buildings
    assert b.ids == ("A", "B", "C") and len(b) == 3
    assert b.row("B") == 1 and b.lod[2] == "1.3"
    for i, (x0, y0, x1, _, h) in enumerate(BOXES.values()):
        assert b.ground_z[i] == pytest.approx(dtm_H((x0 + x1) / 2), abs=1e-3)
        assert b.height[i] == pytest.approx(h) and b.roof_z[i] == pytest.approx(b.ground_z[i] + h)
        assert b.lod[i] == "1.2"
        ring = b.rings[i][0]
        assert ring.shape[1] == 2 and np.allclose(ring[0], ring[-1])
        lon, lat = to_lonlat(x0, y0)
        assert np.min(np.hypot(ring[:, 0] - lon, ring[:, 1] - lat)) < 2e-7  # GeoJSON 1e-7 deg


def test_mesh_enu_is_exact(twin):
    """Box corners from the working CRS + geoid land on mesh vertices to < 1 mm."""
    geoid = GeoidGrid(EGM96)
    frame = LocalENU(*to_lonlat(85, 65), 450.0)
    mesh = twin.mesh_enu(frame)
    assert mesh.vertices.dtype == np.float64 and mesh.triangles.shape[1] == 3
    assert len(mesh.building_index) == len(mesh.triangles)
    assert set(np.unique(mesh.building_index)) == {0, 1, 2}
    to_ll = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    for i, (x0, y0, x1, y1, _) in enumerate(BOXES.values()):
        xs, ys = np.array([x0, x1, x1, x0]) + X0, np.array([y0, y0, y1, y1]) + Y0
        lon, lat = to_ll.transform(xs, ys)
        for H in (twin.buildings.ground_z[i], twin.buildings.roof_z[i]):
            enu = frame.from_geodetic(lon, lat, geoid.to_ellipsoidal(lon, lat, np.full(4, H)))
            verts = mesh.vertices[np.unique(mesh.triangles[mesh.building_index == i])]
            d = np.linalg.norm(enu[:, None, :] - verts[None, :, :], axis=-1).min(axis=1)
            assert d.max() < 1e-3, d
    # The same mesh in another frame is the same solid (rigid ECEF round trip).
    other = twin.mesh_enu(LocalENU(*to_lonlat(0, 0), 400.0))
    a = frame.enu_to_ecef(mesh.vertices)
    b = LocalENU(*to_lonlat(0, 0), 400.0).enu_to_ecef(other.vertices)
    assert np.abs(a - b).max() < 1e-6


def test_ground_and_coverage(twin):
    geoid = GeoidGrid(EGM96)
    dx = np.array([10.5, 33.25, 120.0, 150.5])
    dy = np.array([20.5, 140.0, 60.0, 199.0])
    lon, lat = np.array([to_lonlat(a, b) for a, b in zip(dx, dy, strict=True)]).T
    H = twin.ground_H(lon, lat)
    assert np.allclose(H, dtm_H(dx), atol=2e-3)  # bilinear on a plane is exact
    h = twin.ground_h(lon, lat)
    assert np.allclose(h, geoid.to_ellipsoidal(lon, lat, dtm_H(dx)), atol=2e-3)
    lon2, lat2 = np.array(
        [to_lonlat(*p) for p in [(NODATA_FROM_X + 5, 50), (-5, 50), (100, 205), (100, 100)]]
    ).T
    assert twin.covers(lon2, lat2).tolist() == [False, False, False, True]
    assert np.isnan(twin.ground_h(lon2[:3], lat2[:3])).all()


def test_coverage_without_dtm_uses_tile_bounds(out, tmp_path):
    shutil.copytree(out / "twin", tmp_path / "twin")
    t = Twin.open(tmp_path / "twin")
    assert t.out_dir is None
    w, s, e, n = t.bounds_wgs84()
    assert t.covers([(w + e) / 2, e + 0.01], [(s + n) / 2, n]).tolist() == [True, False]
    with pytest.raises(UserInputError, match="no DTM"):
        t.ground_h(w, s)


def test_unreadable_files_are_named(out, tmp_path):
    with pytest.raises(UserInputError, match="index.json"):
        Twin.open(tmp_path)
    shutil.copytree(out / "twin", tmp_path / "twin")
    glb = next((tmp_path / "twin" / "tiles").glob("*.glb"))
    glb.write_bytes(b"glTF garbage")
    with pytest.raises(UserInputError) as exc:
        Twin.open(tmp_path)
    assert exc.value.path == glb or str(glb) in str(exc.value)
    glb.unlink()
    with pytest.raises(UserInputError, match="missing"):
        Twin.open(tmp_path)
    (tmp_path / "twin" / "buildings.geojson").write_text("[1, 2")
    with pytest.raises(UserInputError, match="buildings.geojson"):
        Twin.open(tmp_path)
    idx = tmp_path / "twin" / "index.json"
    idx.write_text(json.dumps({"format": "other"}))
    with pytest.raises(UserInputError, match="twin-index"):
        Twin.open(tmp_path)


def test_geoid_grid_must_match_the_export(out, tmp_path):
    fake = tmp_path / "egm96_15.gtx"
    fake.write_bytes(EGM96.read_bytes()[:-8] + b"\0" * 8)
    t = Twin.open(out, geoid_grid=fake)
    with pytest.raises(UserInputError, match="sha256"):
        _ = t.geoid


def test_import_is_light():
    code = (
        "import sys, pipeline.ar.twin, pipeline.ar.validate, pipeline.ar.place; "
        "print([m for m in ('rasterio', 'dask', 'geopandas', 'open3d', 'pipeline.stages') "
        "if m in sys.modules])"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"


def test_ellipsoidal_twin_needs_no_geoid(tmp_path):
    from pipeline.ar.models import Registrations
    from pipeline.ar.place import place_registrations
    from pipeline.ar.validate import validate_registrations

    t = Twin.open(build_twin(tmp_path, ellipsoidal_heights=True))
    assert t.heights_in_ecef == "ellipsoidal" and t.geoid is None
    lon, lat = to_lonlat(30.5, 30.5)
    assert float(t.ground_h(lon, lat)) == pytest.approx(dtm_H(30.5), abs=1e-3)
    pos = {"lat": lat, "lon": lon, "h": dtm_H(30.5), "height_ref": "orthometric"}
    reg = Registrations.model_validate(
        {"objects": [{"id": "o", "kind": "ground", "size_m": [1, 1, 1], "position": pos}]}
    )
    pytest.importorskip("open3d")
    obj = validate_registrations(reg, t)["objects"][0]
    cov = next(c for c in obj["checks"] if c["check"] == "coverage")
    assert cov["status"] == "fail" and "geoid" in cov["reason"]
    placed = place_registrations(reg, t)["objects"][0]
    assert placed["result"] == "not_movable" and "geoid" in placed["reason"]
