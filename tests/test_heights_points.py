"""Roof statistics from point-cloud points per footprint, and streaming points from LAS."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import shapely
from affine import Affine

from pipeline.heights import HeightsParams, measure_buildings
from pipeline.heights.points import RoofPointAccumulator, roof_point_stats
from pipeline.heights.zonal import zonal_stats


def _cloud(seed: int = 0):
    rng = np.random.default_rng(seed)
    n = 20_000
    x = rng.uniform(0, 40, n)
    y = rng.uniform(0, 20, n)
    z = rng.normal(10, 1, n).astype(np.float32)
    cls = rng.choice(np.array([1, 2, 6], np.uint8), n)
    return x, y, z, cls


def test_percentiles_equal_numpy_over_the_roof_points_inside() -> None:
    x, y, z, cls = _cloud()
    fps = [shapely.box(2, 2, 12, 12), shapely.Polygon([(20, 2), (35, 2), (28, 15)]), None]
    chunks = [(x[i : i + 3000], y[i : i + 3000], z[i : i + 3000], cls[i : i + 3000])
              for i in range(0, len(x), 3000)]  # fmt: skip
    st = roof_point_stats(fps, chunks, percentiles=(50.0, 90.0))
    for k, fp in enumerate(fps[:2]):
        inside = shapely.intersects(fp, shapely.points(x, y)) & (cls == 6)
        assert st.count[k] == inside.sum() > 100
        for q in (50.0, 90.0):
            assert st.percentiles[q][k] == float(np.percentile(z[inside], q))
        assert st.maximum[k] == z[inside].max()
    assert st.count[2] == 0 and np.isnan(st.percentiles[90.0][2])
    # Every class when classes is empty.
    st_all = roof_point_stats(fps[:1], [(x, y, z, cls)], classes=())
    assert st_all.count[0] == shapely.intersects(fps[0], shapely.points(x, y)).sum()


def test_vertex_radius_adds_points_near_vertices_once() -> None:
    fp = shapely.box(0, 0, 10, 10)
    x = np.array([5.0, 10.0, 11.0, 12.5, 5.0])  # inside, on edge, 1 m and 2.5 m off a corner
    y = np.array([5.0, 5.0, 10.0, 10.0, 11.0])  # last: 1 m off an edge, 5 m from vertices
    z = np.arange(5, dtype=np.float32)
    cls = np.full(5, 6, np.uint8)
    inside = RoofPointAccumulator([fp])
    inside.add(x, y, z, cls)
    assert inside.stats().count.tolist() == [2]  # boundary counts
    near = RoofPointAccumulator([fp], vertex_radius_m=3.0)
    near.add(x, y, z, cls)
    assert near.stats().count.tolist() == [4]


def test_measure_buildings_takes_roof_from_points() -> None:
    t = Affine(0.5, 0, 0, 0, -0.5, 20.0)
    dsm = np.full((40, 80), 2.0, np.float32)
    dsm[4:24, 4:24] = 12.0  # building 0 (2..12 m), DSM says 12
    dsm[4:24, 40:60] = 15.0  # building 1 (20..30 m)
    dtm = np.full_like(dsm, 2.0)
    fps = [shapely.box(2, 8, 12, 18), shapely.box(20, 8, 30, 18)]
    # Roof points: building 0 at 11 m (+ a few higher); building 1 only three points.
    rng = np.random.default_rng(1)
    x = np.r_[rng.uniform(2, 12, 500), [25.0, 25.5, 26.0]]
    y = np.r_[rng.uniform(8, 18, 500), [12.0, 12.0, 12.0]]
    z = np.r_[np.full(500, 11.0), [20.0, 20.0, 20.0]].astype(np.float32)
    z[:20] = 13.0
    pts = roof_point_stats(fps, [(x, y, z, np.full(x.size, 6, np.uint8))],
                           percentiles=(50.0, 70.0, 90.0))  # fmt: skip
    params = HeightsParams(plane_backend="numpy")
    table = measure_buildings(fps, dsm, dtm, t, params=params, ids=["a", "b"], roof_points=pts)
    assert table["roof_z_p90"].tolist() == [11.0, 15.0]
    assert table["roof_z_max"].tolist() == [13.0, 15.0]
    assert table["height"].tolist() == [9.0, 13.0]
    codes = [[f["code"] for f in fl] for fl in table["flags"]]
    assert "roof_from_dsm" not in codes[0] and "roof_from_dsm" in codes[1]
    # Without points: the DSM's values.
    plain = measure_buildings(fps, dsm, dtm, t, params=params, ids=["a", "b"])
    assert plain["roof_z_p90"].tolist() == [12.0, 15.0]


def test_iter_points_in_bbox_streams_and_filters(tmp_path: Path) -> None:
    from pipeline.pointcloud import scan_point_clouds
    from pipeline.pointcloud.query import iter_points_in_bbox
    from pipeline.pointcloud.synthetic import synthetic_points, write_las

    pts = synthetic_points(size_m=30.0, density_per_m2=4.0, buildings=((5, 5, 15, 15, 6.0),))
    path = write_las(tmp_path / "a.laz", pts, crs="EPSG:28992")
    survey = scan_point_clouds([path], crs_override=None, chunk_points=700)
    box = (1004.0, 2004.0, 1016.0, 2016.0)
    got = list(iter_points_in_bbox(survey, box))
    assert len(got) > 1  # several chunks
    x = np.concatenate([g[0] for g in got])
    las = laspy.read(path)  # stored (quantised) coordinates
    xs, ys = np.asarray(las.x), np.asarray(las.y)
    expect = (xs >= 1004) & (xs <= 1016) & (ys >= 2004) & (ys <= 2016)
    assert x.size == expect.sum()
    # Same answer from the cloud as from the arrays.
    fp = [shapely.box(1006.0, 2006.0, 1014.0, 2014.0)]
    a = roof_point_stats(fp, iter_points_in_bbox(survey, box), percentiles=(90.0,))
    chunk = (xs, ys, np.asarray(las.z), np.asarray(las.classification))
    b = roof_point_stats(fp, [chunk], percentiles=(90.0,))
    assert a.count[0] == b.count[0] > 100
    assert a.percentiles[90.0][0] == b.percentiles[90.0][0]
    # Files that miss the box are not read.
    assert list(iter_points_in_bbox(survey, (0.0, 0.0, 10.0, 10.0))) == []


def test_roof_point_stats_match_zonal_stats_definition() -> None:
    # Same percentile code as the raster path: a "raster" of one zone gives the same numbers.
    z = np.random.default_rng(5).normal(0, 3, 1001).astype(np.float32)
    fp = [shapely.box(-1, -1, 2, 2)]
    st = roof_point_stats(fp, [(np.zeros(z.size), np.zeros(z.size), z, np.full(z.size, 6))])
    ref = zonal_stats(np.ones((1, z.size), np.int32), z[None, :], 1)
    assert st.percentiles[50.0][0] == ref.percentiles[50.0][0] == float(np.percentile(z, 50))
