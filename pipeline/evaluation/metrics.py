"""Footprint accuracy: pixel IoU, object matches at IoU >= 0.5, boundary and height errors.

All geometry is in one projected CRS (metres); the truth is reprojected to the prediction's.
"""

from __future__ import annotations

from pathlib import Path

import geopandas as gpd
import numpy as np
import rasterio
import rasterio.features
import shapely
from affine import Affine

from pipeline.evaluation.report import (
    BoundaryMetrics,
    EvalReport,
    HeightMetrics,
    LargeBuildings,
    ObjectMetrics,
    PixelMetrics,
)
from pipeline.evaluation.truth import footprints_from_class_raster, is_raster, read_footprints
from pipeline.io.atomic import write_bytes_atomic


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b else 0.0


def match_footprints(
    pred: np.ndarray, truth: np.ndarray, *, iou_threshold: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one matches (greedy by IoU) of polygon arrays; returns (i_pred, i_truth, iou)."""
    if len(pred) == 0 or len(truth) == 0:
        e = np.array([], dtype=np.int64)
        return e, e, np.array([])
    tree = shapely.STRtree(truth)
    ip, it = tree.query(pred, predicate="intersects")
    inter = shapely.area(shapely.intersection(pred[ip], truth[it]))
    union = shapely.area(pred[ip]) + shapely.area(truth[it]) - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    ok = iou >= iou_threshold
    ip, it, iou = ip[ok], it[ok], iou[ok]
    order = np.argsort(-iou, kind="stable")
    used_p: set[int] = set()
    used_t: set[int] = set()
    keep = []
    for k in order:  # at IoU >= 0.5 conflicts are rare; the loop is over candidate pairs only
        if ip[k] in used_p or it[k] in used_t:
            continue
        used_p.add(int(ip[k]))
        used_t.add(int(it[k]))
        keep.append(k)
    keep = np.array(keep, dtype=np.int64)
    return ip[keep], it[keep], iou[keep]


def boundary_distances(
    pred: np.ndarray, truth: np.ndarray, *, spacing_m: float = 0.25
) -> np.ndarray:
    """Distances (m) from points every ``spacing_m`` on each outline to the partner's outline.

    Symmetric: samples of the predicted boundary against the truth boundary and vice versa.
    """
    out = []
    for a, b in ((pred, truth), (truth, pred)):
        if len(a) == 0:
            continue
        bound_a = shapely.boundary(a)
        seg = shapely.segmentize(bound_a, spacing_m)
        pts, idx = shapely.get_coordinates(seg, return_index=True)
        d = shapely.distance(shapely.points(pts), shapely.boundary(b)[idx])
        out.append(d)
    return np.concatenate(out) if out else np.array([])


def _rasterise(geoms: np.ndarray, shape: tuple[int, ...], transform: Affine) -> np.ndarray:
    """Bool mask of the cells whose centre lies in any of ``geoms``."""
    if not len(geoms):
        return np.zeros(shape, bool)
    return rasterio.features.rasterize(
        ((g, 1) for g in geoms), out_shape=shape, transform=transform, dtype="uint8"
    ).astype(bool)


def pixel_scores(
    pred: np.ndarray, truth_mask: np.ndarray, transform: Affine, valid: np.ndarray | None
) -> PixelMetrics:
    """Pixel IoU of predicted polygons rasterised on the grid of ``truth_mask``."""
    shape = truth_mask.shape
    pm = _rasterise(pred, shape, transform)
    tm = truth_mask
    if valid is not None:
        pm, tm = pm & valid, tm & valid
    tp = int((pm & tm).sum())
    fp = int((pm & ~tm).sum())
    fn = int((~pm & tm).sum())
    return PixelMetrics(
        gsd_m=float(transform.a),
        iou=_ratio(tp, tp + fp + fn),
        precision=_ratio(tp, tp + fp),
        recall=_ratio(tp, tp + fn),
        n_pixels=int(valid.sum()) if valid is not None else int(np.prod(shape)),
    )


def _grid(bounds: tuple[float, float, float, float], gsd_m: float) -> tuple[Affine, tuple]:
    left, bottom, right, top = bounds
    w = max(1, int(np.ceil((right - left) / gsd_m)))
    h = max(1, int(np.ceil((top - bottom) / gsd_m)))
    return Affine(gsd_m, 0, left, 0, -gsd_m, top), (h, w)


def evaluate(
    predicted: gpd.GeoDataFrame,
    truth: gpd.GeoDataFrame,
    *,
    truth_mask: tuple[np.ndarray, Affine] | None = None,
    valid: tuple[np.ndarray, Affine] | None = None,
    gsd_m: float = 0.1,
    iou_threshold: float = 0.5,
    min_large_m2: float = 50.0,
    min_valid_fraction: float = 0.5,
    min_area_m2: float = 0.0,
    names: tuple[str, str] = ("predicted", "truth"),
) -> EvalReport:
    """Evaluate predicted footprints against truth footprints (reprojected to the predicted CRS).

    Parameters
    ----------
    truth_mask:
        Optional (bool raster, transform) truth for pixel IoU (a class raster); otherwise the
        truth polygons are rasterised on a ``gsd_m`` grid.
    valid:
        Optional (bool raster, transform) of where the survey has data; buildings less than
        ``min_valid_fraction`` inside it are left out of both sides, pixels outside it ignored.
    min_area_m2:
        Object scores ignore footprints smaller than this on both sides (pixel scores do not).
    """
    notes: list[str] = []
    crs = predicted.crs or truth.crs
    if truth.crs is not None and crs is not None and truth.crs != crs:
        truth = truth.to_crs(crs)
    if valid is not None:
        area = _valid_polygon(*valid)
        kp = _inside(predicted, area, min_valid_fraction)
        kt = _inside(truth, area, min_valid_fraction)
        if (~kt).any():
            notes.append(f"{int((~kt).sum())} truth buildings outside the valid area left out")
        predicted, truth = predicted[kp], truth[kt]
    pixel_pred = np.asarray(predicted.geometry.values, dtype=object)
    pixel_truth = np.asarray(truth.geometry.values, dtype=object)
    if min_area_m2 > 0:
        kp, kt = shapely.area(pixel_pred) >= min_area_m2, shapely.area(pixel_truth) >= min_area_m2
        notes.append(
            f"objects below {min_area_m2} m2 ignored: {int((~kt).sum())} truth, "
            f"{int((~kp).sum())} predicted"
        )
        predicted, truth = predicted[kp], truth[kt]
    pred_g = np.asarray(predicted.geometry.values, dtype=object)
    truth_g = np.asarray(truth.geometry.values, dtype=object)
    ip, it, iou = match_footprints(pred_g, truth_g, iou_threshold=iou_threshold)
    return EvalReport(
        predicted=names[0],
        truth=names[1],
        crs=str(crs.to_string()) if crs is not None else None,
        pixel=_pixel_metrics(pixel_pred, pixel_truth, truth_mask, valid, gsd_m),
        objects=_object_metrics(len(pred_g), len(truth_g), iou, iou_threshold),
        boundary=_boundary_metrics(pred_g[ip], truth_g[it]),
        large=_large_buildings(pred_g, truth, it, min_large_m2),
        heights=_height_metrics(predicted, truth, ip, it),
        notes=notes,
    )


def _valid_polygon(mask: np.ndarray, transform: Affine) -> shapely.Geometry:
    """The valid area (bool raster) as one (multi)polygon in the raster's CRS."""
    shapes = rasterio.features.shapes(
        mask.astype(np.uint8), mask=mask, connectivity=8, transform=transform
    )
    return shapely.union_all([shapely.geometry.shape(g) for g, _ in shapes])


def _inside(
    footprints: gpd.GeoDataFrame, area: shapely.Geometry, min_fraction: float
) -> np.ndarray:
    """Which footprints lie at least ``min_fraction`` inside ``area``."""
    g = np.asarray(footprints.geometry.values, dtype=object)
    if len(g) == 0:
        return np.zeros(0, bool)
    return shapely.area(shapely.intersection(g, area)) >= min_fraction * shapely.area(g)


def _object_metrics(
    n_predicted: int, n_truth: int, iou: np.ndarray, iou_threshold: float
) -> ObjectMetrics:
    """Object counts and scores from the one-to-one matches' IoUs."""
    tp = len(iou)
    prec, rec = _ratio(tp, n_predicted), _ratio(tp, n_truth)
    return ObjectMetrics(
        iou_threshold=iou_threshold,
        n_truth=n_truth,
        n_predicted=n_predicted,
        true_positives=tp,
        false_positives=n_predicted - tp,
        false_negatives=n_truth - tp,
        precision=prec,
        recall=rec,
        f1=_ratio(2 * prec * rec, prec + rec),
        mean_matched_iou=float(iou.mean()) if tp else None,
    )


def _boundary_metrics(pred: np.ndarray, truth: np.ndarray) -> BoundaryMetrics:
    """Outline distances of matched pairs (metres)."""
    d = boundary_distances(pred, truth)
    return BoundaryMetrics(
        spacing_m=0.25,
        n_samples=int(d.size),
        median_m=float(np.median(d)) if d.size else None,
        mean_m=float(d.mean()) if d.size else None,
        p90_m=float(np.percentile(d, 90)) if d.size else None,
    )


def _pixel_metrics(
    pred: np.ndarray,
    truth: np.ndarray,
    truth_mask: tuple[np.ndarray, Affine] | None,
    valid: tuple[np.ndarray, Affine] | None,
    gsd_m: float,
) -> PixelMetrics:
    """Pixel scores against the truth raster, or the truth polygons rasterised on the valid
    area's grid (when it has ``gsd_m`` cells) or a ``gsd_m`` grid around both sides."""
    if truth_mask is not None:
        tmask, tt = truth_mask
        vm = None
        if valid is not None and valid[0].shape == tmask.shape and valid[1] == tt:
            vm = valid[0]
        return pixel_scores(pred, tmask, tt, vm)
    if valid is not None and abs(valid[1].a - gsd_m) < 1e-9:
        tt, shape = valid[1], valid[0].shape
        vm = valid[0]
    else:
        allg = np.concatenate([pred, truth])
        bounds = tuple(shapely.total_bounds(allg)) if len(allg) else (0, 0, 1, 1)
        tt, shape = _grid(bounds, gsd_m)
        vm = None
    return pixel_scores(pred, _rasterise(truth, shape, tt), tt, vm)


def _large_buildings(
    pred: np.ndarray, truth: gpd.GeoDataFrame, it: np.ndarray, min_large_m2: float
) -> LargeBuildings:
    """Truth buildings of at least ``min_large_m2``: matched (index ``it``) and detected
    (half covered by the predictions)."""
    truth_g = np.asarray(truth.geometry.values, dtype=object)
    t_area = shapely.area(truth_g) if len(truth_g) else np.zeros(0)
    large = t_area >= min_large_m2
    matched = np.zeros(len(truth_g), bool)
    matched[it] = True
    detected = np.zeros(len(truth_g), bool)
    if len(pred) and len(truth_g):
        cover = shapely.area(shapely.intersection(truth_g, shapely.union_all(pred)))
        detected = cover >= 0.5 * t_area
    ids = (
        truth["id"].astype(str).to_numpy()
        if "id" in truth.columns
        else np.array([str(i) for i in range(len(truth_g))])
    )
    return LargeBuildings(
        min_area_m2=min_large_m2,
        n=int(large.sum()),
        matched=int((large & matched).sum()),
        detected=int((large & detected).sum()),
        missed_ids=[str(x) for x in ids[large & ~detected]][:50],
    )


def _height_metrics(
    predicted: gpd.GeoDataFrame, truth: gpd.GeoDataFrame, ip: np.ndarray, it: np.ndarray
) -> HeightMetrics | None:
    """Height errors (metres, predicted minus truth) of the matched pairs, when both sides
    have heights."""
    if "height" not in truth.columns or "height" not in predicted.columns or not len(ip):
        return None
    hp = predicted["height"].to_numpy(dtype=float)[ip]
    ht = truth["height"].to_numpy(dtype=float)[it]
    ok = np.isfinite(hp) & np.isfinite(ht)
    e = hp[ok] - ht[ok]
    return HeightMetrics(
        n=int(ok.sum()),
        median_abs_m=float(np.median(np.abs(e))) if e.size else None,
        rmse_m=float(np.sqrt(np.mean(e**2))) if e.size else None,
        bias_m=float(np.median(e)) if e.size else None,
    )


def _valid_area(ndsm_path: Path) -> tuple[np.ndarray, Affine] | None:
    if not ndsm_path.exists():
        return None
    with rasterio.open(ndsm_path) as src:
        return src.read_masks(1) > 0, src.transform


def evaluate_output(
    out: str | Path,
    truth: str | Path,
    *,
    predicted: str | Path | None = None,
    building_class: int = 6,
    gsd_m: float = 0.1,
    iou_threshold: float = 0.5,
    min_area_m2: float = 0.0,
) -> EvalReport:
    """``twin eval OUT --truth FILE``: score ``OUT/buildings.gpkg`` against ``truth``.

    ``truth`` is footprints (GeoJSON, GPKG, any OGR source) or a class raster (building =
    ``building_class``, default ASPRS 6). The valid area is where ``OUT/rasters/ndsm.tif`` has
    data (when present).
    """
    out = Path(out)
    pred_path = Path(predicted) if predicted else out / "buildings.gpkg"
    pred = read_footprints(pred_path, layer=None)
    valid = _valid_area(out / "rasters" / "ndsm.tif")
    names = (str(pred_path), str(truth))
    if is_raster(truth):
        tg, tmask, tt = footprints_from_class_raster(truth, building_class=building_class)
        if valid is not None and valid[0].shape != tmask.shape:
            valid = None
        return evaluate(
            pred,
            tg,
            truth_mask=(tmask, tt),
            valid=valid,
            iou_threshold=iou_threshold,
            names=names,
        )
    tg = read_footprints(truth)
    return evaluate(
        pred,
        tg,
        valid=valid,
        gsd_m=gsd_m,
        iou_threshold=iou_threshold,
        min_area_m2=min_area_m2,
        names=names,
    )


def write_report(report: EvalReport, path: str | Path) -> Path:
    """Write the report as JSON, atomically."""
    p = Path(path)
    write_bytes_atomic(p, (report.model_dump_json(indent=2) + "\n").encode())
    return p
