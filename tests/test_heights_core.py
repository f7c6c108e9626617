"""measure_buildings on synthetic scenes with known roofs, and on bad input."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
import shapely

from pipeline.errors import UserInputError
from pipeline.heights import (
    COLUMNS,
    BuildingHeights,
    HeightsParams,
    UnmeasurableBuildingsError,
    check_unmeasurable,
    measure_buildings,
    summarise,
)
from pipeline.heights.synthetic import SyntheticBuilding, render, roof_height, terrain

BUILDINGS = [
    SyntheticBuilding("flat", shapely.box(5, -25, 25, -10), "flat", 9.0, 9.0),
    SyntheticBuilding("gable", shapely.box(35, -25, 60, -13), "gable", 6.0, 10.0),
    SyntheticBuilding("hip", shapely.box(5, -55, 25, -40), "hip", 7.0, 11.0),
    SyntheticBuilding("shed", shapely.box(35, -55, 55, -40), "shed", 5.0, 7.0),
    SyntheticBuilding("multi", shapely.box(5, -85, 35, -65), "multi-level", 6.0, 12.0),
]


def _true_p70(b: SyntheticBuilding, gsd: float) -> float:
    x0, y0, x1, y1 = b.footprint.bounds
    xs = np.arange(x0 + gsd / 2, x1, gsd)
    ys = np.arange(y0 + gsd / 2, y1, gsd)
    xx, yy = np.meshgrid(xs, ys)
    return float(np.percentile(roof_height(b, xx, yy), 70))


@pytest.fixture(scope="module")
def scene():
    dsm, dtm, t = render(BUILDINGS, width=650, height=900, gsd_m=0.1, noise_m=0.03, seed=1)
    gdf = gpd.GeoDataFrame(
        {"id": [b.id for b in BUILDINGS]}, geometry=[b.footprint for b in BUILDINGS]
    )
    return gdf, dsm, dtm, t


@pytest.mark.parametrize("backend", ["numpy", "open3d"])
def test_heights_roof_types_and_ground_on_slope(scene, backend) -> None:
    if backend == "open3d":
        pytest.importorskip("open3d")
    gdf, dsm, dtm, t = scene
    table = measure_buildings(gdf, dsm, dtm, t, params=HeightsParams(plane_backend=backend))
    assert list(table.columns) == list(COLUMNS)
    assert table["id"].tolist() == gdf["id"].tolist()
    for b, row in zip(BUILDINGS, table.itertuples(), strict=True):
        c = b.footprint.centroid
        g = float(terrain(np.array(c.x), np.array(c.y)))
        assert row.ground_z == pytest.approx(g, abs=0.05)
        assert row.ground_z_min < g < row.ground_z_max  # the terrain slopes under it
        assert row.height == pytest.approx(_true_p70(b, 0.1), abs=0.15), b.id
        assert row.roof_type == b.roof_type, b.id
        assert row.eave_height == pytest.approx(b.eave_height, abs=0.3), b.id
        assert row.ridge_height == pytest.approx(b.ridge_height, abs=0.3), b.id
        assert row.valid_fraction == 1.0 and row.flags == []
        assert 0.0 < row.height_uncertainty_m < 1.0
    gable = table.set_index("id").loc["gable", "roof_planes"]
    assert sorted(round(p["azimuth_deg"]) % 360 for p in gable) == [0, 180]
    assert all(abs(p["slope_deg"] - np.degrees(np.arctan(4 / 6))) < 1.0 for p in gable)
    shed = table.set_index("id").loc["shed", "roof_planes"]
    assert len(shed) == 1 and round(shed[0]["azimuth_deg"]) == 180  # rises to the north
    parts = table.set_index("id").loc["multi", "roof_parts"]
    assert [round(p["height"]) for p in parts] == [6, 12]
    assert sum(p["area_m2"] for p in parts) == pytest.approx(600.0, rel=0.01)
    assert shapely.from_wkt(parts[0]["wkt"]).bounds == pytest.approx((5, -85, 20, -65), abs=0.15)
    for rec in table.to_dict("records"):  # the schema model accepts every row
        BuildingHeights.model_validate({k: (None if _isnan(v) else v) for k, v in rec.items()})


def _isnan(v: object) -> bool:
    return isinstance(v, float) and np.isnan(v)


def test_same_result_for_any_window(scene) -> None:
    """Tiling independence: a padded window around a building gives the whole-raster answer."""
    gdf, dsm, dtm, t = scene
    whole = measure_buildings(gdf, dsm, dtm, t, params=HeightsParams(plane_backend="numpy"))
    # Window around "hip" (x 5-25, y -55..-40) padded by 7 m.
    r0, r1, c0, c1 = 330, 620, 0, 320
    from affine import Affine

    sub_t = t * Affine.translation(c0, r0)
    one = measure_buildings(gdf.iloc[[2]], dsm[r0:r1, c0:c1], dtm[r0:r1, c0:c1], sub_t,
                            params=HeightsParams(plane_backend="numpy"))  # fmt: skip
    cols = ["ground_z", "roof_z_p70", "height", "eave_height", "ridge_height", "roof_type"]
    assert one[cols].iloc[0].tolist() == whole[cols].iloc[2].tolist()


def test_bad_input_keeps_rows_with_flags() -> None:
    inside = SyntheticBuilding("ok", shapely.box(10, -30, 30, -10), "flat", 8.0, 8.0)
    half_out = SyntheticBuilding("edge", shapely.box(-10, -60, 10, -40), "flat", 8.0, 8.0)
    dsm, dtm, t = render([inside, half_out], width=500, height=800, gsd_m=0.1)
    dtm_high = SyntheticBuilding("dtm_high", shapely.box(30, -75, 45, -62), "flat", 5.0, 5.0)
    holes = SyntheticBuilding("holes", shapely.box(10, -55, 25, -40), "flat", 6.0, 6.0)
    dsm2, dtm2, _ = render([inside, half_out, dtm_high, holes], width=500, height=800, gsd_m=0.1)
    dsm, dtm = dsm2, dtm2
    # DTM above the DSM over a whole building (the DTM is wrong there).
    rows, cols = slice(570, 800), slice(250, 500)  # footprint and its ring
    dtm[rows, cols] = dsm[rows, cols] + 8.0
    # Nodata over 80 % of "holes" (more than 1 - min_valid_fraction).
    dsm[400:520, 100:250] = -9999.0
    bowtie = shapely.Polygon([(35, -20), (45, -30), (45, -20), (35, -30)])  # self-intersecting
    far = shapely.box(500, 500, 510, 510)
    line = shapely.LineString([(1, -1), (2, -2)])
    geoms = [inside.footprint, half_out.footprint, dtm_high.footprint, holes.footprint, bowtie,
             far, line, None]  # fmt: skip
    ids = ["ok", "edge", "dtm_high", "holes", "bowtie", "far", "line", "missing"]
    table = measure_buildings(gpd.GeoDataFrame({"id": ids}, geometry=geoms), dsm, dtm, t,
                              params=HeightsParams(plane_backend="numpy"))  # fmt: skip
    assert table["id"].tolist() == ids
    codes = {r.id: {f["code"] for f in r.flags} for r in table.itertuples()}
    by = table.set_index("id")
    assert codes["ok"] == set() and by.loc["ok", "height"] == pytest.approx(8.0, abs=0.05)
    assert "truncated_by_nodata" in codes["edge"]
    assert by.loc["edge", "valid_fraction"] == pytest.approx(0.5, abs=0.02)
    # The roof is right; the ground comes from the visible half of the ring only (the terrain
    # slopes), and the uncertainty says so.
    g_edge = float(terrain(np.array(0.0), np.array(-50.0)))
    assert by.loc["edge", "roof_z_p70"] == pytest.approx(g_edge + 8.0, abs=0.05)
    assert abs(by.loc["edge", "height"] - 8.0) < by.loc["edge", "height_uncertainty_m"]
    assert "negative_height" in codes["dtm_high"] and np.isnan(by.loc["dtm_high", "height"])
    assert np.isfinite(by.loc["dtm_high", "ground_z"])  # ground and roof still reported
    assert "ground_offset" in codes["dtm_high"]
    assert "low_coverage" in codes["holes"] and np.isnan(by.loc["holes", "height"])
    assert "invalid_geometry" in codes["bowtie"]
    assert "outside_raster" in codes["far"] and np.isnan(by.loc["far", "height"])
    assert "not_polygonal" in codes["line"] and "not_polygonal" in codes["missing"]
    for r in table.itertuples():
        assert all(set(f) == {"code", "reason"} and f["reason"] for f in r.flags)
    s = summarise(table)
    assert s["buildings"] == 8 and s["unmeasurable"] == 6 - 1  # bowtie is repaired + measured
    with pytest.raises(UnmeasurableBuildingsError) as exc:
        check_unmeasurable(table, HeightsParams())
    assert isinstance(exc.value, UserInputError)
    assert "max_unmeasurable_fraction" in str(exc.value) and "outside_raster" in str(exc.value)
    check_unmeasurable(table, HeightsParams(max_unmeasurable_fraction=0.8))


def test_ground_fallback_and_interpolation_mask() -> None:
    b = SyntheticBuilding("a", shapely.box(2, -12, 12, -2), "flat", 6.0, 6.0)
    dsm, dtm, t = render([b], width=140, height=140, gsd_m=0.1)
    dtm_ring_gone = dtm.copy()
    dtm_ring_gone[:, :] = np.nan
    dtm_ring_gone[25:115, 25:115] = dtm[25:115, 25:115]  # DTM only under the footprint
    interp = np.zeros(dsm.shape, bool)
    interp[:, :70] = True
    table = measure_buildings(gpd.GeoDataFrame({"id": ["a"]}, geometry=[b.footprint]), dsm,
                              dtm_ring_gone, t, ground_interpolated=interp)  # fmt: skip
    codes = [f["code"] for f in table.loc[0, "flags"]]
    assert "ground_from_footprint" in codes
    assert table.loc[0, "ground_interpolated_fraction"] == pytest.approx(0.5, abs=0.02)
    assert table.loc[0, "height"] == pytest.approx(6.0, abs=0.05)
    ok = measure_buildings(gpd.GeoDataFrame({"id": ["a"]}, geometry=[b.footprint]), dsm, dtm, t,
                           ground_interpolated=interp)  # fmt: skip
    assert ok.loc[0, "flags"] == [] and 0.4 < ok.loc[0, "ground_interpolated_fraction"] < 0.6


def test_params_forbid_unknown_and_check_ring() -> None:
    with pytest.raises(ValueError):
        HeightsParams(ring_m=3)
    with pytest.raises(ValueError):
        HeightsParams(ground_ring_inner_m=3.0, ground_ring_outer_m=2.0)
    assert HeightsParams().required_overlap_m(0.1) == pytest.approx(6.2)


def test_empty_input() -> None:
    dsm = np.zeros((10, 10), np.float32)
    from affine import Affine

    t = Affine(1, 0, 0, 0, -1, 10)
    table = measure_buildings(gpd.GeoDataFrame({"id": []}, geometry=[]), dsm, dsm, t)
    assert len(table) == 0 and list(table.columns) == list(COLUMNS)
    assert isinstance(table, pd.DataFrame)


@pytest.mark.parametrize(("rise_m", "tall_rule", "want"), [
    (9.0, True, "multi-level"),  # a 9 m2 tower 9 m above the deck: a level of its own
    (9.0, False, "flat"),  # ... below min_level_area_m2 without the rule
    (2.0, True, "flat"),  # a rooftop unit of the same size, one storey or less: not a level
])  # fmt: skip
def test_small_level_counts_when_far_from_the_others(rise_m, tall_rule, want) -> None:
    from rasterio.transform import from_origin

    gsd = 0.1
    t = from_origin(0.0, 30.0, gsd, gsd)
    rng = np.random.default_rng(0)
    dtm = np.full((300, 300), 50.0, np.float32)
    dsm = dtm + rng.normal(0.0, 0.02, dtm.shape).astype(np.float32)
    # a flat 12 x 10 m building 6 m tall; its east end 3 x 3 m rises by rise_m
    dsm[100:200, 100:220] += 6.0
    dsm[130:160, 190:220] += rise_m
    gdf = gpd.GeoDataFrame({"id": ["b"]}, geometry=[shapely.box(10.0, 10.0, 22.0, 20.0)])
    params = HeightsParams(plane_backend="numpy", tall_level_step_m=4.5 if tall_rule else None)
    row = measure_buildings(gdf, dsm, dtm, t, params=params).iloc[0]
    assert row.roof_type == want
    if want == "multi-level":
        parts = row.roof_parts
        assert [round(p["height"]) for p in parts] == [6, 15]
        assert parts[1]["area_m2"] == pytest.approx(9.0, rel=0.1)
