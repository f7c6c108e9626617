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
    assert np.corrcoef(est, ref[ok])[0, 1] >= 0.95  # issue target (measured 0.967)
