"""The fast paths of segmentation give the same results as the plain ones (no timing here;
bench/segment.py measures speed)."""

from __future__ import annotations

import numpy as np
import pytest
from segmentation_doubles import PointwiseSession
from segmentation_doubles import card as _card

from pipeline.segmentation import load_model
from pipeline.segmentation.channels import layers_from_rasters, window_layers
from pipeline.segmentation.fusion import height_gate
from pipeline.segmentation.infer import _spans, predict, taper
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.resample import to_model_grid
from pipeline.segmentation.segment import _refine_labels
from pipeline.segmentation.session import worker_cores
from pipeline.stages.segment import (
    PROBABILITY_LEVELS,
    PROBABILITY_NODATA,
    PROBABILITY_SCALE,
    halve_probability,
    quantise_probability,
    segment_tile_size_m,
)


def test_taper_cross_fades_to_one() -> None:
    w = taper(100, 16)
    assert w.min() > 0 and w[16:84].min() == 1.0
    # two windows overlapping by the ramp: weights sum to 1 over the overlap
    np.testing.assert_allclose(w[-16:] + w[:16], 1.0, atol=1e-6)


@pytest.mark.parametrize("offset", [None, 0, 5, 91, 1000])
def test_spans_cover_without_redundant_windows(offset: int | None) -> None:
    for n in (40, 100, 257, 1000):
        spans = _spans(n, 96, 80, offset)
        covered = np.zeros(n, bool)
        for a, b, inwin in spans:
            assert 0 <= a < b <= n and inwin >= 0 and b - a <= 96 - inwin
            covered[a:b] = True
        assert covered.all()
        starts = [a for a, _, _ in spans]
        assert starts == sorted(set(starts))


@pytest.mark.parametrize("origin", [None, (0, 0), (37, 1003)])
def test_large_windows_match_card_windows_for_a_pointwise_model(origin) -> None:  # noqa: ANN001
    rng = np.random.default_rng(3)
    x = rng.normal(size=(1, 150, 170)).astype(np.float32)
    valid = np.ones((150, 170), bool)
    valid[:20, :30] = False
    card = _card()
    small = predict(x, valid, card, PointwiseSession(), origin_px=origin)
    sess = PointwiseSession()
    large = predict(x, valid, card, sess, origin_px=origin, window_px=96)
    assert large.shape == small.shape == (2, 150, 170)
    # nodata pixels may differ (an all-nodata card window is skipped); the stage masks them
    np.testing.assert_allclose(large[:, valid], small[:, valid], atol=1e-5)
    # clipped windows padded to a multiple of 32 only, never to whole windows
    assert all(s[2] % 32 == 0 and s[3] % 32 == 0 and s[2] <= 96 + 31 for s in sess.shapes)
    one = PointwiseSession()
    predict(x, valid, card, one, window_px=1024)
    assert one.shapes == [(1, 1, 160, 192)]


def test_window_layers_and_masks_match_the_float_path() -> None:
    rng = np.random.default_rng(0)
    ortho = rng.integers(0, 256, (4, 50, 60), dtype=np.uint8)
    ortho[3] = 255
    ortho[3, :7, :11] = 0
    ndsm = rng.normal(3, 2, (50, 60)).astype(np.float32)
    ndsm[20:25, 30:41] = -9999
    ndsm[0, 59] = np.nan
    r = {"ortho": ortho, "ndsm": ndsm}
    ref = to_model_grid(layers_from_rasters(r), 0.1, 0.25)
    layers, valid = window_layers(r, ["red", "green", "blue", "ndsm"])
    assert layers["red"].dtype == np.uint8 and valid["red"] is not None
    got = to_model_grid(layers, 0.1, 0.25, valid=valid)
    for k in ("red", "green", "blue", "ndsm"):
        np.testing.assert_array_equal(np.isnan(got[k]), np.isnan(ref[k]))
        # uint8 averages are rounded to whole numbers: <= 0.5 DN (more at nodata edges)
        tol = 1.0 if k != "ndsm" else 1e-4
        np.testing.assert_allclose(got[k], ref[k], atol=tol, equal_nan=True)
    full = window_layers({"ortho": np.full((4, 10, 10), 9, np.uint8), "ndsm": ndsm[:10, :10]})[1]
    assert full["red"] is None and full["ndsm"] is None
    assert r["ndsm"][20, 30] == -9999  # inputs untouched


def _refine_reference(labels_m, prob_w, threshold, shape):  # noqa: ANN001, ANN202
    import cv2

    lab = labels_m.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    hi, lo = cv2.dilate(lab, k), cv2.erode(lab, k)
    rows, cols = shape
    near = cv2.INTER_NEAREST
    lab_w = cv2.resize(lab, (cols, rows), interpolation=near)
    hi_w = cv2.resize(hi, (cols, rows), interpolation=near)
    band_w = cv2.resize((hi != lo).astype(np.uint8), (cols, rows), interpolation=near).astype(bool)
    above = np.nan_to_num(prob_w, nan=0.0) >= threshold
    return np.where(band_w, np.where(above, hi_w, 0.0), lab_w).astype(np.int32)


def test_refine_labels_equals_the_dense_version() -> None:
    rng = np.random.default_rng(2)
    labels_m = np.zeros((40, 48), np.int32)
    labels_m[5:20, 4:20], labels_m[22:35, 10:40], labels_m[5:15, 25:45] = 1, 2, 3
    prob = rng.random((100, 120)).astype(np.float32)
    prob[:5] = np.nan
    np.testing.assert_array_equal(
        _refine_labels(labels_m, prob, 0.5, (100, 120)),
        _refine_reference(labels_m, prob, 0.5, (100, 120)),
    )


def test_height_gate_values_and_nan() -> None:
    ndsm = np.array([np.nan, -9999, 0, 1.7, 2.0, 2.15, 2.3, 40], np.float32)
    g = height_gate(ndsm, SegmentParams())
    np.testing.assert_allclose(g, [0, 0, 0, 0, 0.5, 0.75, 1, 1], atol=1e-6)
    assert g.dtype == np.float32


def test_segment_tiles_are_unions_of_workflow_tiles_of_at_least_200_m() -> None:
    assert segment_tile_size_m(100.0) == 200.0
    assert segment_tile_size_m(30.0) == 210.0
    assert segment_tile_size_m(250.0) == 250.0
    assert segment_tile_size_m(200.0) == 200.0
    assert worker_cores() >= 1


def test_bundled_model_large_windows_close_to_card_windows() -> None:
    card, session = load_model()
    rng = np.random.default_rng(5)
    x = np.zeros((4, 300, 340), np.float32)
    x[3] = -0.4  # flat ground
    x[3, 60:140, 80:200] = 1.2  # a 6 m block
    x[:3] = rng.normal(0, 0.3, (3, 300, 340))
    valid = np.ones((300, 340), bool)
    a = predict(x, valid, card, session, origin_px=(4000, 8000))
    b = predict(x, valid, card, session, origin_px=(4000, 8000), window_px=1024)
    assert np.abs(a - b).mean() < 0.01
    pa, pb = a[1] + a[2] >= 0.5, b[1] + b[2] >= 0.5
    assert (pa != pb).mean() < 0.005


def test_quantise_probability_uint8_scale_and_nodata() -> None:
    p = np.array([0.0, 1.0, 0.5, 1 / 508 - 1e-6, 1 / 508 + 1e-6, np.nan, -0.1, 1.2], np.float32)
    q = quantise_probability(p)
    assert q.dtype == np.uint8
    assert q.tolist() == [0, 254, 127, 0, 1, PROBABILITY_NODATA, 0, 254]
    assert quantise_probability(np.array([np.inf, -np.inf], np.float32)).tolist() == [254, 0]
    grid = np.linspace(0, 1, 10001, dtype=np.float32)
    err = np.abs(quantise_probability(grid) * PROBABILITY_SCALE - grid)
    assert err.max() <= 0.5 / PROBABILITY_LEVELS + 1e-6


def test_probability_cog_is_uint8_with_gdal_scale(tmp_path) -> None:  # noqa: ANN001
    import rasterio
    from affine import Affine

    from pipeline.grid import WorkingGrid
    from pipeline.io.cog import write_geotiff
    from pipeline.stages.segment import probability_cog

    crs = rasterio.crs.CRS.from_epsg(32631).to_wkt()
    t = Affine(0.1, 0, 500000.0, 0, -0.1, 5000000.0)
    grid = WorkingGrid(crs=crs, transform=t, width=700, height=600)
    rng = np.random.default_rng(0)
    prob = rng.random((600, 700), dtype=np.float32)
    prob[:10, :10] = np.nan
    chunks = []
    for k, (col, w) in enumerate(((0, 400), (400, 300))):
        path = tmp_path / f"{k}.tif"
        write_geotiff(
            path,
            quantise_probability(prob[:, col : col + w])[None],
            crs_wkt=crs,
            transform=t * Affine.translation(col, 0),
            nodata=PROBABILITY_NODATA,
        )
        chunks.append((str(path), (col, 0, w, 600)))
    out = tmp_path / "building_probability.tif"
    probability_cog(chunks=chunks, grid=grid.to_dict(), out_path=str(out))
    with rasterio.open(out) as src:
        assert src.dtypes[0] == "uint8" and src.nodata == PROBABILITY_NODATA
        assert src.scales == (PROBABILITY_SCALE,) and src.offsets == (0.0,)
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.overviews(1) == [2]
        stored = src.read(1)
    assert (stored[:10, :10] == PROBABILITY_NODATA).all()
    valid = stored != PROBABILITY_NODATA
    assert valid.sum() == 600 * 700 - 100
    back = stored[valid] * src.scales[0] + src.offsets[0]
    assert np.abs(back - prob[valid]).max() <= 0.5 / PROBABILITY_LEVELS + 1e-6
    assert not list(tmp_path.glob("*.aux.xml"))  # scale lives in the COG, not a sidecar


@pytest.mark.parametrize("shape", [(64, 64), (7, 9), (1, 1), (3, 2), (101, 34)])
def test_halve_probability_equals_the_overview_builder(shape) -> None:  # noqa: ANN001
    from pipeline.io.overviews import downsample2

    rng = np.random.default_rng(sum(shape))
    level = rng.integers(0, 255, (1, *shape), dtype=np.uint8)
    level[rng.random(level.shape) < 0.3] = PROBABILITY_NODATA
    level[..., :2, :2] = PROBABILITY_NODATA  # an all-nodata 2x2 block
    expected = downsample2(level, nodata=PROBABILITY_NODATA, alpha=False, resample="average")
    np.testing.assert_array_equal(halve_probability(level), expected)


@pytest.mark.parametrize("shape", [(64, 64), (7, 9), (1, 2)])
def test_halve_probability_without_nodata_equals_the_overview_builder(shape) -> None:  # noqa: ANN001
    from pipeline.io.overviews import downsample2

    rng = np.random.default_rng(sum(shape))
    level = rng.integers(0, 255, (1, *shape), dtype=np.uint8)  # 0-254: no nodata
    level[0, 0, :2] = (1, 2)  # sums of exact halves (rint rounds them to even)
    expected = downsample2(level, nodata=PROBABILITY_NODATA, alpha=False, resample="average")
    np.testing.assert_array_equal(halve_probability(level), expected)


def test_probability_pyramids_from_tiles_give_the_same_cog(tmp_path) -> None:  # noqa: ANN001
    import rasterio
    from affine import Affine

    from pipeline.grid import WorkingGrid, make_tiles, window_tuple
    from pipeline.io.cog import write_geotiff
    from pipeline.stages.segment import probability_cog, pyramid_levels, pyramid_windows

    crs = rasterio.crs.CRS.from_epsg(32631).to_wkt()
    t = Affine(0.1, 0, 500000.0, 0, -0.1, 5000000.0)
    grid = WorkingGrid(crs=crs, transform=t, width=1100, height=1037)
    tiles = make_tiles(grid, tile_size_m=40.0, overlap_m=3.0)  # 400 px cores, odd edges
    cores = [window_tuple(tile.core) for tile in tiles]
    levels = pyramid_levels(grid, cores)
    assert levels == 2
    assert pyramid_levels(grid, [(0, 0, 10, 10), (10, 0, 10, 10)]) == 0  # 10 % 4 != 0
    prob = np.random.default_rng(1).random((1037, 1100), dtype=np.float32)
    prob[500:700, 300:900] = np.nan
    chunks, pyramids = [], [[] for _ in range(levels)]
    for k, (col, row, w, h) in enumerate(cores):
        level = quantise_probability(prob[row : row + h, col : col + w])[None]
        for lv, win in enumerate([(col, row, w, h), *pyramid_windows(cores[k], levels)]):
            if lv:
                level = halve_probability(level)
            path = tmp_path / f"{k}.{lv}.tif"
            assert level.shape[1:] == (win[3], win[2])
            write_geotiff(path, level, crs_wkt=crs, transform=t, nodata=PROBABILITY_NODATA)
            (chunks if lv == 0 else pyramids[lv - 1]).append((str(path), win))
    built = tmp_path / "built.tif"
    given = tmp_path / "given.tif"
    probability_cog(chunks=chunks, grid=grid.to_dict(), out_path=str(built))
    probability_cog(
        chunks=chunks, grid=grid.to_dict(), out_path=str(given), overview_chunks=pyramids
    )
    with rasterio.open(given) as src:
        assert src.overviews(1) == [2, 4]
    assert built.read_bytes() == given.read_bytes()


@pytest.mark.parametrize(
    ("dtype", "compression", "tag"),
    [("float32", "zstd", None), ("float32", "deflate", "3"), ("uint8", "zstd", "2")],
)
def test_working_cog_predictor_by_codec(tmp_path, dtype, compression, tag) -> None:  # noqa: ANN001
    import rasterio
    from affine import Affine

    from pipeline.grid import WorkingGrid
    from pipeline.io.cog import mosaic_to_cog, use_predictor, write_geotiff

    assert use_predictor(dtype, compression) is (tag is not None)
    rng = np.random.default_rng(3)
    data = (rng.random((1, 96, 80)) * 200).astype(dtype)
    transform = Affine(0.5, 0, 1000.0, 0, -0.5, 2000.0)
    write_geotiff(tmp_path / "c.tif", data, crs_wkt="EPSG:32631", transform=transform, nodata=0)
    grid = WorkingGrid(crs="EPSG:32631", transform=transform, width=80, height=96)
    out = tmp_path / "out.tif"
    mosaic_to_cog(
        [(tmp_path / "c.tif", (0, 0, 80, 96))],
        out,
        grid=grid,
        dtype=dtype,
        bands=1,
        nodata=0,
        compression=compression,
        blocksize=128,
    )
    with rasterio.open(out) as src:
        assert src.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR") == tag
        assert src.compression.name == compression
        np.testing.assert_array_equal(src.read(), data)  # lossless either way


def test_stage_tile_same_outputs_from_deflate_and_zstd_working_cogs(tmp_path) -> None:  # noqa: ANN001
    """The working COGs' codec (zstd, no float predictor) is lossless: the segment stage's tile
    task writes the same footprints and probability; its ``profile`` holds the task's steps."""
    import rasterio

    from pipeline.config import SegmentStageParams
    from pipeline.grid import WorkingGrid, make_tiles, window_tuple
    from pipeline.io.cog import write_geotiff
    from pipeline.sample import generate_sample
    from pipeline.segmentation.train.data import read_survey
    from pipeline.stages.ingest import ingest_mosaic
    from pipeline.stages.segment import segment_tile

    survey = tmp_path / "s"
    generate_sample(survey, seed=3, extent_m=90.0, gsd_m=0.1)
    rasters, transform, crs = read_survey(survey)
    h, w = rasters["ndsm"].shape
    grid = WorkingGrid(crs=crs, transform=transform, width=w, height=h)
    write_geotiff(
        survey / "ndsm.tif", rasters["ndsm"][None], crs_wkt=crs, transform=transform, nodata=-9999
    )
    tile = make_tiles(grid, tile_size_m=100.0, overlap_m=10.0)[0]  # the whole survey
    sources = {"ortho": "odm_orthophoto.tif", "ndsm": "ndsm.tif"}
    outputs = {}
    for codec in ("deflate", "zstd"):
        cogs = {}
        for layer, name in sources.items():
            cogs[layer] = str(tmp_path / f"{layer}-{codec}.tif")
            ingest_mosaic(
                layer=layer,
                chunks=[(str(survey / name), (0, 0, w, h))],
                grid=grid.to_dict(),
                out_path=cogs[layer],
                params={"compression": codec, "cog_blocksize_px": 256},
            )
        profile: dict[str, float] = {}
        res = segment_tile(
            rasters=cogs,
            grid=grid.to_dict(),
            padded=window_tuple(tile.padded),
            core=window_tuple(tile.core),
            params=SegmentStageParams().model_dump(mode="json"),
            footprints_path=str(tmp_path / f"{codec}.geojson"),
            probability_path=str(tmp_path / f"{codec}.tif"),
            profile=profile,
        )
        assert {"read", "model", "vectorise", "write_footprints", "write_probability"} <= set(
            profile
        )
        assert all(v >= 0 for v in profile.values())
        with rasterio.open(tmp_path / f"{codec}.tif") as src:
            outputs[codec] = (res, (tmp_path / f"{codec}.geojson").read_bytes(), src.read())
    (res_d, geo_d, prob_d), (res_z, geo_z, prob_z) = outputs["deflate"], outputs["zstd"]
    assert res_d == res_z and res_d["buildings"] > 0
    assert geo_d == geo_z
    np.testing.assert_array_equal(prob_d, prob_z)
