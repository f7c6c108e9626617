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
