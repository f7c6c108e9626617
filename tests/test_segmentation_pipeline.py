"""End to end on a small synthetic survey (test seed, never used in training): the bundled
model, fusion, footprints, seams across tiles and stable ids."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pytest

from pipeline.evaluation import evaluate
from pipeline.sample import generate_sample
from pipeline.segmentation import SegmentParams, footprints_from_mask, load_model, segment_window
from pipeline.segmentation.tiles import segment_arrays
from pipeline.segmentation.train.data import read_survey


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    d = tmp_path_factory.mktemp("seg") / "s3"
    generate_sample(d, seed=3, extent_m=90.0, gsd_m=0.1)
    rasters, transform, crs = read_survey(d)
    truth = gpd.read_file(d / "truth" / "buildings.geojson")
    return rasters, transform, crs, truth


def test_window_outputs(survey) -> None:  # noqa: ANN001
    rasters, transform, crs, _ = survey
    card, session = load_model()
    prob, labels = segment_window(rasters, transform, card=card, session=session)
    assert prob.shape == labels.shape == rasters["ndsm"].shape
    assert prob.dtype == np.float32 and labels.dtype == np.int32
    assert np.nanmin(prob) >= 0 and np.nanmax(prob) <= 1 and labels.max() > 0
    gdf = footprints_from_mask(
        labels, prob, rasters["ndsm"], transform, source=card.source, crs=crs
    )
    assert list(gdf.columns) == ["id", "area_m2", "confidence", "source", "geometry"]
    assert gdf.id.is_unique and (gdf.confidence > 0.5).all()
    assert (gdf.source == card.source).all() and gdf.crs is not None


# the default and the opt-in 0.35 m model (docs/segmentation.md, "Model GSD")
MODELS = ["building-rgbn-unet8", "building-rgbn-unet8-35cm"]


@pytest.mark.parametrize("model", MODELS)
def test_accuracy_on_unseen_seed(survey, model: str) -> None:  # noqa: ANN001
    rasters, transform, crs, truth = survey
    card, session = load_model(model)
    gdf, _ = segment_arrays(rasters, transform, crs, card=card, session=session)
    rep = evaluate(gdf, truth, gsd_m=0.1)
    # small survey (few buildings): looser than the targets, which bench/ measures
    assert rep.pixel.iou >= 0.9
    assert rep.objects.f1 >= 0.8
    assert rep.boundary.median_m is not None and rep.boundary.median_m <= 0.3


@pytest.mark.parametrize("model", MODELS)
def test_seams_and_stable_ids(survey, model: str) -> None:  # noqa: ANN001
    rasters, transform, crs, _ = survey
    card, session = load_model(model)
    whole, _ = segment_arrays(
        rasters, transform, crs, card=card, session=session, tile_size_m=200.0
    )
    tiled, _ = segment_arrays(
        rasters, transform, crs, card=card, session=session, tile_size_m=30.0, overlap_m=32.0
    )
    # every building once, as one polygon, with the same id whatever the tiling
    assert tiled.id.is_unique
    assert sorted(tiled.id) == sorted(whole.id)
    a = whole.set_index("id").geometry
    b = tiled.set_index("id").geometry.loc[a.index]
    assert (a.symmetric_difference(b).area < 0.05 * a.area).all()


def test_rule_runs_without_imagery(survey) -> None:  # noqa: ANN001
    rasters, transform, crs, truth = survey
    card, session = load_model("ndsm-rule")
    lidar = {"ndsm": rasters["ndsm"], "dsm": rasters["dsm"]}
    gdf, prob = segment_arrays(lidar, transform, crs, card=card, session=session)
    assert (gdf.source == "ndsm-rule/1.0.0").all()
    rep = evaluate(gdf, truth, gsd_m=0.1)
    # Every building is found (measured 3/3). The sample's tree crowns are smooth domes, as in
    # a photogrammetric DSM, and pass the roughness gate, which is made for lidar crowns
    # (rough: tests/test_segmentation_fusion.py); without imagery nothing else removes them
    # (measured precision 0.375, pixel IoU 0.49; docs/segmentation.md, Fusion).
    assert rep.objects.recall == 1.0


def test_nodata_is_respected(survey) -> None:  # noqa: ANN001
    rasters, transform, _, _ = survey
    card, session = load_model()
    r = {k: v.copy() for k, v in rasters.items()}
    r["ortho"][3, :, :300] = 0  # no imagery in the left 30 m
    r["ndsm"][:200] = -9999
    prob, labels = segment_window(r, transform, card=card, session=session, params=SegmentParams())
    assert np.isnan(prob[:, :300]).all() and np.isnan(prob[:200]).all()
    assert (labels[:, :300] == 0).all() and (labels[:200] == 0).all()
    ok = (rasters["ortho"][3] > 0) & (rasters["ndsm"] != -9999)
    ok[:, :300] = ok[:200] = False
    assert ok.sum() > 100_000 and np.isfinite(prob[ok]).all()
