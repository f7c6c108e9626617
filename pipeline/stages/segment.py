"""Stage ``segment``: building footprints (role ``buildings``) and a building-probability COG.

Per tile (one dask task each) the padded window of the working-grid COGs (ortho, nDSM, DSM) goes
through :func:`pipeline.segmentation.segment_window` (onnxruntime, one session per worker
process, sliding windows aligned to a global grid so overlapping tiles agree) and
:func:`~pipeline.segmentation.footprints_from_mask`; the tile reports every footprint of its
window. A last step stitches them along the tile cores
(:func:`pipeline.segmentation.seams.resolve_seams`: inside each core its own tile's outlines,
joined across the seams, so a building crossing tile borders comes out once, whole) into
``stages/segment/buildings.gpkg`` (working CRS; ``id``, ``area_m2``, ``confidence``,
``source``) and their probability cores into
``rasters/building_probability.tif`` (uint8 ``round(p * 254)``, 255 = nodata, band scale 1/254
so GDAL readers that apply scale/offset see 0-1).
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import geopandas as gpd
import numpy as np
import rasterio
from affine import Affine
from rasterio.windows import Window
from rasterio.windows import transform as window_transform

from pipeline.config import SegmentStageParams, Workflow
from pipeline.constants import WORK_DIR
from pipeline.grid import Tile, WorkingGrid, make_tiles, window_tuple
from pipeline.io.atomic import write_bytes_atomic
from pipeline.io.cog import GDAL_ENV, mosaic_to_cog, write_geotiff
from pipeline.io.overviews import level_sizes
from pipeline.io.vector import write_gpkg
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec
from pipeline.segmentation import check_model, footprints_from_mask, segment_window, select_model
from pipeline.segmentation import segment as _segment
from pipeline.segmentation.card import ModelCard
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.seams import resolve_seams
from pipeline.segmentation.segment import COLUMNS, empty_footprints
from pipeline.segmentation.session import default_threads

OUTPUT = "stages/segment/buildings.gpkg"
PROBABILITY = "rasters/building_probability.tif"
#: The probability COG stores round(p * 254) as uint8 (255 = nodata); GDAL's band scale turns
#: it back into 0-1 (``value * scale + offset``), a 1/508 = 0.002 quantisation step.
PROBABILITY_LEVELS = 254
PROBABILITY_SCALE = 1.0 / PROBABILITY_LEVELS
PROBABILITY_NODATA = 255
PROBABILITY_BLOCK = 512  # COG block edge, px; overviews stop once the level fits one block
PROBABILITY_DEFLATE_LEVEL = 4


def quantise_probability(prob: np.ndarray) -> np.ndarray:
    """Building probability (0-1, NaN = nodata) as uint8 ``round(p * 254)``, 255 = nodata."""
    # in place on one float32 copy (a tile core is 4 Mpx): clip keeps NaN, +-inf clip to 0/254
    q = np.multiply(prob, np.float32(PROBABILITY_LEVELS), dtype=np.float32)
    np.clip(q, np.float32(0.0), np.float32(PROBABILITY_LEVELS), out=q)
    np.rint(q, out=q)
    np.copyto(q, np.float32(PROBABILITY_NODATA), where=np.isnan(q))
    return q.astype(np.uint8)


# The stage's margin (16 m) makes small tiles repeat work: a 100 m tile processes 1.7x its
# core pixels, a 200 m tile 1.35x. Footprints and ids do not depend on the tiling (one
# polygon per building, ids from geometry).
def segment_tile_size_m(workflow_tile_m: float, min_tile_m: float = 200.0) -> float:
    """Core tile edge of this stage, metres: the workflow's tile times the smallest k reaching
    ``min_tile_m`` (so segment tiles are unions of the workflow's tiles)."""
    k = max(1, math.ceil(min_tile_m / workflow_tile_m - 1e-9))
    return workflow_tile_m * k


#: Imagery layers are read with their alpha band (0 = nodata).
_IMAGERY_BANDS = {"ortho": [1, 2, 3, 4], "nir": [1, 2]}


def _read(path: str, window: Window, bands: list[int] | None = None) -> np.ndarray:
    with rasterio.open(path) as src:
        return src.read(bands if bands else 1, window=window)


def survey_layers(rasters: Collection[str]) -> list[str]:
    """Layer names a model card's channels draw on, of the working raster roles ``rasters``."""
    spectral = ["red", "green", "blue"] if "ortho" in rasters else []
    return spectral + [n for n in ("nir", "ndsm", "dsm") if n in rasters]


def segment_tile(
    *,
    rasters: Mapping[str, str],
    grid: Mapping[str, Any],
    padded: tuple[int, int, int, int],
    core: tuple[int, int, int, int],
    params: Mapping[str, Any],
    footprints_path: str,
    probability_path: str,
    overview_paths: Sequence[str] = (),
    profile: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Task: footprints owned by one tile (GeoJSON, working CRS) and its probability core.

    ``overview_paths`` (level 1, 2, ...) receive the core's probability halved again and again
    as the COG's overview builder would (the stage passes them when cores align with every
    level's 2x2 blocks), so the serial COG task only assembles. ``profile`` (bench/segment.py)
    accumulates seconds per step, on :data:`pipeline.segmentation.segment.PROFILE_CLOCK`.
    """
    clock = _segment.PROFILE_CLOCK
    t = [clock()]

    def lap(key: str) -> None:
        if profile is not None:
            now = clock()
            profile[key] = profile.get(key, 0.0) + now - t[0]
            t[0] = now

    # one thread per single-threaded worker process: more would oversubscribe the cores
    cv2.setNumThreads(default_threads())
    wg = WorkingGrid.from_dict(dict(grid))
    stage = SegmentStageParams.model_validate(dict(params))
    lib = stage.library_params()
    pwin, cwin = Window(*padded), Window(*core)
    card, session = select_model(survey_layers(rasters), stage.model, params=lib)
    wanted = set(rasters) - _unread_layers(card, lib)
    lap("load_model")
    with rasterio.Env(**GDAL_ENV):
        arrays = {
            name: _read(path, pwin, _IMAGERY_BANDS.get(name))
            for name, path in rasters.items()
            if name in wanted
        }
    lap("read")
    ptransform = window_transform(pwin, wg.transform)
    prob, labels = segment_window(
        arrays, ptransform, card=card, session=session, params=lib, profile=profile
    )
    t[0] = clock()  # segment_window's steps are in the profile already
    core_bounds = rasterio.windows.bounds(cwin, wg.transform)
    frame = footprints_from_mask(
        labels,
        prob,
        arrays["ndsm"],
        ptransform,
        params=lib,
        core_bounds=core_bounds,
        flag_owned=True,  # every footprint: resolve_seams stitches them
        source=card.source,
        crs=wg.crs,
    )
    lap("vectorise")
    text = (
        frame[[*COLUMNS[:-1], "owned", "geometry"]].to_json(sort_keys=True, drop_id=True)
        if len(frame)
        else json.dumps({"type": "FeatureCollection", "features": []})
    )
    write_bytes_atomic(footprints_path, text.encode())
    lap("write_footprints")
    _write_probability_core(prob, pwin, cwin, wg, (probability_path, *overview_paths))
    lap("write_probability")
    # the tile reports every footprint of its window; it owns those with the centroid inside
    owned = int(frame["owned"].sum()) if "owned" in frame else 0
    return {"buildings": owned, "model": card.source}


def _unread_layers(card: ModelCard, lib: SegmentParams) -> set[str]:
    """The survey layers a tile need not decode for this model and these gates."""
    # segment_window reads the DSM only for a dsm_slope channel and NIR only for a nir channel
    # or the NDVI gate: skip decoding them otherwise (the DSM is a third of the window's bytes)
    skip = set()
    if "dsm_slope" not in card.channel_names:
        skip.add("dsm")
    if "nir" not in card.channel_names and lib.ndvi_max is None:
        skip.add("nir")
    if lib.multi_return_max is None:
        skip.add("multi_return")
    if not lib.planar_test_on(rule=card.kind == "rule" or lib.fusion == "rule"):
        skip.add("plane_residual")
    return skip


def _write_probability_core(
    prob: np.ndarray, pwin: Window, cwin: Window, wg: WorkingGrid, paths: Sequence[str]
) -> None:
    """The tile core's probability (uint8) to ``paths[0]`` and its halvings (overview
    levels 1, 2, ...) to the rest, as work GeoTIFFs on the working grid."""
    r0, c0 = int(cwin.row_off - pwin.row_off), int(cwin.col_off - pwin.col_off)
    core_prob = prob[r0 : r0 + int(cwin.height), c0 : c0 + int(cwin.width)]
    level = quantise_probability(core_prob)[None]
    transform = window_transform(cwin, wg.transform)
    for k, path in enumerate(paths):
        if k:
            level = halve_probability(level)
            transform = transform * Affine.scale(2.0)
        # work files, read once by the COG task: the fastest zstd
        write_geotiff(
            Path(path),
            level,
            crs_wkt=wg.crs,
            transform=transform,
            nodata=PROBABILITY_NODATA,
            compression="zstd",
            compression_level=1,
        )


def segment_merge(
    *,
    tiles: list[str],
    cores: list[tuple[float, float, float, float]],
    windows: list[tuple[float, float, float, float]],
    crs_wkt: str,
    out_path: str,
    min_area_m2: float = 15.0,
    wall_gap_m: float = 0.5,
) -> dict[str, Any]:
    """Task: one footprint layer from the tiles' GeoJSON files, stitched along the tile cores
    (``cores``/``windows``: each tile's core and padded bounds, working CRS); touching
    footprints share their walls (gaps up to ``wall_gap_m`` metres closed)."""
    frames = [gpd.read_file(t).set_crs(crs_wkt, allow_override=True) for t in tiles]
    if any(len(f) for f in frames):
        merged = resolve_seams(
            frames, cores, windows, min_area_m2=min_area_m2, wall_gap_m=wall_gap_m
        )
    else:
        merged = empty_footprints(crs_wkt)
    merged = merged.set_crs(crs_wkt, allow_override=True)[COLUMNS]
    merged = merged.sort_values("id").reset_index(drop=True)
    write_gpkg({"buildings": merged}, out_path)
    return {"summary": {"buildings": len(merged)}}


# rint(sum / count) for every sum of up to four uint8 values and count 1-4, in float64 as
# pipeline.io.overviews.downsample2 computes it (count 0: nodata)
_MEAN_LUT = np.full((5, 4 * 255 + 1), PROBABILITY_NODATA, np.uint8)
_MEAN_LUT[1:] = np.rint(np.arange(4 * 255 + 1) / np.arange(1, 5)[:, None]).clip(0, 255)


_MEAN_LUT_FLAT = _MEAN_LUT.ravel()


def halve_probability(level: np.ndarray) -> np.ndarray:
    """2x2 average of a (1, rows, cols) uint8 probability level ignoring nodata (255), equal to
    :func:`~pipeline.io.overviews.downsample2` (``average``) but in integers, 15x faster."""
    _, h, w = level.shape
    q = level[0]
    if h % 2 or w % 2:
        q = np.pad(q, ((0, h % 2), (0, w % 2)), constant_values=PROBABILITY_NODATA)
    quad = (q[0::2, 0::2], q[0::2, 1::2], q[1::2, 0::2], q[1::2, 1::2])
    total = quad[0].astype(np.uint16)
    for v in quad[1:]:
        total += v
    if not (q == PROBABILITY_NODATA).any():  # most tiles: one row of the table
        return _MEAN_LUT[4].take(total)[None]
    bad = (quad[0] == PROBABILITY_NODATA).view(np.uint8).copy()
    for v in quad[1:]:
        bad += (v == PROBABILITY_NODATA).view(np.uint8)
    # sum of the valid values, and the table's row (count of valid values) as a flat index
    total -= bad.astype(np.uint16) * np.uint16(PROBABILITY_NODATA)
    total += (np.uint16(4) - bad).astype(np.uint16) * np.uint16(_MEAN_LUT.shape[1])
    return _MEAN_LUT_FLAT.take(total)[None]


def pyramid_windows(
    core: tuple[int, int, int, int], levels: int
) -> list[tuple[int, int, int, int]]:
    """A core window (col_off, row_off, width, height) at overview levels 1..``levels``."""
    col, row, w, h = core
    out = []
    for k in range(1, levels + 1):
        w, h = (w + 1) // 2, (h + 1) // 2
        out.append((col >> k, row >> k, w, h))
    return out


def pyramid_levels(grid: WorkingGrid, cores: Sequence[tuple[int, int, int, int]]) -> int:
    """Overview levels of the probability COG the tiles can build themselves, 0 or all: a
    tile's pyramid equals the mosaic's only when its core offsets are multiples of 2**levels
    (odd sizes occur only at the grid's right and bottom edges, padded alike)."""
    levels = len(level_sizes(grid.width, grid.height, min_px=PROBABILITY_BLOCK))
    step = 2**levels
    return levels if all(c % step == 0 and r % step == 0 for c, r, _, _ in cores) else 0


def probability_cog(
    *,
    chunks: list[tuple[str, tuple[int, int, int, int]]],
    grid: Mapping[str, Any],
    out_path: str,
    overview_chunks: list[list[tuple[str, tuple[int, int, int, int]]]] | None = None,
) -> dict[str, Any]:
    """Task: the probability COG from the tiles' cores (and pyramids, when they built them)."""
    mosaic_to_cog(
        [(Path(p), w) for p, w in chunks],
        Path(out_path),
        grid=WorkingGrid.from_dict(dict(grid)),
        dtype="uint8",
        bands=1,
        nodata=PROBABILITY_NODATA,
        scale=PROBABILITY_SCALE,
        offset=0.0,
        blocksize=PROBABILITY_BLOCK,
        # a serial task: deflate level 4 without predictor writes a probability map (large
        # constant areas) 1.6x faster than level 6 with it, 2 % larger (400 m survey: 0.10 s)
        compression_level=PROBABILITY_DEFLATE_LEVEL,
        predictor=False,
        overview_chunks=(
            [[(Path(p), w) for p, w in level] for level in overview_chunks]
            if overview_chunks
            else None
        ),
    )
    return {}


def _layer_gates(stage: SegmentStageParams, rasters: Collection[str]) -> list[str]:
    """The gates whose layers this survey has (tells a user the NIR or lidar cue was used)."""
    return [
        name
        for name, layer, on in (
            ("ndvi", "nir", stage.ndvi_max is not None),
            ("split-pulse", "multi_return", stage.multi_return_max is not None),
            ("planar-roof", "plane_residual", stage.planar_seed_max_m is not None),
        )
        if on and layer in rasters
    ]


@dataclass(frozen=True)
class _TileOutputs:
    """One tile task's files, relative to the run folder."""

    footprints: str
    probability: str
    #: The probability core's pyramid levels 1..n (halved each level), for the COG's overviews.
    overviews: tuple[str, ...]

    @classmethod
    def of(cls, tile: Tile, levels: int) -> _TileOutputs:
        base = f"{WORK_DIR}/segment/probability/{tile.id}"
        return cls(
            footprints=f"{WORK_DIR}/segment/{tile.id}.geojson",
            probability=f"{base}.tif",
            overviews=tuple(f"{base}.ovr{k}.tif" for k in range(1, levels + 1)),
        )


def _tile_task(
    ctx: StageContext,
    rasters: Mapping[str, str],
    tile: Tile,
    out: _TileOutputs,
    params: dict[str, Any],
) -> TaskSpec:
    """Segment one padded tile window (:func:`segment_tile`)."""
    grid = ctx.survey.grid
    return TaskSpec(
        name=f"tile-{tile.id}",
        func=segment_tile,
        kwargs={
            "rasters": rasters,
            "grid": grid.to_dict(),
            "padded": window_tuple(tile.padded),
            "core": window_tuple(tile.core),
            "params": params,
            "footprints_path": str(ctx.out_dir / out.footprints),
            "probability_path": str(ctx.out_dir / out.probability),
            "overview_paths": [str(ctx.out_dir / o) for o in out.overviews],
        },
        outputs=(out.footprints, out.probability, *out.overviews),
        inputs=tuple(Path(p) for p in rasters.values()),
        params={
            "padded": window_tuple(tile.padded),
            "core": window_tuple(tile.core),
            "grid": grid.to_dict(),
        },
    )


def _merge_task(
    ctx: StageContext, tiles: Sequence[Tile], outputs: Sequence[_TileOutputs]
) -> TaskSpec:
    """Stitch the tiles' footprints along their cores into the buildings layer
    (:func:`segment_merge`)."""
    grid = ctx.survey.grid
    stage = ctx.workflow.stages.segment
    footprints = [ctx.out_dir / out.footprints for out in outputs]
    return TaskSpec(
        name="merge",
        func=segment_merge,
        kwargs={
            "tiles": [str(f) for f in footprints],
            "cores": [t.core_bounds(grid) for t in tiles],
            "windows": [t.padded_bounds(grid) for t in tiles],
            "crs_wkt": grid.crs,
            "out_path": str(ctx.out_dir / OUTPUT),
            "min_area_m2": stage.min_area_m2,
            # the regularisation moves each wall up to this: the gaps it opens
            "wall_gap_m": stage.regularise_tolerance_m,
        },
        outputs=(OUTPUT,),
        inputs=tuple(footprints),
    )


def _probability_task(
    ctx: StageContext, tiles: Sequence[Tile], outputs: Sequence[_TileOutputs], levels: int
) -> TaskSpec:
    """Mosaic the tiles' probability cores and their ``levels`` overview levels into the COG
    (:func:`probability_cog`)."""
    pyramids = [pyramid_windows(window_tuple(t.core), levels) for t in tiles]
    return TaskSpec(
        name="probability",
        func=probability_cog,
        kwargs={
            "chunks": [
                (str(ctx.out_dir / out.probability), window_tuple(t.core))
                for t, out in zip(tiles, outputs, strict=True)
            ],
            "grid": ctx.survey.grid.to_dict(),
            "out_path": str(ctx.out_dir / PROBABILITY),
            "overview_chunks": [
                [
                    (str(ctx.out_dir / out.overviews[k]), windows[k])
                    for out, windows in zip(outputs, pyramids, strict=True)
                ]
                for k in range(levels)
            ]
            or None,
        },
        outputs=(PROBABILITY,),
        inputs=tuple(ctx.out_dir / out.probability for out in outputs)
        + tuple(ctx.out_dir / o for out in outputs for o in out.overviews),
    )


class SegmentStage:
    """Working-grid rasters -> building footprints (role ``buildings``), probability COG."""

    name = "segment"
    depends_on: tuple[str, ...] = ("tile",)

    def params(self, workflow: Workflow) -> dict[str, Any]:
        return {
            "segment": workflow.stages.segment.model_dump(mode="json"),
            "tiling": workflow.tiling.model_dump(mode="json"),
        }

    def check(self, ctx: StageContext) -> None:
        """Before any stage: the model file, its card against its graph, and the channels it
        needs against the layers the survey will have (else the fallback model)."""
        stage = ctx.workflow.stages.segment
        check_model(survey_layers(ctx.survey.layers), stage.model, params=stage.library_params())

    def plan(self, ctx: StageContext) -> StagePlan:
        grid = ctx.survey.grid
        stage = ctx.workflow.stages.segment
        rasters = {
            r: str(ctx.path(r))
            for r in ("ortho", "nir", "ndsm", "dsm", "multi_return", "plane_residual")
            if r in ctx.artifacts
        }
        card = check_model(survey_layers(rasters), stage.model, params=stage.library_params())
        tiles = make_tiles(
            grid,
            tile_size_m=segment_tile_size_m(ctx.workflow.tiling.tile_size_m, stage.min_tile_m),
            overlap_m=max(stage.overlap_m, ctx.workflow.tiling.overlap_m),
        )
        levels = pyramid_levels(grid, [window_tuple(t.core) for t in tiles])
        outputs = [_TileOutputs.of(t, levels) for t in tiles]
        params = stage.model_dump(mode="json")  # one dump, shared by every tile task
        yield [
            _tile_task(ctx, rasters, t, out, params) for t, out in zip(tiles, outputs, strict=True)
        ]
        results = yield [
            _merge_task(ctx, tiles, outputs),
            _probability_task(ctx, tiles, outputs, levels),
        ]
        summary = dict(results[0].payload.get("summary", {}))
        summary["model"] = card.source  # every tile's: the survey's layers choose it
        summary["layer_gates"] = ", ".join(_layer_gates(stage, rasters)) or "none"
        return StageOutput(
            artifacts={"buildings": OUTPUT, "building_probability": PROBABILITY}, summary=summary
        )
