"""Heights on real data (Alexandria DSM/DTM at 2 m against the records' HEIGHT)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.slow
@pytest.mark.realdata
def test_alexandria_heights_correlate_with_records(shared_data) -> None:
    gpd = pytest.importorskip("geopandas")
    import rasterio

    from pipeline.heights import measure_from_rasters

    d = shared_data / "alexandria"
    b = gpd.read_file(d / "buildings.geojson")
    with rasterio.open(d / "dsm.tif") as src:
        b = b.to_crs(src.crs)
    b["id"] = [str(i) for i in range(len(b))]
    table = measure_from_rasters(b, d / "dsm.tif", d / "dtm.tif")
    assert table["id"].tolist() == b["id"].tolist()
    ref = b["HEIGHT"].to_numpy(dtype=float)
    ok = np.isfinite(ref) & table["height"].notna().to_numpy()
    assert ok.sum() >= 80
    est = table["height"].to_numpy(dtype=float)[ok]
    assert np.corrcoef(est, ref[ok])[0, 1] >= 0.95  # issue target (measured 0.977)
    # Issue target 0.6 m, measured 0.449 m (bias +0.34 m; the records' definition is unknown).
    # It was 0.635 m with the old one-pixel (2 m) roof erosion, a bias the sample confirms.
    assert np.median(np.abs(est - ref[ok])) <= 0.6


@pytest.mark.slow
@pytest.mark.realdata
def test_delft_roof_p90_from_points_matches_3dfier(shared_data) -> None:
    """roof_z_p90 vs 3dfier's measuredHeight (p90 of class-6 points) on the BGT footprints."""
    gpd = pytest.importorskip("geopandas")
    import json

    from rasterio.windows import Window

    from pipeline.grid import WorkingGrid
    from pipeline.heights import HeightsParams, measure_buildings
    from pipeline.heights.points import roof_point_stats
    from pipeline.pointcloud import PointCloudParams, rasterise_window, scan_point_clouds
    from pipeline.pointcloud.query import iter_points_in_bbox

    d = shared_data / "delft"
    survey = scan_point_clouds(sorted(d.glob("*.laz")), crs_override="EPSG:7415")
    fp = gpd.read_file(d / "bgt_pand.sqlite").set_crs(28992, allow_override=True)
    fp["id"] = fp["gml_id"].astype(str)
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, 0.5)
    r = rasterise_window(survey, grid, Window(0, 0, grid.width, grid.height),
                         params=PointCloudParams())  # fmt: skip
    city = json.loads((d / "reference_lod1.city.json").read_text())
    ref = {k: o["attributes"].get("measuredHeight") for k, o in city["CityObjects"].items()}
    truth = fp["id"].map(ref).to_numpy(float)
    box = tuple(fp.total_bounds + np.array([-5.0, -5.0, 5.0, 5.0]))

    def median_abs(radius: float | None) -> float:
        params = HeightsParams(roof_point_vertex_radius_m=radius or 0.0)
        pts = None
        if radius is not None:
            chunks = iter_points_in_bbox(survey, box)
            pts = roof_point_stats(
                fp.geometry.values, chunks, vertex_radius_m=radius, percentiles=(50, 70, 90)
            )
        t = measure_buildings(fp, r.dsm, r.dtm, grid.transform, params=params, nodata=None,
                              roof_points=pts)  # fmt: skip
        est = t["roof_z_p90"].to_numpy(float)
        ok = np.isfinite(est) & np.isfinite(truth)
        assert ok.sum() >= 155
        return float(np.median(np.abs(est[ok] - truth[ok])))

    dsm_cells = median_abs(None)  # measured 0.364 m (0.478 m with the old 1-px erosion)
    inside = median_abs(0.0)  # measured 0.317 m: our default (points inside the footprint)
    like_3dfier = median_abs(3.0)  # measured 0.134 m: 3dfier's rule (+ 3 m around vertices)
    assert inside < dsm_cells
    assert inside <= 0.35  # the 0.2 m target is NOT met with points inside the footprint
    assert like_3dfier <= 0.2  # issue target, under 3dfier's documented point selection


@pytest.mark.slow
@pytest.mark.realdata
def test_delft_point_selection_reproduces_3dfier_ground(shared_data) -> None:
    """Our point selection is 3dfier's: its ground (p10 of class 2) comes out to the centimetre.

    The reference's ``min-height-surface`` is the 10th percentile of the class-2 points inside
    the footprint or within 3 m of a vertex. Reproducing it exactly with
    :func:`roof_point_stats` shows the same points, CRS and vertex rule; so the +0.13 m that
    remains between our class-6 p90 and its ``measuredHeight`` is not a selection difference.
    """
    gpd = pytest.importorskip("geopandas")
    import json

    from pipeline.heights.points import roof_point_stats
    from pipeline.pointcloud import scan_point_clouds
    from pipeline.pointcloud.query import iter_points_in_bbox

    d = shared_data / "delft"
    survey = scan_point_clouds(sorted(d.glob("*.laz")), crs_override="EPSG:7415")
    fp = gpd.read_file(d / "bgt_pand.sqlite").set_crs(28992, allow_override=True)
    city = json.loads((d / "reference_lod1.city.json").read_text())
    ground_ref = {
        k: o["attributes"].get("min-height-surface") for k, o in city["CityObjects"].items()
    }
    ref = fp["gml_id"].astype(str).map(ground_ref)
    box = tuple(fp.total_bounds + np.array([-5.0, -5.0, 5.0, 5.0]))
    ground = roof_point_stats(
        fp.geometry.values,
        iter_points_in_bbox(survey, box),
        classes=(2,),
        vertex_radius_m=3.0,
        percentiles=(10.0,),
    ).percentiles[10.0]
    diff = np.abs(np.asarray(ground, float) - ref.to_numpy(float))
    assert np.isfinite(diff).sum() == len(fp)
    # measured: 99 % within 1 cm, median 0.005 m (numpy's interpolated percentile against
    # 3dfier's element at floor(0.1 n) of centimetre-truncated heights)
    assert np.mean(diff < 0.011) >= 0.95
    assert np.median(diff) <= 0.01
