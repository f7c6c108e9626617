"""Building segmentation of one padded window: probability, instances, footprints.

The segment stage calls, per tile::

    card, session = load_model(name)                   # once per process (cached)
    prob, labels = segment_window(rasters, transform, card=card, session=session, params=p)
    gdf = footprints_from_mask(labels, prob, rasters["ndsm"], transform, params=p,
                               core_bounds=tile.core_bounds(grid), source=card.source, crs=crs)

and concatenates the per-tile frames: a footprint is kept only by the tile whose core contains
its representative point, so it comes out once, whole, when the padded margin is at least the
largest distance from a building's representative point to its outline (plus model context).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager

import cv2
import geopandas as gpd
import numpy as np
import onnxruntime as ort
import shapely
from affine import Affine

from pipeline.errors import UserInputError
from pipeline.segmentation.card import ModelCard
from pipeline.segmentation.channels import MissingChannelError, layers_from_rasters
from pipeline.segmentation.channels import build_channels as _build
from pipeline.segmentation.cleanup import clean_mask, label_instances, merge_similar_neighbours
from pipeline.segmentation.fusion import height_gate, model_grid_gates
from pipeline.segmentation.ids import building_ids
from pipeline.segmentation.infer import normalise, predict
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.resample import to_model_grid, to_window_grid
from pipeline.segmentation.session import load_model
from pipeline.segmentation.vectorise import outlines

COLUMNS = ["id", "area_m2", "confidence", "source", "geometry"]


def _derived_sources(name: str) -> tuple[str, ...]:
    return {"dsm_slope": ("ndsm",), "ndsm_rough": ("ndsm",), "exg": ("red", "green", "blue")}.get(
        name, (name,)
    )


def select_model(
    available: Iterable[str],
    model: str = "building-rgbn-unet8",
    *,
    params: SegmentParams | None = None,
) -> tuple[ModelCard, ort.InferenceSession | None]:
    """The model for a survey with layers ``available`` (``layers_from_rasters`` names).

    Falls back to ``params.fallback_model`` when the model needs a missing channel.

    Raises
    ------
    MissingChannelError
        A channel is missing and there is no (usable) fallback; names model, card and channel.
    """
    params = params or SegmentParams()
    have = set(available)
    card, session = load_model(model)
    missing = [c for c in card.channel_names if not set(_derived_sources(c)) <= have]
    if not missing:
        return card, session
    if params.fallback_model is None:
        from pipeline.segmentation.session import resolve_model

        raise MissingChannelError(
            missing[0], sorted(have), model=card.source, card=str(resolve_model(model)[1])
        )
    return select_model(
        have, params.fallback_model, params=params.model_copy(update={"fallback_model": None})
    )


@contextmanager
def _timed(profile: dict[str, float] | None, key: str) -> Iterator[None]:
    if profile is None:
        yield
        return
    t0 = time.perf_counter()
    try:
        yield
    finally:
        profile[key] = profile.get(key, 0.0) + time.perf_counter() - t0


def _refine_labels(
    labels_m: np.ndarray, prob_w: np.ndarray, threshold: float, shape: tuple[int, int]
) -> np.ndarray:
    """Window-grid labels: model-grid labels, with the boundary band re-thresholded at full res."""
    lab = labels_m.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    hi, lo = cv2.dilate(lab, k), cv2.erode(lab, k)
    rows, cols = shape
    near = cv2.INTER_NEAREST
    lab_w = cv2.resize(lab, (cols, rows), interpolation=near)
    hi_w = cv2.resize(hi, (cols, rows), interpolation=near)
    band_w = cv2.resize((hi != lo).astype(np.uint8), (cols, rows), interpolation=near).astype(bool)
    above = np.nan_to_num(prob_w, nan=0.0) >= threshold
    out = np.where(band_w, np.where(above, hi_w, 0.0), lab_w)
    return out.astype(np.int32)


def segment_window(
    rasters: Mapping[str, np.ndarray],
    transform: Affine,
    *,
    card: ModelCard,
    session: ort.InferenceSession | None,
    params: SegmentParams | None = None,
    card_path: str = "",
    profile: dict[str, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Building probability and instance labels of one padded window on the working grid.

    Parameters
    ----------
    rasters:
        Arrays of the window (see :mod:`pipeline.segmentation.channels`): ``ortho`` (4, H, W)
        RGBA uint8 (alpha 0 = nodata), ``ndsm`` (H, W) float32 metres (nodata -9999/NaN),
        optionally ``dsm``. ``ndsm`` is required.
    transform:
        Affine of the window in the working CRS (north-up, square pixels, metres).
    card, session:
        From :func:`load_model` / :func:`select_model`; ``session`` is None for a rule card.
    params:
        :class:`SegmentParams`; ``params.fusion`` chooses fused / model / rule.
    profile:
        Optional dict that accumulates seconds per step (bench/segment.py).

    Returns
    -------
    probability : (H, W) float32
        Fused building probability 0..1, NaN where the inputs are nodata.
    labels : (H, W) int32
        Building instances (0 = not building); ``labels > 0`` is the building mask.
    """
    params = params or SegmentParams()
    gsd = float(transform.a)
    if abs(abs(transform.e) - gsd) > 1e-9 * max(gsd, 1.0) or transform.b or transform.d:
        raise UserInputError("window transform must be north-up with square pixels")
    with _timed(profile, "read_resample"):
        layers = layers_from_rasters(rasters)
        if "ndsm" not in layers:
            raise MissingChannelError("ndsm", list(layers), model=card.source, card=card_path)
        shape = layers["ndsm"].shape
        # only the layers the card's channels and the gates use are resampled
        needed = {"ndsm"} | {s for c in card.channel_names for s in _derived_sources(c)}
        if params.exg_max is not None:
            needed |= {"red", "green", "blue"}
        if "dsm_slope" in card.channel_names:
            needed.add("dsm")
        m = to_model_grid({k: v for k, v in layers.items() if k in needed}, gsd, card.gsd_m)
    rule = card.kind == "rule" or params.fusion == "rule"
    interior = None
    valid_w = np.isfinite(layers["ndsm"])
    if not rule:
        if session is None:
            raise UserInputError(f"model {card.source} is kind 'onnx' but has no session")
        with _timed(profile, "channels"):
            stack, valid = _build(
                m, card.channel_names, card.gsd_m, model=card.source, card=card_path
            )
            x = normalise(stack, valid, card)
        with _timed(profile, "model"):
            probs = predict(
                x,
                valid,
                card,
                session,
                batch_windows=params.batch_windows,
                origin_px=(round(-transform.f / card.gsd_m), round(transform.c / card.gsd_m)),
            )
        p = probs[card.building_class].copy()
        if card.edge_class is not None:
            p += probs[card.edge_class]
            if params.split_on_edges:
                interior = probs[card.building_class] >= params.interior_threshold
        for name in ("red", "green", "blue"):
            if name in card.channel_names and name in layers:
                valid_w &= np.isfinite(layers[name])
    else:
        p = np.ones(m["ndsm"].shape, np.float32)
    with _timed(profile, "fusion_cleanup"):
        if params.fusion != "model":
            gates = model_grid_gates(m, params, rule=rule, gsd_m=card.gsd_m)
            if gates is not None:
                p = p * gates
            fused_m = p * height_gate(m["ndsm"], params)
        else:
            fused_m = p
        fused_m = np.where(np.isfinite(m["ndsm"]), fused_m, 0.0).astype(np.float32)
        mask_m = clean_mask(
            fused_m >= params.threshold,
            card.gsd_m,
            open_radius_m=params.open_radius_m,
            min_area_m2=params.min_area_m2,
            max_hole_m2=params.max_hole_m2,
        )
        labels_m = label_instances(
            mask_m,
            card.gsd_m,
            interior=interior,
            ndsm=m["ndsm"],
            step_m=params.split_step_rule_m if rule else params.split_step_m,
            min_area_m2=params.min_area_m2,
        )
        if interior is not None and params.merge_colour_max is not None:
            rgb = [m[c] for c in ("red", "green", "blue") if c in m]
            if len(rgb) == 3:
                labels_m = merge_similar_neighbours(
                    labels_m, np.stack(rgb), params.merge_colour_max
                )
    with _timed(profile, "to_window_grid"):
        prob_w = to_window_grid(p.astype(np.float32), shape)
        if params.fusion != "model":
            prob_w = prob_w * height_gate(layers["ndsm"], params)
        prob_w = np.clip(prob_w, 0.0, 1.0).astype(np.float32)
        prob_w[~valid_w] = np.nan
        labels_w = _refine_labels(labels_m, prob_w, params.threshold, shape)
        labels_w[~valid_w] = 0
    return prob_w, labels_w


def footprints_from_mask(
    mask: np.ndarray,
    probability: np.ndarray,
    ndsm: np.ndarray | None,
    transform: Affine,
    *,
    params: SegmentParams | None = None,
    core_bounds: tuple[float, float, float, float] | None = None,
    source: str = "",
    crs: object | None = None,
) -> gpd.GeoDataFrame:
    """Footprint polygons of a window's building instances (working CRS).

    Parameters
    ----------
    mask:
        (H, W) int32 instance labels from :func:`segment_window` (or any bool mask: then
        8-connected components are the instances).
    probability:
        (H, W) float32 building probability (NaN = nodata); ``confidence`` is its mean over
        the instance's pixels.
    ndsm:
        Unused by the polygons themselves (kept for the API: instance splitting on nDSM steps
        happens in :func:`segment_window`); may be None.
    core_bounds:
        (left, bottom, right, top) metres: keep only footprints whose representative point lies
        in this box (left/bottom inclusive, right/top exclusive), so tiles do not duplicate.

    Returns
    -------
    GeoDataFrame
        Columns ``id`` (stable, see :mod:`pipeline.segmentation.ids`), ``area_m2``,
        ``confidence``, ``source``, ``geometry`` (Polygon).
    """
    del ndsm
    params = params or SegmentParams()
    labels = np.asarray(mask)
    if labels.dtype == bool:
        _, labels = cv2.connectedComponents(labels.astype(np.uint8), connectivity=8)
    labels = labels.astype(np.int32)
    polys, keys = outlines(
        labels,
        transform,
        simplify_m=params.simplify_m,
        regularise_outline=params.regularise,
        tolerance_m=params.regularise_tolerance_m,
        right_angle_tolerance_deg=params.right_angle_tolerance_deg,
    )
    if not polys:
        return gpd.GeoDataFrame({c: [] for c in COLUMNS[:-1]}, geometry=[], crs=crs)
    geoms = np.array(polys, dtype=object)
    keep = ~shapely.is_empty(geoms) & (shapely.area(geoms) >= params.min_area_m2)
    if core_bounds is not None:
        rp = shapely.get_coordinates(shapely.point_on_surface(geoms))
        left, bottom, right, top = core_bounds
        keep &= (rp[:, 0] >= left) & (rp[:, 0] < right) & (rp[:, 1] > bottom) & (rp[:, 1] <= top)
    geoms, keys = geoms[keep], keys[keep]
    prob = np.nan_to_num(probability, nan=0.0).ravel()
    flat = labels.ravel()
    n = int(flat.max()) + 1
    sums = np.bincount(flat, weights=prob, minlength=n)
    counts = np.bincount(flat, minlength=n)
    conf = sums[keys] / np.maximum(counts[keys], 1)
    return gpd.GeoDataFrame(
        {
            "id": building_ids(list(geoms)),
            "area_m2": shapely.area(geoms).round(2),
            "confidence": np.round(np.asarray(conf, dtype=float), 4),
            "source": source,
        },
        geometry=list(geoms),
        crs=crs,
    )


__all__ = ["footprints_from_mask", "load_model", "segment_window", "select_model"]
