"""Plane-fit residual: 0 on a plane, the noise on a noisy plane, lstsq's value, NaN when too few
points, roofs low and dense crowns high, and tile cores exact with a one-cell halo."""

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
from pipeline.pointcloud.planarity import (
    cell_moments,
    plane_residual,
    window_plane_fit,
)
from pipeline.pointcloud.synthetic import synthetic_points, write_las

SHAPE = (12, 14)
RES = 0.5


def _records(n_per_cell: int, shape: tuple[int, int] = SHAPE, seed: int = 0) -> np.ndarray:
    """``n_per_cell`` first returns at random positions in every cell (z = 0, class 6)."""
    rng = np.random.default_rng(seed)
    rows, cols = np.divmod(np.repeat(np.arange(shape[0] * shape[1]), n_per_cell), shape[1])
    rec = np.zeros(rows.size, dtype=SPILL_DTYPE)
    rec["row"], rec["col"] = rows, cols
    rec["fx"], rec["fy"] = rng.random(rows.size), rng.random(rows.size)
    rec["return_number"] = rec["number_of_returns"] = 1
    rec["classification"] = 6
    return rec


def _xy(rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Metres from the window's corner (x east, y south)."""
    x = (rec["col"] + rec["fx"].astype(np.float64)) * RES
    y = (rec["row"] + rec["fy"].astype(np.float64)) * RES
    return x, y


@pytest.mark.parametrize(("z0", "tol"), [(112.0, 2e-5), (4000.0, 3e-4)])
def test_exact_tilted_plane_is_zero(z0: float, tol: float) -> None:
    rec = _records(8)
    x, y = _xy(rec)
    rec["z"] = z0 + 0.6 * x - 0.35 * y  # a 35-degree roof pitch
    r = plane_residual(rec, SHAPE, RES)
    assert r.dtype == np.float32 and r.shape == SHAPE
    assert np.isfinite(r).all()
    # Only the float32 heights of the records are off the plane: steps of 8e-6 m at 112 m,
    # 2.4e-4 m at 4000 m (uncentred float64 heights lose far less).
    assert float(r.max()) < tol


def test_noise_std_is_the_rms() -> None:
    sigma = 0.05
    rec = _records(20, seed=1)
    x, y = _xy(rec)
    rec["z"] = 40.0 + 0.2 * x + 0.1 * y + np.random.default_rng(2).normal(0, sigma, rec.size)
    fit = window_plane_fit(cell_moments(rec, SHAPE, RES), 3)
    inner = (slice(1, -1), slice(1, -1))  # full 3 x 3 windows: 180 points each
    n = fit.n[inner]
    assert (n == 180).all()
    # E[RMS^2] of a 3-parameter least-squares fit = sigma^2 (n - 3) / n
    ms = float(np.mean(fit.residual[inner].astype(np.float64) ** 2))
    assert ms == pytest.approx(sigma**2 * (177 / 180), rel=0.03)
    assert float(np.nanmedian(fit.slope)) == pytest.approx(np.hypot(0.2, 0.1), abs=0.01)


@pytest.mark.parametrize("z0", [50.0, 4000.0])
def test_matches_lstsq_on_random_points_and_counts_first_returns_only(z0: float) -> None:
    rng = np.random.default_rng(3)
    n = 1500
    rec = np.zeros(n, dtype=SPILL_DTYPE)
    rec["row"], rec["col"] = rng.integers(0, SHAPE[0], n), rng.integers(0, SHAPE[1], n)
    rec["fx"], rec["fy"] = rng.random(n), rng.random(n)
    rec["z"] = z0 + rng.normal(0, 0.4, n) + 0.1 * rec["col"]
    rec["return_number"] = rng.choice([0, 1, 1, 1, 2, 3], n)  # 0 counts as first
    rec["number_of_returns"] = 3
    rec["classification"] = rng.choice([2, 5, 6, 7, 18], n)
    rec["flags"] = np.where(rng.random(n) < 0.1, FLAG_WITHHELD, 0)
    r = plane_residual(rec, SHAPE, RES)
    counted = (rec["return_number"] <= 1) & ~np.isin(rec["classification"], (7, 18))
    counted &= rec["flags"] == 0
    x, y = _xy(rec)
    z = rec["z"].astype(np.float64)
    for i, j in [(0, 0), (5, 6), (11, 13), (3, 12)]:
        m = counted & (np.abs(rec["row"] - i) <= 1) & (np.abs(rec["col"] - j) <= 1)
        a = np.c_[x[m], y[m], np.ones(m.sum())]
        coef, *_ = np.linalg.lstsq(a, z[m], rcond=None)
        truth = np.sqrt(np.mean((z[m] - a @ coef) ** 2))
        assert m.sum() >= 6
        assert r[i, j] == pytest.approx(truth, rel=1e-5), (i, j)


def test_nan_below_six_points_or_collinear() -> None:
    rec = np.zeros(11, dtype=SPILL_DTYPE)
    rec["return_number"] = 1
    rec["z"] = np.arange(11, dtype=np.float32) * 0.1
    rng = np.random.default_rng(4)
    rec["fx"], rec["fy"] = rng.random(11), rng.random(11)
    # 5 points around (2, 2): too few anywhere; 6 in cells (8, 9) and (9, 9): a value where a
    # 3 x 3 window holds both cells (rows 8..9, cols 8..10).
    rec["row"][:5], rec["col"][:5] = [2, 2, 3, 1, 2], [2, 3, 2, 2, 1]
    rec["row"][5:], rec["col"][5:] = [8, 8, 8, 9, 9, 9], [9, 9, 9, 9, 9, 9]
    r = plane_residual(rec, SHAPE, RES)
    assert np.isnan(r[:6]).all()
    assert np.isfinite(r[8:10, 8:11]).all() and np.isfinite(r).sum() == 6
    # Collinear points (all on one line x = const): no plane, NaN.
    line = _records(4)
    line["fx"] = 0.5
    line = line[line["col"] == 3]
    assert np.isnan(plane_residual(line, SHAPE, RES)).all()
    # Nothing: NaN; a bad window size is an error.
    assert np.isnan(plane_residual(np.empty(0, dtype=SPILL_DTYPE), SHAPE, RES)).all()
    with pytest.raises(ValueError, match="odd"):
        window_plane_fit(cell_moments(line, SHAPE, RES), 4)


def _scene(tmp_path: Path) -> tuple[Path, WorkingGrid]:
    """60 m: one box roof (6 m), a dense crown (rough top 0.3 m, single returns) and a small
    leaf-off tree in a corner (split pulses: a lidar cloud, which gets the layer)."""
    pts = synthetic_points(
        buildings=((8.0, 8.0, 24.0, 22.0, 6.0),),
        dense_crowns=((34.0, 30.0, 50.0, 46.0, 9.0),),
        canopies=((52.0, 52.0, 57.0, 57.0, 5.0),),
        rgb=False,
    )
    path = write_las(tmp_path / "scene.laz", pts, crs="EPSG:2154")
    survey = scan_point_clouds([path], crs_override=None)
    grid = WorkingGrid.from_bounds(survey.crs, (1000.0, 2000.0, 1060.0, 2060.0), RES)
    return path, grid


def test_roof_low_dense_crown_high(tmp_path: Path) -> None:
    path, grid = _scene(tmp_path)
    survey = scan_point_clouds([path], crs_override=None)
    r = rasterise_window(survey, grid, Window(0, 0, 120, 120), params=PointCloudParams())
    res = r.plane_residual
    assert res is not None and res.shape == (120, 120) and res.dtype == np.float32
    # Row = (2060 m - y) / 0.5 m, col = (x - 1000 m) / 0.5 m; a 1 m margin inside each.
    roof = res[78:100, 18:46]  # x 1009..1023, y 2011..2021
    crown = res[30:56, 70:98]  # x 1035..1049, y 2032..2045
    assert np.isfinite(roof).all() and np.isfinite(crown).all()
    assert float(np.median(roof)) < 0.01 and float(roof.max()) < 0.02  # 1 cm LAS quantum
    assert float(np.median(crown)) == pytest.approx(0.3, rel=0.1)
    assert float(crown.min()) > 0.15
    # The split-pulse share cannot see this crown: every pulse returned once.
    assert r.multi_return_share is not None
    assert np.nanmax(r.multi_return_share[30:56, 70:98]) == 0.0


@pytest.mark.parametrize("halo", [1, 4])
def test_tile_cores_exact_with_a_one_cell_halo(tmp_path: Path, halo: int) -> None:
    path, grid = _scene(tmp_path)
    survey = scan_point_clouds([path], crs_override=None)
    params = PointCloudParams()
    whole = rasterise_window(survey, grid, Window(0, 0, 120, 120), params=params)
    # 4 x 4 tiles of 30 cells; padded by `halo` cells and clipped to the grid like make_tiles.
    cores = [(c, r) for r in range(0, 120, 30) for c in range(0, 120, 30)]
    padded = []
    for c, r in cores:
        c0, r0 = max(0, c - halo), max(0, r - halo)
        c1, r1 = min(120, c + 30 + halo), min(120, r + 30 + halo)
        padded.append(Window(c0, r0, c1 - c0, r1 - r0))
    bins = bin_points(survey, grid, padded, tmp_path / f"bins{halo}")
    mosaic = np.full((120, 120), -1.0, dtype=np.float32)
    for (c, r), w in zip(cores, padded, strict=True):
        part = rasterise_window(survey, grid, w, params=params, bins=bins).plane_residual
        assert part is not None
        dc, dr = c - int(w.col_off), r - int(w.row_off)
        mosaic[r : r + 30, c : c + 30] = part[dr : dr + 30, dc : dc + 30]
    assert np.array_equal(mosaic, whole.plane_residual, equal_nan=True)
    assert params.required_overlap_m() >= halo * RES  # the ingest's overlap covers it


def test_without_a_halo_tile_edges_differ(tmp_path: Path) -> None:
    """The control: unpadded tiles lose the neighbours across the seam."""
    path, grid = _scene(tmp_path)
    survey = scan_point_clouds([path], crs_override=None)
    params = PointCloudParams()
    whole = rasterise_window(survey, grid, Window(0, 0, 120, 120), params=params)
    halves = [Window(0, 0, 60, 120), Window(60, 0, 60, 120)]
    bins = bin_points(survey, grid, halves, tmp_path / "bins")
    parts = [rasterise_window(survey, grid, w, params=params, bins=bins) for w in halves]
    mosaic = np.hstack([p.plane_residual for p in parts])
    same = np.isclose(mosaic, whole.plane_residual, rtol=0, atol=1e-6, equal_nan=True)
    assert not same[:, 59:61].all()  # the seam columns see only one side
    assert same[:, :59].all() and same[:, 61:].all()
