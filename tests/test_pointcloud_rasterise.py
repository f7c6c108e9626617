"""Rasterising windows: DSM, DTM (classes and ground filter), ortho, classes, seamless tiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from rasterio.windows import Window

from pipeline.errors import InputDataError
from pipeline.grid import WorkingGrid, make_tiles
from pipeline.pointcloud import (
    PointCloudParams,
    bin_points,
    rasterise_window,
    scan_point_clouds,
    validate_survey,
)
from pipeline.pointcloud.synthetic import ground_z, synthetic_points, write_las

ORIGIN = (1000.0, 2000.0)
# A building straddling the 30 m tile borders, and a small one inside one tile.
BUILDINGS = ((25.0, 25.0, 36.0, 34.0, 6.0), (5.0, 40.0, 13.0, 48.0, 9.0))


def _survey(tmp_path: Path, **kw):
    pts = synthetic_points(size_m=60.0, density_per_m2=12.0, buildings=BUILDINGS, **kw)
    path = write_las(tmp_path / "scene.laz", pts, crs="EPSG:2154")
    return scan_point_clouds([path], crs_override=None), pts


def _grid(survey) -> WorkingGrid:
    return WorkingGrid.from_bounds(survey.crs, (1000.0, 2000.0, 1060.0, 2060.0), 0.5)


def _centres(grid: WorkingGrid) -> tuple[np.ndarray, np.ndarray]:
    cols, rows = np.meshgrid(np.arange(grid.width) + 0.5, np.arange(grid.height) + 0.5)
    return grid.transform * (cols, rows)


def _roof_mask(grid: WorkingGrid, shrink_m: float = 1.0) -> np.ndarray:
    x, y = _centres(grid)
    bx0, by0, bx1, by1, _ = BUILDINGS[0]
    return (
        (x > ORIGIN[0] + bx0 + shrink_m)
        & (x < ORIGIN[0] + bx1 - shrink_m)
        & (y > ORIGIN[1] + by0 + shrink_m)
        & (y < ORIGIN[1] + by1 - shrink_m)
    )


@pytest.fixture()
def scene(tmp_path: Path):
    survey, pts = _survey(tmp_path)
    return survey, _grid(survey), pts


def _whole(grid: WorkingGrid) -> Window:
    return Window(0, 0, grid.width, grid.height)


def test_dsm_dtm_ortho_classes_on_scene(scene) -> None:
    survey, grid, pts = scene
    r = rasterise_window(survey, grid, _whole(grid), params=PointCloudParams())
    x, y = _centres(grid)
    truth = ground_z(x, y)
    roof = _roof_mask(grid)
    roof_z = ground_z(np.array([ORIGIN[0] + 25.0]), np.array([ORIGIN[1] + 25.0]))[0] + 6.0
    assert r.dsm.dtype == np.float32 and r.dsm.shape == (120, 120)
    assert np.nanmax(np.abs(r.dsm[roof] - roof_z)) < 0.1
    assert np.all(r.classes[roof & (r.point_count > 0)] == 6)
    open_ground = r.classes == 2
    assert np.nanmedian(np.abs(r.dsm[open_ground] - truth[open_ground])) < 0.03
    # DTM under the roof is interpolated from the surrounding ground and flagged as such.
    assert np.all(r.dtm_interpolated[roof])
    assert np.nanmax(np.abs(r.dtm[roof] - truth[roof])) < 0.1
    assert r.dtm_interpolated[open_ground].mean() < 0.5
    assert r.ground_source == "classes"
    assert r.ortho is not None and r.ortho.shape == (3, 120, 120) and r.ortho.dtype == np.uint8
    assert np.all(r.ortho[:, roof].T == [200, 40, 30])
    xq, yq = np.round(pts["x"], 2), np.round(pts["y"], 2)  # as stored (0.01 m scale)
    assert r.point_count.sum() == np.sum((xq < 1060.0) & (yq > 2000.0))


def test_noise_and_withheld_points_stay_out_of_dsm(tmp_path: Path) -> None:
    pts = synthetic_points(size_m=20.0, density_per_m2=10.0, buildings=())
    n = pts["x"].size
    spike = np.zeros(n, bool)
    spike[:40] = True
    pts["z"] = np.where(spike, 80.0, pts["z"])
    pts["classification"] = np.where(spike[:], 7, pts["classification"]).astype(np.uint8)
    pts["classification"][:20] = 18
    pts["withheld"] = np.zeros(n, bool)
    pts["z"][40:60] = 95.0
    pts["withheld"][40:60] = True
    survey = scan_point_clouds(
        [write_las(tmp_path / "noise.laz", pts, crs="EPSG:2154")], crs_override=None
    )
    grid = WorkingGrid.from_bounds(survey.crs, (1000.0, 2000.0, 1020.0, 2020.0), 0.5)
    for params in (PointCloudParams(), PointCloudParams(dsm_percentile=100, dsm_returns="first")):
        r = rasterise_window(survey, grid, _whole(grid), params=params)
        assert np.nanmax(r.dsm) < 11.0


def test_dsm_leaves_large_gaps_nodata_and_fills_small(tmp_path: Path) -> None:
    pts = synthetic_points(size_m=40.0, density_per_m2=12.0, buildings=())
    lx, ly = pts["x"] - ORIGIN[0], pts["y"] - ORIGIN[1]
    hole_big = (lx > 10) & (lx < 20) & (ly > 10) & (ly < 20)  # 10 m: stays nodata
    crack = (lx > 30) & (lx < 31) & (ly > 5) & (ly < 35)  # 1 m wide: filled
    keep = ~(hole_big | crack)
    pts = {k: v[keep] for k, v in pts.items()}
    survey = scan_point_clouds(
        [write_las(tmp_path / "holes.laz", pts, crs="EPSG:2154")], crs_override=None
    )
    grid = WorkingGrid.from_bounds(survey.crs, (1000.0, 2000.0, 1040.0, 2040.0), 0.5)
    r = rasterise_window(survey, grid, _whole(grid), params=PointCloudParams(max_fill_gap_m=2.0))
    x, y = _centres(grid)
    lx, ly = x - ORIGIN[0], y - ORIGIN[1]
    centre_big = (lx > 12) & (lx < 18) & (ly > 12) & (ly < 18)
    in_crack = (lx > 30) & (lx < 31) & (ly > 6) & (ly < 34)
    assert np.isnan(r.dsm[centre_big]).all()
    assert np.isfinite(r.dsm[in_crack]).all() and r.dsm_filled[in_crack].all()
    assert np.nanmax(np.abs(r.dsm[in_crack] - ground_z(x, y)[in_crack])) < 0.1


def test_ground_filter_on_unclassified_cloud(tmp_path: Path) -> None:
    survey, _ = _survey(tmp_path)
    unclassified = synthetic_points(size_m=60.0, density_per_m2=12.0, buildings=BUILDINGS)
    unclassified["classification"][:] = 1
    path = write_las(tmp_path / "uncls.laz", unclassified, crs="EPSG:2154")
    survey = scan_point_clouds([path], crs_override=None)
    grid = _grid(survey)
    params = PointCloudParams(ground_filter_max_window_m=16.0)
    r = rasterise_window(survey, grid, _whole(grid), params=params)
    assert r.ground_source == "filter"
    truth = ground_z(*_centres(grid))
    err = np.abs(r.dtm - truth)
    assert np.nanpercentile(err, 99) < 0.15
    assert np.all(r.dtm_interpolated[_roof_mask(grid)])


def test_no_ground_class_with_filter_disabled_is_an_error(tmp_path: Path) -> None:
    pts = synthetic_points(size_m=10.0, density_per_m2=10.0, buildings=())
    pts["classification"][:] = 1
    survey = scan_point_clouds(
        [write_las(tmp_path / "uncls.laz", pts, crs="EPSG:2154")], crs_override=None
    )
    params = PointCloudParams(use_ground_filter="never")
    with pytest.raises(InputDataError, match="no point has a ground class") as err:
        validate_survey(survey, params)
    assert err.value.field == "use_ground_filter"
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, 0.5)
    with pytest.raises(InputDataError):
        rasterise_window(survey, grid, _whole(grid), params=params)


def test_colourless_cloud_has_no_ortho(tmp_path: Path) -> None:
    pts = synthetic_points(size_m=10.0, density_per_m2=10.0, buildings=(), rgb=False)
    survey = scan_point_clouds(
        [write_las(tmp_path / "grey.laz", pts, crs="EPSG:2154")], crs_override=None
    )
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, 0.5)
    r = rasterise_window(survey, grid, _whole(grid), params=PointCloudParams())
    assert r.ortho is None and r.ortho_valid is None


@pytest.mark.parametrize("use_ground_filter", ["auto", "always"])
def test_tiles_merge_seamlessly(scene, tmp_path: Path, use_ground_filter: str) -> None:
    survey, grid, _ = scene
    params = PointCloudParams(use_ground_filter=use_ground_filter, ground_filter_max_window_m=12.0)
    tiles = make_tiles(grid, tile_size_m=30.0, overlap_m=params.required_overlap_m())
    assert len(tiles) == 4
    bins = bin_points(survey, grid, [t.padded for t in tiles], tmp_path / "bins")
    assert sum(bins.counts) > survey.point_count  # overlaps hold copies
    assert not list((tmp_path / "bins").glob(".*"))  # no temporaries left
    whole = rasterise_window(survey, grid, _whole(grid), params=params)
    mosaic = {k: np.full((grid.height, grid.width), np.nan, np.float32) for k in ("dsm", "dtm")}
    classes = np.zeros((grid.height, grid.width), np.uint8)
    interp = np.zeros((grid.height, grid.width), bool)
    for tile in tiles:
        r = rasterise_window(survey, grid, tile.padded, params=params, bins=bins)
        c, p = tile.core, tile.core_in_padded
        dst = (slice(c.row_off, c.row_off + c.height), slice(c.col_off, c.col_off + c.width))
        src = (slice(p.row_off, p.row_off + p.height), slice(p.col_off, p.col_off + p.width))
        mosaic["dsm"][dst], mosaic["dtm"][dst] = r.dsm[src], r.dtm[src]
        classes[dst], interp[dst] = r.classes[src], r.dtm_interpolated[src]
    np.testing.assert_array_equal(mosaic["dsm"], whole.dsm)
    np.testing.assert_allclose(mosaic["dtm"], whole.dtm, atol=1e-4, equal_nan=True)
    np.testing.assert_array_equal(classes, whole.classes)
    np.testing.assert_array_equal(interp, whole.dtm_interpolated)


def test_points_reprojected_when_grid_crs_differs(scene) -> None:
    survey, _, _ = scene
    from pyproj import CRS, Transformer

    utm = CRS.from_epsg(32631).to_wkt()
    tf = Transformer.from_crs(survey.crs, utm, always_xy=True)
    xs, ys = tf.transform([1000.0, 1060.0, 1000.0, 1060.0], [2000.0, 2000.0, 2060.0, 2060.0])
    grid = WorkingGrid.from_bounds(utm, (min(xs), min(ys), max(xs), max(ys)), 1.0)
    r = rasterise_window(
        survey,
        grid,
        _whole(grid),
        params=PointCloudParams(resolution_m=1.0, dsm_sample_radius_m=0.5),
    )
    highest_roof = ground_z(np.array([1005.0]), np.array([2040.0]))[0] + 9.0
    assert np.nanmax(r.dsm) == pytest.approx(highest_roof, abs=0.1)
    assert (r.classes == 6).sum() > 60


def test_params_forbid_unknown_keys_and_check_radius() -> None:
    with pytest.raises(ValidationError):
        PointCloudParams(resolution=0.5)
    with pytest.raises(ValidationError, match="half of"):
        PointCloudParams(resolution_m=0.5, dsm_sample_radius_m=0.3)
    assert PointCloudParams().resolution_m == 0.5
    assert PointCloudParams().required_overlap_m() >= PointCloudParams().ground_filter_max_window_m
