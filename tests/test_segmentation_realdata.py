"""Building segmentation on the real surveys (issue 4 targets), read from ``shared_data``.

Delft: AHN3 lidar without colour (the nDSM path; labels: class-6 points and BGT footprints).
Montpellier tile 77055_627760: BD ORTHO RGB and IRC + LiDAR HD (the RGB + nDSM path; labels:
class 6). Delft's rasters are made here from the LAZ files at 0.5 m with the point-cloud stage's
functions; Montpellier's by ``twin workflow montpellier`` (ingest, tile, segment).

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
    rasters = {
        "ndsm": ndsm,
        "dsm": r.dsm.astype(np.float32),
        "multi_return": r.multi_return_share,
        "plane_residual": r.plane_residual,
    }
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
def montpellier(shared_workflow, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``twin workflow montpellier`` through ingest, tile and segment (its LAZ tiles, the RGB
    orthophoto and the colour-infrared one as ``inputs.nir``), and its working-grid rasters."""
    import geopandas as gpd
    import rasterio

    from pipeline.evaluation import footprints_from_class_raster
    from pipeline.runner import RunOptions, run_workflow

    workflow = shared_workflow("montpellier")
    out = tmp_path_factory.mktemp("montpellier")
    res = run_workflow(workflow, RunOptions(out=out, workers=1, stages="ingest,tile,segment"))
    rasters = {}
    for role in ("ortho", "nir", "ndsm", "dsm", "multi_return", "plane_residual"):
        with rasterio.open(out / res.manifest.artifacts[role]) as src:
            rasters[role] = src.read() if role in ("ortho", "nir") else src.read(1)
            transform, crs = src.transform, src.crs.to_wkt()
    truth, mask, tt = footprints_from_class_raster(out / "rasters" / "classes.tif")
    return {
        "manifest": res.manifest,
        "rasters": rasters,
        "transform": transform,
        "crs": crs,
        "gdf": gpd.read_file(out / res.manifest.artifacts["buildings"]),
        "truth": truth,
        "truth_mask": (mask, tt),
        "valid": (rasters["ndsm"] != -9999.0, transform),
    }


def _montpellier_eval(m: dict, drop: tuple[str, ...], model: str | None = None):  # noqa: ANN202
    """Segment the workflow's rasters without the layers ``drop`` (default model selection)."""
    from pipeline.evaluation import evaluate
    from pipeline.segmentation import load_model

    rasters = {k: v for k, v in m["rasters"].items() if k not in drop}
    if model is None:
        card, gdf, _ = _segment(rasters, m["transform"], m["crs"])
    else:
        from pipeline.segmentation.tiles import segment_arrays

        card, session = load_model(model)
        gdf, _ = segment_arrays(rasters, m["transform"], m["crs"], card=card, session=session)
    rep = evaluate(gdf, m["truth"], truth_mask=m["truth_mask"], valid=m["valid"])
    return card, rep


def test_montpellier_workflow_meets_the_pixel_iou_target(montpellier: dict) -> None:
    """The issue target (pixel IoU >= 0.85, RGB + nDSM path) through the real workflow. The
    NDVI gate (near infrared of the same flight), the lidar's split-pulse gate and the
    planar-roof test remove the tree crowns that the RGB model and the roughness gate keep:
    measured 0.896."""
    from pipeline.evaluation import evaluate

    m = montpellier
    assert {"nir", "multi_return", "plane_residual"} <= set(m["manifest"].artifacts)
    segment = next(s for s in m["manifest"].stages if s.name == "segment")
    # the run summary says which cues the survey's layers switched on
    assert segment.summary["layer_gates"] == "ndvi, split-pulse, planar-roof"
    assert (m["gdf"].source == "building-rgbn-unet8/1.2.0").all()  # imagery: RGB + nDSM
    rep = evaluate(m["gdf"], m["truth"], truth_mask=m["truth_mask"], valid=m["valid"])
    assert rep.pixel.iou >= 0.85, rep.pixel  # issue target
    assert rep.large.n >= 1 and rep.large.detected == rep.large.n, rep.large  # issue target


def test_montpellier_each_vegetation_gate_removes_tree_crowns(montpellier: dict) -> None:
    """Fused RGB + nDSM pixel IoU by the vegetation cues present, measured: roughness gate only
    0.670 (0.475 without it), + split-pulse share 0.839, + planar-roof test 0.873, + NDVI only
    0.912."""
    m = montpellier
    _, rough_only = _montpellier_eval(m, ("nir", "multi_return", "plane_residual"))
    _, with_returns = _montpellier_eval(m, ("nir", "plane_residual"))
    _, with_planar = _montpellier_eval(m, ("nir",))
    _, with_ndvi = _montpellier_eval(m, ("multi_return", "plane_residual"))
    assert rough_only.pixel.iou >= 0.62 and rough_only.pixel.recall >= 0.95, rough_only.pixel
    assert with_returns.pixel.iou >= 0.82, with_returns.pixel
    assert with_planar.pixel.iou >= 0.86, with_planar.pixel  # without NIR, above the target
    assert with_ndvi.pixel.iou >= 0.88, with_ndvi.pixel
    for rep in (rough_only, with_returns, with_planar, with_ndvi):
        assert rep.large.detected == rep.large.n >= 1, rep.large


def test_montpellier_ndsm_path_split_pulse_gate_removes_tree_crowns(montpellier: dict) -> None:
    """The nDSM rule (no imagery): the split-pulse gate takes pixel IoU 0.606 -> 0.808 and the
    tree-crown false positives 9 -> 2, the planar-roof test then 0.875 and 0 (measured); every
    building > 50 m2 is still found."""
    m = montpellier
    lidar_only = ("ortho", "nir")
    _, without = _montpellier_eval(m, (*lidar_only, "multi_return", "plane_residual"), "ndsm-rule")
    _, with_returns = _montpellier_eval(m, (*lidar_only, "plane_residual"), "ndsm-rule")
    _, with_planar = _montpellier_eval(m, lidar_only, "ndsm-rule")
    assert with_returns.pixel.iou >= 0.78 and without.pixel.iou < 0.65, (with_returns, without)
    assert with_returns.objects.n_predicted < without.objects.n_predicted
    assert with_planar.pixel.iou >= 0.85, with_planar.pixel
    assert with_planar.objects.precision == 1.0, with_planar.objects  # no crown left
    for rep in (with_returns, with_planar):
        assert rep.large.detected == rep.large.n >= 1, rep.large


@pytest.mark.xfail(strict=True, reason="issue target object F1 >= 0.90 not met (0.40, rule)")
def test_montpellier_ndsm_path_object_f1_target(montpellier: dict) -> None:
    _, rep = _montpellier_eval(montpellier, ("ortho", "nir"), "ndsm-rule")
    assert rep.objects.f1 >= 0.90
