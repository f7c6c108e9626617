"""Multi-return share: ~0 on roofs, high in crowns, NaN without points, noise/withheld out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rasterio.windows import Window

from pipeline.grid import WorkingGrid
from pipeline.pointcloud import (
    SPILL_DTYPE,
    PointCloudParams,
    bin_points,
    rasterise_window,
    scan_point_clouds,
)
from pipeline.pointcloud.binning import FLAG_WITHHELD
from pipeline.pointcloud.returns import multi_return_counts, multi_return_share
from pipeline.pointcloud.synthetic import write_las

SHAPE = (6, 8)


def _pulses(
    cells: list[tuple[int, int]], returns_per_pulse: int, pulses_per_cell: int, cls: int
) -> np.ndarray:
    """Records of ``pulses_per_cell`` pulses per cell, each split into ``returns_per_pulse``."""
    n = len(cells) * pulses_per_cell * returns_per_pulse
    rec = np.zeros(n, dtype=SPILL_DTYPE)
    rc = np.repeat(np.array(cells, dtype=np.int32), pulses_per_cell * returns_per_pulse, axis=0)
    rec["row"], rec["col"] = rc[:, 0], rc[:, 1]
    rec["return_number"] = np.tile(np.arange(1, returns_per_pulse + 1), n // returns_per_pulse)
    rec["number_of_returns"] = returns_per_pulse
    rec["classification"] = cls
    return rec


# Roof: cols 0-2 of rows 0-3, single returns. Crown: cols 4-6 of rows 0-3, 3-return pulses.
ROOF = [(r, c) for r in range(4) for c in range(3)]
CROWN = [(r, c) for r in range(4) for c in range(4, 7)]


@pytest.fixture()
def scene() -> np.ndarray:
    return np.concatenate([_pulses(ROOF, 1, 5, 6), _pulses(CROWN, 3, 4, 5)])


def _mask(cells: list[tuple[int, int]]) -> np.ndarray:
    m = np.zeros(SHAPE, dtype=bool)
    m[tuple(np.array(cells).T)] = True
    return m


@pytest.mark.parametrize("returns", ["first", "all"])
def test_roof_zero_crown_one_nan_elsewhere(scene: np.ndarray, returns: str) -> None:
    share = multi_return_share(scene, SHAPE, returns=returns)
    assert share.dtype == np.float32 and share.shape == SHAPE
    roof, crown = _mask(ROOF), _mask(CROWN)
    np.testing.assert_array_equal(share[roof], 0.0)
    np.testing.assert_array_equal(share[crown], 1.0)
    assert np.isnan(share[~roof & ~crown]).all()


def test_first_counts_pulses_all_counts_returns() -> None:
    # One cell: 2 single-return pulses and 2 pulses split in 3 -> 2/4 pulses, 6/8 returns.
    rec = np.concatenate([_pulses([(1, 1)], 1, 2, 1), _pulses([(1, 1)], 3, 2, 5)])
    assert multi_return_share(rec, SHAPE, returns="first")[1, 1] == pytest.approx(0.5)
    assert multi_return_share(rec, SHAPE, returns="all")[1, 1] == pytest.approx(0.75)
    multi, total = multi_return_counts(rec, SHAPE, returns="first")
    assert (multi[1, 1], total[1, 1]) == (2, 4)
    assert multi.sum() == 2 and total.sum() == 4


def test_withheld_and_noise_are_not_counted(scene: np.ndarray) -> None:
    # Split pulses on the roof that are noise (7, 18) or withheld must leave the roof at 0.
    noise = np.concatenate([_pulses(ROOF, 2, 1, 7), _pulses(ROOF, 2, 1, 18)])
    withheld = _pulses(ROOF, 2, 1, 6)
    withheld["flags"] = FLAG_WITHHELD
    # A cell holding only noise/withheld points has no counted point: NaN.
    lone = _pulses([(5, 7)], 2, 3, 7)
    rec = np.concatenate([scene, noise, withheld, lone])
    share = multi_return_share(rec, SHAPE)
    np.testing.assert_array_equal(share[_mask(ROOF)], 0.0)
    assert np.isnan(share[5, 7])
    # Without the exclusion the noise would count (the filter is what keeps the roof at 0).
    assert np.nanmax(multi_return_share(rec, SHAPE, exclude_classes=())[_mask(ROOF)]) > 0


def test_return_number_zero_counts_as_first_and_outside_ignored() -> None:
    rec = _pulses([(0, 0), (2, 2)], 1, 2, 2)
    rec["return_number"] = 0  # malformed but common: treated as a first/only return
    out = _pulses([(0, 0)], 3, 2, 5)
    out["col"] = [-1, -1, -1, 8, 8, 8]  # left of and right of the window
    share = multi_return_share(np.concatenate([rec, out]), SHAPE)
    assert share[0, 0] == 0.0 and share[2, 2] == 0.0
    assert np.isfinite(share).sum() == 2


def test_empty_and_bad_mode() -> None:
    share = multi_return_share(np.empty(0, dtype=SPILL_DTYPE), SHAPE)
    assert np.isnan(share).all()
    with pytest.raises(ValueError, match="returns"):
        multi_return_share(np.empty(0, dtype=SPILL_DTYPE), SHAPE, returns="last")  # type: ignore[arg-type]


def _las_scene(tmp_path: Path) -> Path:
    """Ground, a single-return flat roof and a crown of 3-return pulses (EPSG:2154)."""
    rng = np.random.default_rng(0)

    def block(x0: float, y0: float, size: float, n: int, z: float, cls: int) -> dict:
        return {
            "x": rng.uniform(x0, x0 + size, n),
            "y": rng.uniform(y0, y0 + size, n),
            "z": np.full(n, z),
            "classification": np.full(n, cls, np.uint8),
            "return_number": np.ones(n, np.uint8),
            "number_of_returns": np.ones(n, np.uint8),
        }

    ground = block(1000.0, 2000.0, 30.0, 30 * 30 * 10, 10.0, 2)
    roof = block(1003.0, 2003.0, 10.0, 10 * 10 * 10, 16.0, 6)
    first = block(1017.0, 2017.0, 8.0, 8 * 8 * 10, 20.0, 5)
    first["number_of_returns"][:] = 3
    mid = {k: v.copy() for k, v in first.items()}
    mid["z"] = mid["z"] - 4.0
    mid["return_number"][:] = 2
    last = {k: v.copy() for k, v in first.items()}
    last["z"][:] = 10.0
    last["return_number"][:] = 3
    last["classification"][:] = 2
    # No ground return under the roof or the crown's split pulses (the pulses end there).
    gx, gy = ground["x"], ground["y"]
    open_ground = ~((gx >= 1003) & (gx < 1013) & (gy >= 2003) & (gy < 2013))
    open_ground &= ~((gx >= 1017) & (gx < 1025) & (gy >= 2017) & (gy < 2025))
    ground = {k: v[open_ground] for k, v in ground.items()}
    parts = [ground, roof, first, mid, last]
    pts = {k: np.concatenate([p[k] for p in parts]) for k in ground}
    return write_las(tmp_path / "crown.laz", pts, crs="EPSG:2154")


def test_rasterise_window_fills_layer_and_tiles_mosaic(tmp_path: Path) -> None:
    survey = scan_point_clouds([_las_scene(tmp_path)], crs_override=None)
    grid = WorkingGrid.from_bounds(survey.crs, (1000.0, 2000.0, 1030.0, 2030.0), 0.5)
    params = PointCloudParams()
    whole = rasterise_window(survey, grid, Window(0, 0, grid.width, grid.height), params=params)
    share = whole.multi_return_share
    assert share is not None and share.shape == (60, 60) and share.dtype == np.float32
    # Row = (2030 m - y) / 0.5 m, col = (x - 1000 m) / 0.5 m; slices keep off the edges.
    roof = share[36:52, 8:24]  # roof x 1003..1013 m, y 2003..2013 m
    crown = share[11:25, 35:49]  # crown x 1017..1025 m, y 2017..2025 m
    assert np.isfinite(roof).mean() > 0.8 and np.isfinite(crown).mean() > 0.8
    assert np.nanmax(roof) == 0.0
    assert np.nanmin(crown) == 1.0
    # Tiles rasterised from spill files give the same per-cell layer (no halo needed).
    halves = [Window(0, 0, 30, 60), Window(30, 0, 30, 60)]
    bins = bin_points(survey, grid, halves, tmp_path / "bins")
    parts = [rasterise_window(survey, grid, w, params=params, bins=bins) for w in halves]
    mosaic = np.hstack([p.multi_return_share for p in parts])
    np.testing.assert_array_equal(mosaic, share)


@pytest.mark.realdata
@pytest.mark.slow
def test_montpellier_roofs_low_vegetation_high(shared_data: Path) -> None:
    """IGN LiDAR HD: tall class-6 cells read ~0, tall vegetation (3/4/5) clearly higher."""
    from pipeline.pointcloud import rasterise_records
    from pipeline.pointcloud.binning import window_points

    files = sorted((shared_data / "montpellier").glob("*_LA93_IGN69.laz"))
    if not files:
        pytest.skip("no Montpellier LAZ in shared data")
    survey = scan_point_clouds(files, crs_override=None)
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, 0.5, origin_m=(0.25, 0.25))
    records = window_points(survey, grid, Window(0, 0, grid.width, grid.height))
    shape = (grid.height, grid.width)
    r = rasterise_records(records, shape, 0.5, survey=survey, params=PointCloudParams())
    tall = np.nan_to_num(r.dsm - r.dtm, nan=-1.0) >= 2.0
    from pipeline.segmentation.fusion import multi_return_gate
    from pipeline.segmentation.params import SegmentParams

    gate = multi_return_gate(r.multi_return_share, SegmentParams(), 0.5)  # the stage's gate
    roofs = gate[tall & (r.classes == 6)]
    veg = gate[tall & np.isin(r.classes, (3, 4, 5))]
    assert roofs.size > 10_000 and veg.size > 5_000
    # The 0.3 gate keeps >= 95 % of tall roof cells and removes >= 40 % of tall vegetation.
    assert np.mean(roofs >= 0.5) >= 0.95 and np.mean(veg < 0.5) >= 0.40
