"""height_uncertainty_m is a 1-sigma value: about 68 % of errors fall within it."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pytest

from pipeline.heights import HeightsParams, measure_from_rasters
from pipeline.heights.quality import height_uncertainty_m


def test_uncertainty_grows_with_spread_and_terrain_range() -> None:
    base = dict(
        roof_count=np.array([400, 400, 400]), ground_mad_m=np.array([0.02] * 3),
        ground_count=np.array([300] * 3), interpolated_fraction=np.zeros(3),
        valid_fraction=np.ones(3), from_footprint=np.zeros(3, bool), params=HeightsParams(),
    )  # fmt: skip
    u = height_uncertainty_m(
        height_spread=np.array([0.0, 2.0, 0.0]), ground_range_m=np.array([0.0, 0.0, 2.0]), **base
    )
    assert u[0] < 0.1 and u[1] > u[0] and u[2] > u[0]
    assert u[1] == pytest.approx(u[2], rel=0.05)  # one weight (0.10) for both terms


@pytest.mark.slow
def test_one_sigma_coverage_on_an_unseen_sample_seed(tmp_path) -> None:
    from pipeline.sample import generate_sample

    # Seed 404 was not used to calibrate the weights (seeds 101 and 202 were).
    generate_sample(tmp_path, seed=404, extent_m=250.0, gsd_m=0.1)
    truth = gpd.read_file(tmp_path / "truth" / "buildings.geojson")
    truth["id"] = truth["id"].astype(str)
    table = measure_from_rasters(truth, tmp_path / "dsm.tif", tmp_path / "dtm.tif")
    err = np.abs(table["height"].to_numpy() - truth["height"].to_numpy())
    unc = table["height_uncertainty_m"].to_numpy()
    assert len(err) >= 40 and np.isfinite(err).all()
    within = float(np.mean(err <= unc))
    # Measured 65 % within 1 sigma and 93 % within 2 sigma (the old weights gave ~96 %).
    assert 0.55 <= within <= 0.8
    assert np.mean(err <= 2 * unc) >= 0.88
