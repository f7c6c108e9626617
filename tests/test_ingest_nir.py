"""Near-infrared input: the ``nir`` layer on the working grid, and its bad-input cases."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
import yaml
from affine import Affine
from survey_factory import ORIGIN, make_survey

from pipeline.cli import main
from pipeline.runner import RunOptions, run_workflow

OPTS = RunOptions(workers=1, stages="ingest")


def _write_rgbn(path: Path, nir: np.ndarray, *, dtype: str = "uint8", nodata: float | None = None):
    """A 4-band RGBN orthophoto at 0.25 m (band 4 near infrared, not alpha)."""
    h, w = nir.shape
    rgbn = np.zeros((4, h, w), dtype)
    rgbn[:3] = np.where(nir > 0, 100, 0)  # 0: nodata in every band
    rgbn[3] = nir
    profile = dict(
        driver="GTiff", width=w, height=h, count=4, dtype=dtype, crs="EPSG:32633",
        transform=Affine(0.25, 0, ORIGIN[0], 0, -0.25, ORIGIN[1]), photometric="RGB",
        nodata=nodata, tiled=True, blockxsize=64, blockysize=64,
    )  # fmt: skip
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(rgbn)


def _with_nir(wf: Path, **inputs: object) -> None:
    doc = yaml.safe_load(wf.read_text())
    doc["inputs"].update(inputs)
    wf.write_text(yaml.safe_dump(doc, sort_keys=False))


def test_nir_band_of_an_rgbn_orthophoto_is_averaged_onto_the_grid(tmp_path: Path) -> None:
    wf = make_survey(tmp_path)
    nir = np.random.default_rng(1).integers(1, 250, (400, 480)).astype("uint8")
    nir[:, :40] = 0  # nodata (the file's nodata value 0, every band)
    _write_rgbn(tmp_path / "rgbn.tif", nir, nodata=0)
    _with_nir(wf, orthophoto="rgbn.tif", nir="rgbn.tif", nir_band=4)
    res = run_workflow(wf, OPTS)
    assert "nir" in res.manifest.artifacts
    with rasterio.open(res.out_dir / "rasters/nir.tif") as src:
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.count == 2 and src.colorinterp[1].name == "alpha"
        assert src.transform == Affine(0.5, 0, ORIGIN[0], 0, -0.5, ORIGIN[1])
        band, alpha = src.read()
    # 0.25 m averaged 2x2 onto the 0.5 m grid; alpha 0 where the input was nodata
    expect = nir.astype(float).reshape(200, 2, 240, 2).mean(axis=(1, 3))
    assert (alpha[:, :20] == 0).all() and (alpha[:, 20:] == 255).all()
    assert np.abs(band[:, 20:] - expect[:, 20:]).max() <= 1.0
    assert (band[:, :20] == 0).all()
    # the orthophoto of the same file keeps its three colour bands
    with rasterio.open(res.out_dir / "rasters/ortho.tif") as src:
        assert src.count == 4 and int(src.read(1)[0, 30]) == 100


def test_16_bit_nir_is_stretched_like_the_orthophoto(tmp_path: Path) -> None:
    wf = make_survey(tmp_path)
    nir = (np.random.default_rng(2).integers(1, 255, (400, 480)) * 16 + 1000).astype("uint16")
    _write_rgbn(tmp_path / "irc.tif", nir, dtype="uint16")
    _with_nir(wf, nir="irc.tif", nir_band=4)
    res = run_workflow(wf, OPTS)
    info = next(r for r in res.manifest.rasters if r.role == "nir")
    lo, hi = info.rescale
    assert 1000 <= lo < 1100 and 4900 < hi <= 5080
    with rasterio.open(res.out_dir / "rasters/nir.tif") as src:
        band = src.read(1).astype(float)
    mean16 = nir.astype(float).reshape(200, 2, 240, 2).mean(axis=(1, 3))
    expect = np.clip((mean16 - lo) * 255.0 / (hi - lo), 0, 255)
    assert np.abs(band - expect).max() <= 1.5


def _bad(tmp_path: Path, capsys: pytest.CaptureFixture[str], wf: Path) -> str:
    code = main(["run", str(wf), "--workers", "1", "--stages", "ingest"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    out = wf.parent / "out"
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]
    assert json.loads((out / "manifest.json").read_text())["status"] == "failed"
    return err


def test_nir_band_beyond_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wf = make_survey(tmp_path)
    _write_rgbn(tmp_path / "rgbn.tif", np.full((400, 480), 90, "uint8"))
    _with_nir(wf, nir="rgbn.tif", nir_band=5)
    err = _bad(tmp_path, capsys, wf)
    assert "rgbn.tif" in err and "nir_band is 5 but the file has 4 band(s)" in err


def test_float_nir_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wf = make_survey(tmp_path)
    profile = dict(
        driver="GTiff", width=48, height=40, count=1, dtype="float32", crs="EPSG:32633",
        transform=Affine(2.5, 0, ORIGIN[0], 0, -2.5, ORIGIN[1]),
    )  # fmt: skip
    with rasterio.open(tmp_path / "nir.tif", "w", **profile) as dst:
        dst.write(np.full((1, 40, 48), 0.4, "float32"))
    _with_nir(wf, nir="nir.tif")
    err = _bad(tmp_path, capsys, wf)
    assert "nir.tif" in err and "near-infrared data type float32; expected uint8 or uint16" in err


def test_nir_without_red_for_the_ndvi_gate(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    wf = make_survey(tmp_path)
    _write_rgbn(tmp_path / "rgbn.tif", np.full((400, 480), 90, "uint8"))
    doc = yaml.safe_load(wf.read_text())
    del doc["inputs"]["orthophoto"]
    doc["inputs"].update(nir="rgbn.tif", nir_band=4)
    wf.write_text(yaml.safe_dump(doc, sort_keys=False))
    err = _bad(tmp_path, capsys, wf)
    assert "rgbn.tif" in err and "NDVI gate needs the red band of an orthophoto" in err
    # without the gate the NIR band is just a layer (for a model card naming `nir`)
    doc["stages"]["segment"] = {"ndvi_max": None}
    wf.write_text(yaml.safe_dump(doc, sort_keys=False))
    (tmp_path / "out" / "manifest.json").unlink()
    res = run_workflow(wf, OPTS)
    assert "nir" in res.manifest.artifacts and "ortho" not in res.manifest.artifacts
