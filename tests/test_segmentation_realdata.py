"""Building segmentation on the real surveys (issue 4 targets), read from ``shared_data``.

Delft: AHN3 lidar without colour (the nDSM path; labels: class-6 points and BGT footprints).
Montpellier tile 77055_627760: BD ORTHO RGB + LiDAR HD (the RGB + nDSM path; labels: class 6).
Rasters are made here from the LAZ files at 0.5 m with the point-cloud stage's functions.

Measured values and the issue's targets are in docs/segmentation.md ("Real data"). Asserted
are only behaviours the code meets (with a small margin below the measured value); the unmet
issue targets are ``xfail(strict=True)`` tests, which fail loudly once the code reaches them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

MONTPELLIER_TILE = "77055_627760"


def _segment(rasters: dict, transform, crs: str):  # noqa: ANN001, ANN202
    from pipeline.segmentation import SegmentParams, select_model
    from pipeline.segmentation.channels import layers_from_rasters
    from pipeline.segmentation.tiles import segment_arrays

    card, session = select_model(layers_from_rasters(rasters), params=SegmentParams())
    gdf, prob = segment_arrays(rasters, transform, crs, card=card, session=session)
    return card, gdf, prob


def _class6_truth(classes: np.ndarray, transform, crs: str, folder: Path):  # noqa: ANN001, ANN202
    import rasterio

    from pipeline.evaluation import footprints_from_class_raster

    path = folder / "classes.tif"
    profile = dict(driver="GTiff", dtype="uint8", count=1, crs=crs, transform=transform)
    with rasterio.open(path, "w", width=classes.shape[1], height=classes.shape[0], **profile) as d:
        d.write(classes.astype(np.uint8), 1)
    return footprints_from_class_raster(path)


@pytest.fixture(scope="module")
def delft(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    from rasterio.windows import Window

    from pipeline.grid import WorkingGrid
    from pipeline.pointcloud.params import PointCloudParams
    from pipeline.pointcloud.rasterise import rasterise_window
    from pipeline.pointcloud.reader import scan_point_clouds

    folder = shared_data / "delft"
    survey = scan_point_clouds(sorted(folder.glob("*.laz")), crs_override="EPSG:7415")
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, 0.5)
    r = rasterise_window(
        survey, grid, Window(0, 0, grid.width, grid.height), params=PointCloudParams()
    )
    ndsm = (r.dsm - r.dtm).astype(np.float32)
    crs = grid.crs if isinstance(grid.crs, str) else str(grid.crs)
    rasters = {"ndsm": ndsm, "dsm": r.dsm.astype(np.float32)}
    card, gdf, prob = _segment(rasters, grid.transform, crs)
    truth, mask, tt = _class6_truth(r.classes, grid.transform, crs, tmp_path_factory.mktemp("d"))
    return {
        "rasters": rasters,
        "transform": grid.transform,
        "crs": crs,
        "card": card,
        "gdf": gdf,
        "prob": prob,
        "truth": truth,
        "truth_mask": (mask, tt),
        "valid": (np.isfinite(ndsm), grid.transform),
        "bgt": folder / "bgt_pand.sqlite",
    }


def test_delft_without_imagery_falls_back_and_finds_large_buildings(delft: dict) -> None:
    from pipeline.evaluation import evaluate

    assert delft["card"].name in ("ndsm-rule", "building-ndsm-unet8")  # no imagery: fallback
    gdf = delft["gdf"]
    assert gdf["id"].is_unique and (gdf["area_m2"] >= 15.0).all()
    rep = evaluate(gdf, delft["truth"], truth_mask=delft["truth_mask"], valid=delft["valid"])
    # every class-6 building over 50 m2 is detected (measured 26/26); pixel IoU measured 0.88
    # (0.79 with the mean-stencil roughness on the upsampled grid, which ate walls and steps)
    assert rep.large.n >= 20 and rep.large.detected == rep.large.n, rep.large
    assert rep.pixel.iou >= 0.85, rep.pixel


def test_delft_ids_are_stable_on_rerun(delft: dict) -> None:
    _, again, _ = _segment(delft["rasters"], delft["transform"], delft["crs"])
    assert sorted(again["id"]) == sorted(delft["gdf"]["id"])


@pytest.mark.xfail(
    strict=True, reason="issue target object F1 >= 0.90 vs class 6 not met (0.62; 0.82 >= 15 m2)"
)
def test_delft_object_f1_target_class6(delft: dict) -> None:
    from pipeline.evaluation import evaluate

    rep = evaluate(
        delft["gdf"], delft["truth"], truth_mask=delft["truth_mask"], valid=delft["valid"]
    )
    assert rep.objects.f1 >= 0.90


def _bgt_scores(delft: dict, gdf):  # noqa: ANN001, ANN202
    """Object scores vs the BGT building parts, only where BGT maps buildings (+ 2 m)."""
    import geopandas as gpd
    import shapely
    from rasterio.features import rasterize

    from pipeline.evaluation import evaluate

    bgt = gpd.read_file(delft["bgt"])
    mask, transform = delft["valid"]
    cov = shapely.union_all(bgt.geometry.values).buffer(2.0)
    inside = rasterize([(cov, 1)], out_shape=mask.shape, transform=transform).astype(bool)
    return evaluate(gdf, bgt, valid=(mask & inside, transform), gsd_m=0.5)


def test_delft_step_split_separates_bgt_building_parts(delft: dict) -> None:
    """Terraced houses (BGT parts) separated on nDSM steps: F1 vs BGT 0.05 -> 0.21 measured."""
    from pipeline.segmentation import SegmentParams, load_model
    from pipeline.segmentation.tiles import segment_arrays

    card, session = load_model("ndsm-rule")
    params = SegmentParams(split_step_rule_m=0.5)
    split, _ = segment_arrays(
        delft["rasters"],
        delft["transform"],
        delft["crs"],
        card=card,
        session=session,
        params=params,
    )
    whole = _bgt_scores(delft, delft["gdf"]).objects
    parts = _bgt_scores(delft, split).objects
    assert parts.n_predicted > 2 * whole.n_predicted
    assert parts.f1 >= whole.f1 + 0.1, (whole, parts)


@pytest.mark.xfail(strict=True, reason="issue target object F1 >= 0.90 vs BGT parts not met")
def test_delft_object_f1_target_bgt(delft: dict) -> None:
    assert _bgt_scores(delft, delft["gdf"]).objects.f1 >= 0.90


@pytest.fixture(scope="module")
def montpellier(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    import rasterio
    from rasterio.warp import Resampling, reproject

    from pipeline.pointcloud.accuracy import _rasterise_aligned
    from pipeline.pointcloud.params import PointCloudParams
    from pipeline.pointcloud.reader import scan_point_clouds

    folder = shared_data / "montpellier"
    with rasterio.open(folder / "reference" / f"dsm_{MONTPELLIER_TILE}_50cm.tif") as ref:
        transform, shape, crs = ref.transform, ref.shape, ref.crs.to_wkt()
    survey = scan_point_clouds(sorted(folder.glob("*.laz")), crs_override=None)
    r = _rasterise_aligned(survey, transform, shape, crs, PointCloudParams())
    rgb = np.zeros((3, *shape), np.float32)
    with rasterio.open(folder / f"ortho_rgb_{MONTPELLIER_TILE}_20cm.tif") as src:
        for b in range(3):  # nodata 255 (BD ORTHO); areas average onto the 0.5 m grid
            reproject(
                src.read(b + 1).astype(np.float32),
                rgb[b],
                src_transform=src.transform,
                src_crs=crs,  # a non-authority WKT equivalent to Lambert-93
                src_nodata=255,
                dst_transform=transform,
                dst_crs=crs,
                dst_nodata=np.nan,
                resampling=Resampling.average,
            )
    ok = np.isfinite(rgb).all(0)
    ortho = np.zeros((4, *shape), np.uint8)
    ortho[:3] = np.nan_to_num(rgb, nan=0).round().clip(0, 255).astype(np.uint8)
    ortho[3] = np.where(ok, 255, 0)
    ndsm = (r.dsm - r.dtm).astype(np.float32)
    rasters = {"ortho": ortho, "ndsm": ndsm, "dsm": r.dsm.astype(np.float32)}
    card, gdf, _ = _segment(rasters, transform, crs)
    truth, mask, tt = _class6_truth(r.classes, transform, crs, tmp_path_factory.mktemp("m"))
    return {
        "rasters": rasters,
        "transform": transform,
        "crs": crs,
        "card": card,
        "gdf": gdf,
        "truth": truth,
        "truth_mask": (mask, tt),
        "valid": (np.isfinite(ndsm), transform),
    }


def test_montpellier_rgb_path_finds_every_building_over_50m2(montpellier: dict) -> None:
    from pipeline.evaluation import evaluate

    assert montpellier["card"].name == "building-rgbn-unet8"  # imagery present: RGB + nDSM
    m = montpellier
    rep = evaluate(m["gdf"], m["truth"], truth_mask=m["truth_mask"], valid=m["valid"])
    assert rep.large.n >= 1 and rep.large.detected == rep.large.n, rep.large  # issue target


def test_montpellier_rgb_path_roughness_gate_removes_tree_crowns(montpellier: dict) -> None:
    """The RGB model calls real tree crowns buildings; the fused roughness gate, on the 0.5 m
    nDSM samples, removes most of them: pixel IoU measured 0.66-0.67 (0.475 without the gate)."""
    from pipeline.evaluation import evaluate

    m = montpellier
    rep = evaluate(m["gdf"], m["truth"], truth_mask=m["truth_mask"], valid=m["valid"])
    assert rep.pixel.iou >= 0.62 and rep.pixel.recall >= 0.95, rep.pixel


def test_montpellier_workflow_with_nir_meets_the_pixel_iou_target(
    shared_data: Path, tmp_path: Path
) -> None:
    """The issue target (pixel IoU >= 0.85, RGB + nDSM path) through the real workflow:
    ingest of the LAZ tiles, the RGB orthophoto and the colour-infrared one of the same
    flight (``inputs.nir``), then segment. The NDVI gate removes the tree crowns that the
    RGB model and the roughness gate keep: measured 0.912 (0.670 without ``nir``)."""
    import geopandas as gpd
    import rasterio

    from pipeline.evaluation import evaluate, footprints_from_class_raster
    from pipeline.runner import RunOptions, run_workflow

    workflow = Path(__file__).parents[1] / "workflows" / "montpellier.yaml"
    res = run_workflow(workflow, RunOptions(out=tmp_path, workers=1, stages="ingest,tile,segment"))
    assert "nir" in res.manifest.artifacts
    gdf = gpd.read_file(res.out_dir / res.manifest.artifacts["buildings"])
    truth, mask, tt = footprints_from_class_raster(res.out_dir / "rasters" / "classes.tif")
    with rasterio.open(res.out_dir / "rasters" / "ndsm.tif") as src:
        valid = (src.read_masks(1) > 0, src.transform)
    rep = evaluate(gdf, truth, truth_mask=(mask, tt), valid=valid)
    assert rep.pixel.iou >= 0.85, rep.pixel  # issue target
    assert rep.large.n >= 1 and rep.large.detected == rep.large.n, rep.large


@pytest.mark.xfail(strict=True, reason="issue target object F1 >= 0.90 not met (0.14, rule)")
def test_montpellier_ndsm_path_object_f1_target(montpellier: dict) -> None:
    from pipeline.evaluation import evaluate
    from pipeline.segmentation import load_model
    from pipeline.segmentation.tiles import segment_arrays

    m = montpellier
    rasters = {k: v for k, v in m["rasters"].items() if k not in ("ortho", "nir")}
    card, session = load_model("ndsm-rule")
    gdf, _ = segment_arrays(rasters, m["transform"], m["crs"], card=card, session=session)
    rep = evaluate(gdf, m["truth"], truth_mask=m["truth_mask"], valid=m["valid"])
    assert rep.objects.f1 >= 0.90
