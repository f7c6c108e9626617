"""Building segmentation of one padded window: probability, instances, footprints.

The segment stage calls, per tile::

    card, session = load_model(name)                   # once per process (cached)
    prob, labels = segment_window(rasters, transform, card=card, session=session, params=p)
    gdf = footprints_from_mask(labels, prob, rasters["ndsm"], transform, params=p,
                               core_bounds=tile.core_bounds(grid), flag_owned=True,
                               source=card.source, crs=crs)

and stitches the per-tile frames along the tile cores with
:func:`pipeline.segmentation.seams.resolve_seams`, so a building crossing tile borders comes
out once, whole.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import geopandas as gpd
import numpy as np
import onnxruntime as ort
import pandas as pd
import shapely
from affine import Affine

from pipeline.errors import UserInputError
from pipeline.segmentation.card import ModelCard
from pipeline.segmentation.channels import (
    SPECTRAL,
    MissingChannelError,
    layers_from_rasters,
    window_layers,
)
from pipeline.segmentation.channels import build_channels as _build
from pipeline.segmentation.cleanup import clean_mask, drop_nonplanar
from pipeline.segmentation.fusion import height_gate, model_grid_gates
from pipeline.segmentation.ids import building_ids
from pipeline.segmentation.infer import LARGE_WINDOW_PX, normalise, predict
from pipeline.segmentation.instances import label_instances, split_step
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts
from pipeline.segmentation.resample import to_model_grid, to_window_grid
from pipeline.segmentation.seams import in_core
from pipeline.segmentation.session import load_model, open_model
from pipeline.segmentation.vectorise import outlines

COLUMNS = ["id", "area_m2", "confidence", "source", "geometry"]


def empty_footprints(crs: str | None) -> gpd.GeoDataFrame:
    """A footprint frame without rows whose columns keep their types (text ids and sources),
    so that an empty ``buildings`` layer has the schema of a full one."""
    columns = {
        "id": pd.Series([], dtype=object),
        "area_m2": pd.Series([], dtype="float64"),
        "confidence": pd.Series([], dtype="float64"),
        "source": pd.Series([], dtype=object),
    }
    return gpd.GeoDataFrame(columns, geometry=gpd.GeoSeries([], crs=crs), crs=crs)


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

    Falls back to ``params.fallback_model`` when the model needs a missing channel. The
    session is cached per process (:func:`load_model`).

    Raises
    ------
    MissingChannelError
        A channel is missing and there is no (usable) fallback; names model, card and channel.
    """
    return _choose(set(available), model, params or SegmentParams(), load_model)


def check_model(
    available: Iterable[str],
    model: str = "building-rgbn-unet8",
    *,
    params: SegmentParams | None = None,
) -> ModelCard:
    """The card :func:`select_model` would choose, checked against its graph, keeping no session.

    A pre-flight for the process that plans the tiles: a model file that is not ONNX, a card
    that does not match its graph or a channel the survey lacks fails once, before any tile
    runs, instead of in every tile task. Raises what :func:`select_model` raises.
    """

    def load(name: str) -> tuple[ModelCard, ort.InferenceSession | None]:
        with open_model(name, threads=1) as (card, _session):
            return card, None

    return _choose(set(available), model, params or SegmentParams(), load)[0]


def _choose(
    have: set[str],
    model: str,
    params: SegmentParams,
    load: Callable[[str], tuple[ModelCard, ort.InferenceSession | None]],
) -> tuple[ModelCard, ort.InferenceSession | None]:
    card, session = load(model)
    missing = [c for c in card.channel_names if not set(_derived_sources(c)) <= have]
    if not missing:
        return card, session
    if params.fallback_model is None:
        from pipeline.segmentation.session import resolve_model

        raise MissingChannelError(
            missing[0], sorted(have), model=card.source, card=str(resolve_model(model)[1])
        )
    fallback = params.model_copy(update={"fallback_model": None})
    return _choose(have, params.fallback_model, fallback, load)


#: Clock of the ``profile`` dicts: wall time by default; bench/segment.py sets
#: ``time.thread_time`` (CPU seconds of the calling thread, robust on a shared machine; a
#: 1-thread onnxruntime session runs in the calling thread).
PROFILE_CLOCK = time.perf_counter


@contextmanager
def _timed(profile: dict[str, float] | None, key: str) -> Iterator[None]:
    if profile is None:
        yield
        return
    clock = PROFILE_CLOCK
    t0 = clock()
    try:
        yield
    finally:
        profile[key] = profile.get(key, 0.0) + clock() - t0


def _refine_labels(
    labels_m: np.ndarray, prob_w: np.ndarray, threshold: float, shape: tuple[int, int]
) -> np.ndarray:
    """Window-grid labels: model-grid labels, with the boundary band re-thresholded at full res.

    Only the band pixels (model pixels whose 3x3 neighbourhood holds another label, brought to
    full resolution) are re-thresholded: a building pixel there takes the largest neighbouring
    label when ``prob_w >= threshold`` (NaN: no), else 0. Nearest-neighbour resizes as before.
    """
    lab = labels_m.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    hi, lo = cv2.dilate(lab, k), cv2.erode(lab, k)
    rows, cols = shape
    near = cv2.INTER_NEAREST
    # float32 labels (for dilate/erode) are exact below 2**24 instances; the full-resolution
    # labels resize as int32 (a float32 -> int32 cast of the window costs 6x the resize)
    out = cv2.resize(np.ascontiguousarray(labels_m, np.int32), (cols, rows), interpolation=near)
    band = cv2.resize((hi != lo).view(np.uint8), (cols, rows), interpolation=near)
    idx = np.flatnonzero(band)
    if idx.size:
        hi_w = cv2.resize(hi, (cols, rows), interpolation=near).ravel()
        above = prob_w.ravel()[idx] >= threshold  # NaN compares False
        out.ravel()[idx] = np.where(above, hi_w[idx], 0.0).astype(np.int32)
    return out


def _dynamic_spatial(session: ort.InferenceSession, card: ModelCard) -> bool:
    """True when the graph input's height and width are not fixed (any window size runs)."""
    inputs = session.get_inputs()
    inp = next((i for i in inputs if i.name == card.input_name), inputs[0])
    return not any(isinstance(d, int) for d in list(inp.shape)[2:])


def segment_window(
    rasters: Mapping[str, np.ndarray],
    transform: Affine,
    *,
    card: ModelCard,
    session: ort.InferenceSession | None,
    params: SegmentParams | None = None,
    card_path: str = "",
    profile: dict[str, float] | None = None,
    window_px: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Building probability and instance labels of one padded window on the working grid.

    Parameters
    ----------
    rasters:
        Arrays of the window (see :mod:`pipeline.segmentation.channels`): ``ortho`` (4, H, W)
        RGBA uint8 (alpha 0 = nodata), ``ndsm`` (H, W) float32 metres (nodata -9999/NaN),
        optionally ``dsm``. ``ndsm`` is required. Not modified.
    transform:
        Affine of the window in the working CRS (north-up, square pixels, metres).
    card, session:
        From :func:`load_model` / :func:`select_model`; ``session`` is None for a rule card.
    params:
        :class:`SegmentParams`; ``params.fusion`` chooses fused / model / rule.
    profile:
        Optional dict that accumulates seconds per step (bench/segment.py).
    window_px:
        Inference window in model pixels. None: :data:`~pipeline.segmentation.infer.
        LARGE_WINDOW_PX` when the graph takes any spatial size, else the card's
        ``window_px``; the card's ``window_px`` forces the card's windows and batching.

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
    rule = card.kind == "rule" or params.fusion == "rule"
    with _timed(profile, "read_resample"):
        inputs = _Inputs.of(rasters, gsd, card, params, rule=rule, card_path=card_path)
    interior = None
    if rule:
        p = np.ones(inputs.model["ndsm"].shape, np.float32)
    else:
        p, interior = _model_probability(
            inputs.model, transform, card, session, params, card_path, profile, window_px
        )
    with _timed(profile, "fusion_cleanup"):
        p, labels_m = _instances(p, interior, inputs, card, params, rule=rule)
    with _timed(profile, "to_window_grid"):
        prob_w = to_window_grid(p.astype(np.float32, copy=False), inputs.ndsm.shape)
        if prob_w is p:
            prob_w = prob_w.copy()
        if params.fusion != "model":
            prob_w *= height_gate(inputs.ndsm, params)
        # bilinear weights and gates lie in [0, 1]: only float round-off to clip
        np.clip(prob_w, 0.0, 1.0, out=prob_w)
        labels_w = _refine_labels(labels_m, prob_w, params.threshold, inputs.ndsm.shape)
        if inputs.valid is not None:
            invalid = ~inputs.valid
            prob_w[invalid] = np.nan
            labels_w[invalid] = 0
    return prob_w, labels_w


@dataclass(frozen=True)
class _Inputs:
    """The window's layers as the segmentation reads them."""

    ndsm: np.ndarray  # working grid, metres, NaN = nodata
    gsd_m: float  # of the working grid
    model: dict[str, np.ndarray]  # the layers the card and the gates use, on the model grid
    multi_return: np.ndarray | None  # working grid (the lidar gate works there)
    residual: np.ndarray | None  # the planar-roof test's residuals, model grid (nearest)
    valid: np.ndarray | None  # working grid: nDSM and the imagery the model reads

    @classmethod
    def of(
        cls,
        rasters: Mapping[str, np.ndarray],
        gsd: float,
        card: ModelCard,
        params: SegmentParams,
        *,
        rule: bool,
        card_path: str,
    ) -> _Inputs:
        if "ndsm" not in rasters:
            have = list(layers_from_rasters(rasters))
            raise MissingChannelError("ndsm", have, model=card.source, card=card_path)
        # only the layers the card's channels and the gates use are resampled
        needed = {"ndsm"} | {s for c in card.channel_names for s in _derived_sources(c)}
        if params.exg_max is not None:
            needed |= {"red", "green", "blue"}
        if params.ndvi_max is not None and "nir" in rasters:
            needed |= {"nir", "red"}
        if "dsm_slope" in card.channel_names:
            needed.add("dsm")
        layers, valid = window_layers(rasters, sorted(needed))
        m = to_model_grid(layers, gsd, card.gsd_m, valid=valid)
        # the lidar gate's layer stays on the working grid (gated there, see fusion.py)
        multi_return = None
        if params.multi_return_max is not None and "multi_return" in rasters:
            multi_return = window_layers(rasters, ["multi_return"])[0]["multi_return"]
        # the planar-roof test's layer goes to the model grid by nearest neighbour (no
        # averaging of residuals across a roof edge)
        residual_m = None
        if "plane_residual" in rasters and params.planar_test_on(rule=rule):
            residual = window_layers(rasters, ["plane_residual"])[0]["plane_residual"]
            rows_m, cols_m = m["ndsm"].shape
            residual_m = cv2.resize(residual, (cols_m, rows_m), interpolation=cv2.INTER_NEAREST)
        # full-resolution validity: nDSM, plus the imagery the model reads
        valid_w = valid["ndsm"]
        if not rule:
            for name in SPECTRAL:
                v = valid.get(name)
                if name in card.channel_names and v is not None:
                    valid_w = v if valid_w is None else valid_w & v
        return cls(layers["ndsm"], gsd, m, multi_return, residual_m, valid_w)


def _model_probability(
    m: dict[str, np.ndarray],
    transform: Affine,
    card: ModelCard,
    session: ort.InferenceSession | None,
    params: SegmentParams,
    card_path: str,
    profile: dict[str, float] | None,
    window_px: int | None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The model's building probability (its building and edge classes) on the model grid,
    and the building interior (edge class excluded) when instances split on edges."""
    if session is None:
        raise UserInputError(f"model {card.source} is kind 'onnx' but has no session")
    with _timed(profile, "channels"):
        stack, valid_m = _build(
            m, card.channel_names, card.gsd_m, model=card.source, card=card_path
        )
        x = normalise(stack, valid_m, card)
        del stack
    if window_px is None:
        window_px = LARGE_WINDOW_PX if _dynamic_spatial(session, card) else card.window_px
    with _timed(profile, "model"):
        probs = predict(
            x,
            valid_m,
            card,
            session,
            batch_windows=params.batch_windows,
            origin_px=(round(-transform.f / card.gsd_m), round(transform.c / card.gsd_m)),
            window_px=window_px,
        )
    p = probs[card.building_class].copy()
    interior = None
    if card.edge_class is not None:
        p += probs[card.edge_class]
        if params.split_on_edges:
            interior = probs[card.building_class] >= params.interior_threshold
    return p, interior


def _instances(
    p: np.ndarray,
    interior: np.ndarray | None,
    inputs: _Inputs,
    card: ModelCard,
    params: SegmentParams,
    *,
    rule: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Fusion and clean-up on the model grid: the probability times the physical gates
    (returned, without the height gate, which the window grid applies at its own
    resolution) and the building instances from it, cleaned, split and re-merged."""
    m = inputs.model
    if params.fusion != "model":
        gates = model_grid_gates(
            m,
            params,
            rule=rule,
            gsd_m=card.gsd_m,
            native=(inputs.ndsm, inputs.gsd_m),
            multi_return=inputs.multi_return,
        )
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
    labels_m, levels_m = label_instances(
        mask_m,
        card.gsd_m,
        interior=interior,
        ndsm=m["ndsm"],
        step_m=split_step(params, m, rule=rule),
        min_area_m2=params.min_area_m2,
    )
    if interior is not None:  # split parts of one roof (same material) merge again
        labels_m = merge_building_parts(
            labels_m, m, params, card.gsd_m, levels_m, native_ndsm=inputs.ndsm
        )
    if inputs.residual is not None:
        labels_m = drop_nonplanar(
            labels_m, inputs.residual, params.planar_seed_max_m, params.planar_min_share
        )
    return p, labels_m


def footprints_from_mask(
    mask: np.ndarray,
    probability: np.ndarray,
    ndsm: np.ndarray | None,
    transform: Affine,
    *,
    params: SegmentParams | None = None,
    core_bounds: tuple[float, float, float, float] | None = None,
    flag_owned: bool = False,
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
        (left, bottom, right, top) metres: keep only footprints whose centroid lies in this box
        (:func:`pipeline.segmentation.seams.in_core`), so tiles do not duplicate.
    flag_owned:
        With ``core_bounds``: keep every footprint instead (what
        :func:`pipeline.segmentation.seams.resolve_seams` stitches) and add a bool column
        ``owned`` (centroid in the box: the tile's own count of buildings).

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
    labels = labels.astype(np.int32, copy=False)
    polys, keys = outlines(
        labels,
        transform,
        simplify_m=params.simplify_m,
        regularise_outline=params.regularise,
        tolerance_m=params.regularise_tolerance_m,
        right_angle_tolerance_deg=params.right_angle_tolerance_deg,
    )
    if not polys:
        return empty_footprints(crs)
    geoms = np.array(polys, dtype=object)
    keep = ~shapely.is_empty(geoms) & (shapely.area(geoms) >= params.min_area_m2)
    owned = np.ones(len(geoms), bool)
    if core_bounds is not None:
        # the centroid moves little when two tiles outline a building slightly differently
        # (point_on_surface can jump between the arms of an L: pipeline.segmentation.seams)
        c = shapely.get_coordinates(shapely.centroid(geoms))
        owned = in_core(c, core_bounds)
        if not flag_owned:
            keep &= owned
    geoms, keys, owned = geoms[keep], keys[keep], owned[keep]
    # mean probability per instance over its pixels only (buildings cover a fraction)
    flat = labels.ravel()
    idx = np.flatnonzero(flat)
    lab = flat[idx]
    prob = np.nan_to_num(np.asarray(probability, np.float32).ravel()[idx], nan=0.0)
    n = int(lab.max()) + 1 if lab.size else 1
    sums = np.bincount(lab, weights=prob, minlength=n)
    counts = np.bincount(lab, minlength=n)
    conf = sums[keys] / np.maximum(counts[keys], 1)
    return gpd.GeoDataFrame(
        {
            "id": building_ids(list(geoms)),
            "area_m2": shapely.area(geoms).round(2),
            "confidence": np.round(np.asarray(conf, dtype=float), 4),
            "source": source,
            **({"owned": owned} if core_bounds is not None and flag_owned else {}),
        },
        geometry=list(geoms),
        crs=crs,
    )


__all__ = ["footprints_from_mask", "load_model", "segment_window", "select_model"]
