from __future__ import annotations

import numpy as np

from pipeline.io.overviews import downsample2, level_sizes


def test_level_sizes_halve_until_one_block() -> None:
    assert level_sizes(8000, 6001, min_px=512) == [
        (4000, 3001),
        (2000, 1501),
        (1000, 751),
        (500, 376),
    ]
    assert level_sizes(400, 300, min_px=512) == []


def test_average_ignores_nodata_and_keeps_all_nodata_cells() -> None:
    nd = -9999.0
    a = np.array([[[1, 3, nd, nd], [5, nd, nd, nd], [2, 2, 2, 2]]], dtype="float32")
    out = downsample2(a, nodata=nd, alpha=False, resample="average")
    assert out.shape == (1, 2, 2)
    np.testing.assert_allclose(out[0], [[3.0, nd], [2.0, 2.0]])


def test_rgba_average_weights_by_alpha_and_nearest_keeps_classes() -> None:
    rgba = np.zeros((4, 2, 2), dtype="uint8")
    rgba[:3, 0, 0], rgba[3, 0, 0] = 200, 255
    rgba[:3, 1, 1], rgba[3, 1, 1] = 100, 255
    rgba[:3, 0, 1] = 7  # colour under alpha 0 must not count
    out = downsample2(rgba, nodata=None, alpha=True, resample="average")
    assert out[:, 0, 0].tolist() == [150, 150, 150, 255]
    classes = np.array([[[0, 6], [6, 2]]], dtype="uint8")
    assert downsample2(classes, nodata=None, alpha=False, resample="nearest")[0, 0, 0] == 0
    flags = np.array([[[255, 1], [0, 0]]], dtype="uint8")
    assert downsample2(flags, nodata=255, alpha=False, resample="nearest")[0, 0, 0] == 1
