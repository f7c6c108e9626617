"""Accuracy of building segmentation: synthetic test seeds and the real surveys.

    python bench/segment_accuracy.py synthetic [--seeds 1,2,3,4,5] [--model M] [--modes ...]
    python bench/segment_accuracy.py real --mtp /tmp/mtp --delft /tmp/delft
    python bench/segment_accuracy.py synthetic --lidar --model building-ndsm-unet8 --modes fused
    python bench/segment_accuracy.py real --lidar-models building-ndsm-unet8
    python bench/segment_accuracy.py real --explain   # what lies under each missed truth
    python bench/segment_accuracy.py ndvi   # Montpellier: pixel IoU by the NDVI gate's centre

``synthetic``: 400 m x 400 m at 0.1 m samples of seeds never used in training (training uses
1000+, validation 1900+), scored against truth/buildings.geojson.
``real``: working-grid rasters of ``twin run montpellier.yaml --out /tmp/mtp`` and
``twin run delft.yaml --out /tmp/delft`` (each written by ``twin workflow NAME``); labels
are the class-6 (building) cells of classes.tif, and for Delft also the BGT footprints
(bgt_pand.sqlite).
Each mode: ``fused`` (model x gates), ``model`` (model alone), ``rule`` (nDSM rule alone).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import rasterio
import shapely
from rasterio.features import rasterize

from pipeline.datasets import default_data_dir
from pipeline.evaluation import evaluate, footprints_from_class_raster, object_errors
from pipeline.sample import generate_sample
from pipeline.segmentation import SegmentParams, load_model
from pipeline.segmentation.tiles import segment_arrays
from pipeline.segmentation.train.data import read_survey


def _row(rep, name: str) -> dict:  # noqa: ANN001
    return {
        "case": name,
        "pixel_iou": round(rep.pixel.iou, 4),
        "f1": round(rep.objects.f1, 4),
        "precision": round(rep.objects.precision, 4),
        "recall": round(rep.objects.recall, 4),
        "n_pred": rep.objects.n_predicted,
        "n_truth": rep.objects.n_truth,
        "boundary_median_m": None
        if rep.boundary.median_m is None
        else round(rep.boundary.median_m, 3),
        "large_found": f"{rep.large.detected}/{rep.large.n}",
        "large_matched": f"{rep.large.matched}/{rep.large.n}",
    }


def synthetic(a: argparse.Namespace) -> list[dict]:
    rows = []
    for mode in a.modes.split(","):
        card, session = load_model("ndsm-rule" if mode == "rule" else a.model)
        params = SegmentParams(fusion=mode)
        per = []
        for s in [int(x) for x in a.seeds.split(",")]:
            d = a.cache / f"s{s}"
            if not (d / "dsm.tif").exists():
                generate_sample(d, seed=s, extent_m=400.0, gsd_m=0.1)
            r, t, crs = read_survey(d)
            if mode == "rule" or a.lidar:
                r = {"ndsm": r["ndsm"], "dsm": r["dsm"]}
            gdf, _ = segment_arrays(r, t, crs, card=card, session=session, params=params)
            rep = evaluate(gdf, gpd.read_file(d / "truth" / "buildings.geojson"), gsd_m=0.1)
            row = _row(rep, f"seed{s} {card.source} {mode}")
            per.append(row)
            print(json.dumps(row), flush=True)
        mean = {
            k: round(float(np.mean([p[k] for p in per])), 4)
            for k in ("pixel_iou", "f1", "precision", "recall", "boundary_median_m")
        }
        mean["case"] = f"MEAN {card.source} {mode}"
        print(json.dumps(mean), flush=True)
        rows += per + [mean]
    return rows


def _read_out(out: Path) -> tuple[dict, object, str]:
    r = {}
    for name in ("ortho", "nir", "ndsm", "dsm", "multi_return", "plane_residual"):
        p = out / "rasters" / f"{name}.tif"
        if p.exists():
            with rasterio.open(p) as src:  # imagery with its alpha band, as the stage reads it
                r[name] = src.read() if name in ("ortho", "nir") else src.read(1)
                t, crs = src.transform, src.crs.to_wkt()
    return r, t, crs


def bgt_valid(truth: gpd.GeoDataFrame, valid: tuple) -> tuple:
    """Valid area limited to the BGT-mapped blocks (BGT footprints + 2 m): the file maps only
    part of the survey's buildings, so elsewhere every detection would count as false."""
    mask, transform = valid
    cov = shapely.union_all(truth.geometry.values).buffer(2.0)
    inside = rasterize([(cov, 1)], out_shape=mask.shape, transform=transform).astype(bool)
    return mask & inside, transform


def _diagnose(  # noqa: ANN001
    gdf, truth, tmask: np.ndarray, tt, valid: tuple, classes: np.ndarray, mmu_m2: float
) -> dict:
    """Where the errors are: object F1 at the product's minimum mapping unit (objects below
    ``min_area_m2`` left out on both sides: the pipeline drops them by design, and class-6
    components that small are label fragments), unmatched objects by kind
    (:func:`object_errors`), and the lidar class under the false-positive pixels."""
    rep = evaluate(gdf, truth, truth_mask=(tmask, tt), valid=valid, min_area_m2=mmu_m2)
    keep = lambda g: np.asarray(g.geometry.values, dtype=object)  # noqa: E731
    err = object_errors(keep(gdf), keep(truth), min_area_m2=mmu_m2)
    pm = (
        rasterize([(g, 1) for g in gdf.geometry], out_shape=tmask.shape, transform=tt).astype(bool)
        if len(gdf)
        else np.zeros(tmask.shape, bool)
    )
    fp = pm & ~tmask & valid[0]
    cls, n = np.unique(classes[fp], return_counts=True)
    return {
        f"f1_mmu{mmu_m2:g}": round(rep.objects.f1, 4),
        f"n_mmu{mmu_m2:g}": f"{rep.objects.n_predicted}/{rep.objects.n_truth}",
        "fn_truth": {k: len(v) for k, v in err["truth"].items() if v},
        "fp_pred": {k: len(v) for k, v in err["predicted"].items() if v},
        "fp_px_by_class": {int(c): int(k) for c, k in zip(cls, n, strict=True)},
    }


def _explain_missed(  # noqa: ANN001
    gdf, truth, r: dict, t, prob: np.ndarray, mmu_m2: float
) -> list[dict]:
    """What lies under each truth object >= ``mmu_m2`` that predictions cover less than half:
    its area, nDSM quantiles, share of roof-plane seed cells (plane residual <= 5 cm, lidar
    only) and mean fused probability (working grid)."""
    preds = shapely.union_all(gdf.geometry.values) if len(gdf) else shapely.Polygon()
    rows = []
    for g in truth.geometry.values:
        if g.area < mmu_m2 or shapely.area(shapely.intersection(g, preds)) >= 0.5 * g.area:
            continue
        cells = rasterize([(g, 1)], out_shape=r["ndsm"].shape, transform=t).astype(bool)
        h = r["ndsm"][cells]
        h = h[np.isfinite(h) & (h > -9000)]
        row = {
            "area_m2": round(g.area, 1),
            "centroid": [round(v, 1) for v in shapely.get_coordinates(g.centroid)[0]],
            "ndsm_p10_p50_p90_m": np.round(np.percentile(h, [10, 50, 90]), 2).tolist()
            if h.size
            else None,
            "mean_probability": round(float(np.nanmean(prob[cells])), 2),
        }
        if "plane_residual" in r:
            res = r["plane_residual"][cells]
            res = res[np.isfinite(res) & (res > -9000)]
            row["plane_seed_share"] = round(float((res <= 0.05).mean()), 2) if res.size else None
        rows.append(row)
    return rows


def real(a: argparse.Namespace) -> list[dict]:
    rows = []
    cases = []
    if a.mtp and (a.mtp / "rasters" / "ndsm.tif").exists():
        cases.append(("montpellier", a.mtp, None))
    if a.delft and (a.delft / "rasters" / "ndsm.tif").exists():
        cases.append(("delft", a.delft, a.shared / "delft" / "bgt_pand.sqlite"))
    for name, out, vector_truth in cases:
        r, t, crs = _read_out(out)
        with rasterio.open(out / "rasters" / "ndsm.tif") as src:
            valid = (src.read_masks(1) > 0, src.transform)
        tg, tmask, tt = footprints_from_class_raster(out / "rasters" / "classes.tif")
        with rasterio.open(out / "rasters" / "classes.tif") as src:
            classes = src.read(1)
        modes = ["fused", "model", "rule"] if "ortho" in r else ["rule"]
        runs = [(m, "ndsm-rule" if m == "rule" else a.model, {}) for m in modes]
        runs += [("rule", "ndsm-rule", {"split_step_rule_m": 0.5})]  # building parts
        if "plane_residual" in r:  # what the planar-roof test changes, same rasters
            runs += [("rule", "ndsm-rule", {"planar_seed_max_m": None})]
        runs += [("fused", m, {}) for m in a.lidar_models.split(",") if m]
        for mode, model, extra in runs:
            card, session = load_model(model)
            lidar = mode == "rule" or model != a.model
            rr = r if not lidar else {k: v for k, v in r.items() if k not in ("ortho", "nir")}
            params = SegmentParams(fusion=mode, **extra)
            gdf, prob = segment_arrays(rr, t, crs, card=card, session=session, params=params)
            tag = f"{name} {card.source} {mode}" + "".join(f" {k}={v}" for k, v in extra.items())
            rep = evaluate(gdf, tg, truth_mask=(tmask, tt), valid=valid)
            rows.append(_row(rep, f"{tag} vs class-6"))
            rows[-1].update(_diagnose(gdf, tg, tmask, tt, valid, classes, params.min_area_m2))
            if a.explain and not extra:
                rows[-1]["missed_mmu"] = _explain_missed(gdf, tg, r, t, prob, params.min_area_m2)
            print(json.dumps(rows[-1]), flush=True)
            if vector_truth is not None:
                truth = gpd.read_file(vector_truth)
                rep = evaluate(gdf, truth, valid=bgt_valid(truth, valid), gsd_m=0.5)
                rows.append(_row(rep, f"{tag} vs BGT (where BGT maps buildings)"))
                print(json.dumps(rows[-1]), flush=True)
    return rows


def ndvi(a: argparse.Namespace) -> list[dict]:
    """Montpellier, default fused path: pixel IoU against class 6 by the NDVI gate's centre,
    without and with the lidar split-pulse gate.

    Reads the run of ``twin workflow montpellier`` (``--mtp``; its ``rasters/nir.tif`` is the
    colour-infrared image given as ``inputs.nir``) and segments it with ``ndvi_max`` None (no
    gate), -0.05 ... 0.3; also the NDVI percentiles of class-6 and class-5 cells.
    """
    from pipeline.segmentation.channels import ndvi as ndvi_index

    out = a.mtp
    r, t, crs = _read_out(out)
    if "nir" not in r:
        raise SystemExit(f"{out}/rasters/nir.tif missing: run `twin workflow montpellier` there")
    with rasterio.open(out / "rasters" / "ndsm.tif") as src:
        valid = (src.read_masks(1) > 0, src.transform)
    tg, tmask, tt = footprints_from_class_raster(out / "rasters" / "classes.tif")
    with rasterio.open(out / "rasters" / "classes.tif") as src:
        classes = src.read(1)
    ok = (r["nir"][1] > 0) & (r["ortho"][3] > 0)
    index = np.where(ok, ndvi_index(r["nir"][0], r["ortho"][0]), np.nan)
    row: dict = {
        f"ndvi_class{c}_p{'_p'.join(map(str, q))}": np.round(
            np.nanpercentile(index[classes == c], q), 3
        ).tolist()
        for c, q in ((6, (50, 90, 99)), (5, (1, 10, 50)))
    }
    card, session = load_model(a.model)
    # without the lidar split-pulse gate, then with it (the default, when the run has the layer)
    for split_pulse in (False, True):
        tag = "split_pulse_" if split_pulse else ""
        for x in (None, -0.05, 0.0, 0.05, 0.1, 0.2, 0.3):
            p = (
                SegmentParams(ndvi_max=x)
                if split_pulse
                else SegmentParams(ndvi_max=x, multi_return_max=None)
            )
            gdf, _ = segment_arrays(r, t, crs, card=card, session=session, params=p)
            rep = evaluate(gdf, tg, truth_mask=(tmask, tt), valid=valid)
            row[f"{tag}pixel_iou_ndvi_max_{x}"] = round(rep.pixel.iou, 3)
            row[f"{tag}large_found_ndvi_max_{x}"] = f"{rep.large.detected}/{rep.large.n}"
    print(json.dumps(row), flush=True)
    return [row]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["synthetic", "real", "ndvi"])
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--model", default="building-rgbn-unet8")
    ap.add_argument("--modes", default="fused,model,rule")
    ap.add_argument("--lidar", action="store_true", help="synthetic: drop the imagery")
    ap.add_argument(
        "--lidar-models", default="", help="real: also these nDSM-only models (comma list)"
    )
    ap.add_argument(
        "--explain",
        action="store_true",
        help="real: describe each missed truth object above the mapping unit",
    )
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-bench-segment/test"))
    ap.add_argument("--mtp", type=Path, default=Path("/tmp/mtp"))
    ap.add_argument("--delft", type=Path, default=Path("/tmp/delft"))
    ap.add_argument(
        "--shared", type=Path, default=default_data_dir(Path(__file__).resolve().parents[1])
    )
    a = ap.parse_args()
    {"synthetic": synthetic, "real": real, "ndvi": ndvi}[a.what](a)


if __name__ == "__main__":
    main()
