"""Zonal statistics: identical to np.percentile per zone, pixel-centre inclusion, rings."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from affine import Affine

from pipeline.heights.ground import erode_labels, ring_labels
from pipeline.heights.zonal import group_pixels, rasterize_labels, zonal_stats


def test_percentiles_bit_identical_to_numpy() -> None:
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 40, (200, 200)).astype(np.int32)
    values = rng.normal(20, 15, (200, 200)).astype(np.float32)
    values[rng.random(values.shape) < 0.1] = np.nan
    qs = (0.0, 10.0, 50.0, 70.0, 90.0, 99.5, 100.0)
    z = zonal_stats(labels, values, 45, percentiles=qs)
    for k in range(1, 40):
        v = values[(labels == k) & np.isfinite(values)]
        assert z.count[k - 1] == v.size
        assert z.total[k - 1] == np.sum(labels == k)
        assert z.minimum[k - 1] == v.min() and z.maximum[k - 1] == v.max()
        assert z.mean[k - 1] == pytest.approx(v.astype(np.float64).mean(), rel=1e-12)
        for q in qs:
            assert z.percentiles[q][k - 1] == float(np.percentile(v, q))
    # Zones 40-45 have no pixels: NaN statistics, zero counts.
    assert np.all(z.count[39:] == 0) and np.all(np.isnan(z.percentiles[50.0][39:]))


def test_negative_values_and_valid_mask() -> None:
    labels = np.array([[1, 1, 1, 2]], np.int32)
    values = np.array([[-3.0, 2.0, -0.5, 7.0]], np.float32)
    z = zonal_stats(labels, values, 2, percentiles=(50.0,), valid=np.array([[1, 1, 1, 0]], bool))
    assert z.percentiles[50.0].tolist()[0] == -0.5
    assert z.minimum[0] == -3.0 and z.count.tolist() == [3, 0] and z.total.tolist() == [3, 1]


def test_pixel_centre_rule_and_holes() -> None:
    t = Affine(1.0, 0, 0, 0, -1.0, 10.0)
    outer = shapely.box(1.0, 1.0, 9.0, 9.0)
    with_hole = shapely.Polygon(outer.exterior.coords, [shapely.box(4, 4, 6, 6).exterior.coords])
    # A sliver that covers no pixel centre burns nothing.
    sliver = shapely.box(0.0, 0.0, 0.4, 0.4)
    labels = rasterize_labels([with_hole, sliver, None], t, (10, 10))
    assert np.sum(labels == 1) == 64 - 4
    assert np.sum(labels == 2) == 0
    order, start, count = group_pixels(labels, 3)
    assert count.tolist() == [60, 0, 0]
    assert np.all(labels.ravel()[order[start[0] : start[0] + count[0]]] == 1)


def test_ring_split_between_neighbours_and_excludes_buildings() -> None:
    labels = np.zeros((20, 40), np.int32)
    labels[5:15, 5:15] = 1
    labels[5:15, 19:29] = 2  # 4 px gap to building 1
    other = np.zeros_like(labels, bool)
    other[5:15, 33:38] = True
    ring = ring_labels(labels, gsd_m=1.0, inner_m=0.0, outer_m=3.0, exclude=other)
    assert not np.any(ring[labels > 0]) and not np.any(ring[other])
    # The gap columns 15..18: nearest building wins.
    assert np.all(ring[8, 15:17] == 1) and np.all(ring[8, 17:19] == 2)
    assert ring[8, 32] == 0  # next to the excluded building: distance 4 from building 2


def test_erosion_per_label_along_shared_wall() -> None:
    labels = np.zeros((10, 12), np.int32)
    labels[2:8, 1:6] = 1
    labels[2:8, 6:11] = 2  # shares a wall with 1
    e = erode_labels(labels, 1)
    assert np.all(e[3:7, 2:5] == 1) and np.all(e[3:7, 7:10] == 2)
    assert not np.any(e[:, 5:7])


def _random_polygons(rng: np.random.Generator, n: int) -> list[shapely.Geometry]:
    out = []
    for k in range(n):
        c = rng.uniform(105, 195, 2)
        r = rng.uniform(1, 15)
        m = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, m))
        rad = r * rng.uniform(0.3, 1, m)
        p = shapely.make_valid(shapely.Polygon(np.c_[c[0] + rad * np.cos(ang),
                                                     c[1] + rad * np.sin(ang)]))  # fmt: skip
        if k % 3 == 0:
            p = p.difference(shapely.Point(c).buffer(r * 0.2))  # a hole
        if k % 5 == 0:
            p = shapely.union(p, shapely.box(c[0] + 20, c[1], c[0] + 25, c[1] + 4))  # 2 parts
        if k % 7 == 0:  # edges on pixel edges
            p = shapely.box(*np.round(np.r_[c - r, c + r] * 2) / 2)
        if k % 11 == 0:  # edges through pixel centres (GDAL's tie rules)
            p = shapely.box(*(np.round(np.r_[c - r, c + r] * 2) / 2 + 0.25))
        out.append(p)
    return out


def test_polygon_pixels_equal_gdal_pixel_centre_rule() -> None:
    from pipeline.heights.zonal import polygon_pixels

    t = Affine(0.5, 0, 100.0, 0, -0.5, 300.0)
    polys = _random_polygons(np.random.default_rng(0), 120)
    for p in polys:
        labels = rasterize_labels([p], t, (400, 400))
        zone, flat = polygon_pixels([p], t, (400, 400))
        mine = np.zeros(400 * 400, bool)
        mine[flat] = True
        assert np.array_equal(mine, labels.ravel() > 0), p.wkt[:60]
        assert np.all(zone == 0) and np.unique(flat).size == flat.size


def test_polygon_zonal_stats_each_polygon_gets_its_pixels() -> None:
    from pipeline.heights.zonal import polygon_zonal_stats

    t = Affine(0.5, 0, 100.0, 0, -0.5, 300.0)
    rng = np.random.default_rng(1)
    polys = _random_polygons(rng, 40) + [None, shapely.box(0, 0, 1, 1)]  # missing, outside
    values = rng.normal(30, 5, (400, 400)).astype(np.float32)
    values[rng.random(values.shape) < 0.05] = -9999.0
    values[rng.random(values.shape) < 0.02] = np.nan
    z = polygon_zonal_stats(polys, values, t, percentiles=(50.0, 90.0), nodata=-9999.0)
    clean = np.where(values == -9999.0, np.float32(np.nan), values)
    for k, p in enumerate(polys):  # overlapping polygons: each measured on its own
        ref = zonal_stats(rasterize_labels([p], t, values.shape), clean, 1, percentiles=(50, 90))
        assert z.count[k] == ref.count[0] and z.total[k] == ref.total[0]
        for q in (50.0, 90.0):
            assert np.array_equal(z.percentiles[q][k], ref.percentiles[q][0], equal_nan=True)
        assert np.array_equal(z.maximum[k], ref.maximum[0], equal_nan=True)
        assert z.mean[k] == pytest.approx(ref.mean[0], rel=1e-9, nan_ok=True)
    assert z.count[-1] == 0 and z.count[-2] == 0


@pytest.mark.parametrize("dtype", [np.float64, np.int16])
def test_polygon_zonal_stats_other_dtypes_and_all_nodata(dtype: type) -> None:
    """Non-float32 rasters take the copying path; nodata compared in the raster's dtype."""
    from pipeline.heights.zonal import polygon_zonal_stats

    t = Affine(0.5, 0, 100.0, 0, -0.5, 300.0)
    rng = np.random.default_rng(5)
    polys = _random_polygons(rng, 30) + [shapely.box(100.0, 299.0, 101.0, 300.0)]
    values = rng.integers(-300, 300, (400, 400)).astype(dtype)
    values[rng.random(values.shape) < 0.05] = -9
    values[0:2, 0:2] = -9  # the last box: every pixel nodata -> count 0, NaN statistics
    z = polygon_zonal_stats(polys, values, t, percentiles=(0.0, 37.5, 70.0), nodata=-9)
    for k, p in enumerate(polys):
        v = values[rasterize_labels([p], t, values.shape) == 1]
        assert z.total[k] == v.size
        v = v[v != -9].astype(np.float32)
        assert z.count[k] == v.size
        if v.size == 0:
            assert np.isnan(z.percentiles[70.0][k]) and np.isnan(z.maximum[k])
            continue
        for q in (0.0, 37.5, 70.0):
            assert z.percentiles[q][k] == float(np.percentile(v, q))
        assert z.maximum[k] == v.max() and z.minimum[k] == v.min()
        assert z.mean[k] == pytest.approx(v.astype(np.float64).mean(), rel=1e-12)
    assert z.count[-1] == 0 and z.total[-1] == 4
