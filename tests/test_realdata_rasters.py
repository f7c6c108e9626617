"""Ingest of real GeoTIFF surveys from ../shared/data (skipped with a message when absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio

from pipeline.runner import RunOptions, run_workflow

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


def test_alexandria_dsm_dtm_pass_through_unchanged(
    shared_data: Path, shared_workflow, tmp_path: Path
) -> None:
    res = run_workflow(shared_workflow("alexandria"), RunOptions(out=tmp_path, workers=1))
    m = res.manifest
    assert m.working_crs == "EPSG:26918" and m.grid.resolution_m == 2.0
    for layer in ("dsm", "dtm"):
        with (
            rasterio.open(shared_data / "alexandria" / f"{layer}.tif") as src,
            rasterio.open(tmp_path / m.artifacts[layer]) as out,
        ):
            assert out.transform == src.transform and out.shape == src.shape
            a, b = src.read(1, masked=True), out.read(1, masked=True)
            assert np.array_equal(a.mask, b.mask)
            assert np.array_equal(a.compressed(), b.compressed())
    assert {i.role for i in m.inputs} == {"dsm", "dtm", "records"}


def test_montpellier_ortho_keeps_white_pixels_and_its_equivalent_crs(
    shared_data: Path, shared_workflow, tmp_path: Path
) -> None:
    wf = shared_workflow("montpellier-rasters")
    res = run_workflow(wf, RunOptions(out=tmp_path, workers=1))
    m = res.manifest
    ortho_info = next(r for r in m.rasters if r.role == "orthophoto")
    # Non-authority WKT ("EPSG:2154" on an unnamed datum) recognised as Lambert-93: no warp.
    assert ortho_info.crs == "EPSG:2154" and ortho_info.crs_normalised
    with rasterio.open(shared_data / "montpellier" / "ortho_rgb_77055_627760_20cm.tif") as src:
        rgb = src.read()
    with rasterio.open(tmp_path / m.artifacts["ortho"]) as out:
        assert out.transform.c == pytest.approx(770549.8) and out.transform.f == pytest.approx(
            6277600.2
        )
        got = out.read()
    rgb = rgb[:, : got.shape[1], : got.shape[2]]
    missing = (rgb == 255).all(axis=0)
    # nodata=255 is a valid colour in one band; a pixel is missing only when all bands say so.
    assert np.array_equal(got[3] == 0, missing)
    assert ((rgb == 255).any(axis=0) & ~missing).sum() > 0
    assert np.array_equal(got[:3][:, ~missing], rgb[:, ~missing])
    # nDSM at 0.2 m against IGN's own 0.5 m DHM at its cell centres.
    ref_dir = shared_data / "montpellier" / "reference"
    with (
        rasterio.open(ref_dir / "dhm_77055_627760_50cm.tif") as dhm,
        rasterio.open(tmp_path / m.artifacts["ndsm"]) as ndsm,
    ):
        ref = dhm.read(1, masked=True)
        rows, cols = np.mgrid[5:95, 5:95]
        xs, ys = rasterio.transform.xy(dhm.transform, rows.ravel(), cols.ravel())
        ours = np.ma.array([v[0] for v in ndsm.sample(zip(xs, ys, strict=True), masked=True)])
        diff = np.ma.abs(ours - ref[5:95, 5:95].ravel())
    assert diff.count() > 0.95 * diff.size
    assert float(np.ma.median(diff)) < 0.05
