"""Meshes, footprint repair and the tile scheme of pipeline.export (no files)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from pipeline.export.enu import TileFrame, enu_from_gltf, gltf_from_enu, lonlat_of
from pipeline.export.geoid import HeightModel
from pipeline.export.geometry import repair_footprints
from pipeline.export.mesh import Block, build_mesh, triangulate
from pipeline.export.scheme import TileScheme

CRS = "EPSG:5186"
X0, Y0 = 200_000.0, 550_000.0
ELLIPSOIDAL = HeightModel(None, "ellipsoidal", "ellipsoidal")


def frame_at(x: float, y: float, h: float = 0.0) -> TileFrame:
    lon, lat = lonlat_of(CRS, [x], [y])
    return TileFrame(float(lon[0]), float(lat[0]), h)


def closed_and_outward(mesh) -> None:
    """Every edge in exactly two triangles, in opposite directions; volume positive."""
    key = np.round(mesh.positions / 1e-4).astype(np.int64)
    _, vid = np.unique(key, axis=0, return_inverse=True)
    tri = vid.reshape(-1)[mesh.indices.reshape(-1)].reshape(-1, 3)
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    directed = {tuple(e) for e in edges.tolist()}
    assert len(directed) == len(edges), "an edge is used twice in the same direction"
    for a, b in directed:
        assert (b, a) in directed, f"open edge {a}-{b}"
    p = mesh.positions[mesh.indices]
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0
    assert volume > 0


def face_normals_agree(mesh) -> None:
    p = mesh.positions[mesh.indices]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    vn = mesh.normals[mesh.indices].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", fn, vn) > 0.99)
    assert np.allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-9)


def test_triangulate_polygon_with_hole_covers_area_ccw():
    outer = box(X0, Y0, X0 + 20, Y0 + 10)
    poly = shapely.orient_polygons(
        Polygon(outer.exterior.coords, [box(X0 + 5, Y0 + 3, X0 + 8, Y0 + 6).exterior.coords])
    )
    coords, rings, tri = triangulate(poly)
    assert len(rings) == 2 and len(coords) == 8
    xy = coords - coords[0]
    a = xy[tri]
    area2 = (a[:, 1, 0] - a[:, 0, 0]) * (a[:, 2, 1] - a[:, 0, 1]) - (a[:, 1, 1] - a[:, 0, 1]) * (
        a[:, 2, 0] - a[:, 0, 0]
    )
    assert np.all(area2 > 0)
    assert area2.sum() / 2 == pytest.approx(poly.area, rel=1e-9)


@pytest.mark.parametrize(
    "poly",
    [
        box(X0, Y0, X0 + 12, Y0 + 8),
        # L shape with a courtyard
        Polygon(
            [
                (X0, Y0),
                (X0 + 30, Y0),
                (X0 + 30, Y0 + 10),
                (X0 + 10, Y0 + 10),
                (X0 + 10, Y0 + 25),
                (X0, Y0 + 25),
            ],
            [[(X0 + 2, Y0 + 2), (X0 + 6, Y0 + 2), (X0 + 6, Y0 + 6), (X0 + 2, Y0 + 6)]],
        ),  # fmt: skip
    ],
)
def test_prism_closed_outward_with_unit_normals(poly):
    poly = shapely.orient_polygons(poly)
    frame = frame_at(X0 + 5, Y0 + 5, 30.0)
    mesh, failed = build_mesh([Block(poly, 30.0, 42.5, 0)], CRS, ELLIPSOIDAL, frame)
    assert failed == []
    closed_and_outward(mesh)
    face_normals_agree(mesh)
    # caps at the right heights: ENU up of the roof ~ 12.5 m above the floor
    assert mesh.positions[:, 2].max() == pytest.approx(12.5, abs=0.01)
    assert mesh.positions[:, 2].min() == pytest.approx(0.0, abs=0.01)


def test_mirrored_ring_orientation_input_still_outward():
    # A clockwise exterior (not oriented by the caller) must still give an outward mesh.
    poly = Polygon(list(box(X0, Y0, X0 + 10, Y0 + 10).exterior.coords)[::-1])
    assert not poly.exterior.is_ccw
    mesh, _ = build_mesh([Block(poly, 0.0, 5.0, 0)], CRS, ELLIPSOIDAL, frame_at(X0, Y0))
    closed_and_outward(mesh)


def test_gltf_axes_are_a_proper_rotation():
    enu = np.array([[1.0, 2.0, 3.0]])
    g = gltf_from_enu(enu)
    assert g.tolist() == [[1.0, 3.0, -2.0]]
    assert np.allclose(enu_from_gltf(g), enu)
    m = np.array([gltf_from_enu(np.eye(3)[i]) for i in range(3)]).T
    assert np.linalg.det(m) == pytest.approx(1.0)


def test_tile_transform_maps_origin_and_up():
    f = frame_at(X0, Y0, 55.0)
    m = np.asarray(f.transform()).reshape(4, 4).T  # column-major
    assert np.allclose(m[:3, 3], f.origin_ecef)
    up = m[:3, 2]
    assert np.allclose(up, f.origin_ecef / np.linalg.norm(f.origin_ecef), atol=5e-3)
    assert np.allclose(m[:3, :3].T @ m[:3, :3], np.eye(3))


def test_repair_degenerate_footprints():
    bowtie = Polygon([(0, 0), (10, 10), (10, 0), (0, 10)])
    flat = Polygon([(0, 0), (10, 0), (20, 0)])
    spike = Polygon([(0, 0), (10, 0), (10, 10), (10, 20), (10, 10), (0, 10)])
    parts, repaired, skipped = repair_footprints(
        np.array([box(0, 0, 5, 5), bowtie, flat, None, spike], dtype=object), 0.01
    )
    assert repaired.tolist() == [False, True, True, False, True]
    assert skipped.tolist() == [False, False, True, True, False]
    assert len(parts[1]) == 2 and all(p.is_valid and p.exterior.is_ccw for p in parts[1])
    assert parts[4][0].area == pytest.approx(100.0)


def test_failed_triangulation_is_reported_not_raised():
    tiny = Polygon([(X0, Y0), (X0 + 1e-9, Y0), (X0, Y0 + 1e-9)])
    good = box(X0, Y0, X0 + 5, Y0 + 5)
    mesh, failed = build_mesh(
        [Block(tiny, 0, 3, 0), Block(good, 0, 3, 1)], CRS, ELLIPSOIDAL, frame_at(X0, Y0)
    )
    assert failed == [0]
    assert set(np.unique(mesh.feature_ids)) == {1}


def test_tile_scheme_half_open_and_unique():
    s = TileScheme(100.0)
    col, row = s.col_row(np.array([0.0, 99.999, 100.0, -0.001]), np.array([0.0, 0, 0, 0]))
    assert col.tolist() == [0, 0, 1, -1]
    # A building straddling a tile edge goes to exactly one tile (its representative point).
    straddle = box(95, 10, 130, 20)
    assert s.assign(np.array([straddle], dtype=object)) == ["1_0"]
    assert s.bounds(1, 0) == (100.0, 0.0, 200.0, 100.0)
