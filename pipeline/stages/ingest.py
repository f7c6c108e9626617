"""Stage ``ingest``: the survey onto one working grid, as COGs (ortho, dsm, dtm, ndsm, ...).

0. :func:`~pipeline.stages.survey.prepare_survey` (before any work) checks every input and fixes
   the working grid.
1. LAS/LAZ inputs only: one task per file bins its points by chunk window
   (:mod:`pipeline.stages.ingest_pointcloud`).
2. One task per chunk warps every GeoTIFF into the chunk's window (GDAL WarpedVRT, so only the
   source pixels under the window are read), rasterises the chunk's points for the layers no
   GeoTIFF gives, computes nDSM = DSM - DTM and writes chunk files.
3. One task per layer streams the chunks into a Cloud Optimized GeoTIFF.

Elevations are float32 metres with nodata :data:`~pipeline.constants.ELEVATION_NODATA`;
the orthophoto is RGBA uint8 (alpha 0 = no data), the near-infrared image NIR + alpha uint8;
``dtm_interpolated`` is uint8 (1 = no ground point in the cell, value interpolated; 255 =
nodata); ``classes`` is the majority ASPRS class (uint8, 0 = no point); ``multi_return`` the
share of the cell's first returns whose pulse was split (float32 0..1, nodata where no pulse:
high in tree crowns, ~0 on roofs); ``plane_residual`` the RMS residual of the least-squares
plane through the first returns of the cell's 3 x 3 neighbourhood (float32 metres, nodata where
fewer than 6 points: a few cm inside roof facets, tens of cm in tree crowns).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT
from rasterio.windows import Window
from rasterio.windows import transform as window_transform

from pipeline.config import Workflow
from pipeline.constants import ELEVATION_NODATA, WORK_DIR
from pipeline.errors import InputIOError
from pipeline.grid import Tile, WorkingGrid, make_tiles, window_tuple
from pipeline.io.cog import GDAL_ENV, mosaic_to_cog, write_geotiff
from pipeline.io.raster import RasterInfo
from pipeline.pointcloud import PointCloudSurvey
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec
from pipeline.stages.ingest_pointcloud import (
    bin_folder,
    bin_point_cloud,
    chunk_point_cloud_args,
    rasterise_point_cloud,
    single_file,
    spill_name,
)
from pipeline.stages.survey import Survey, prepare_survey

__all__ = ["LAYERS", "IngestStage", "Survey", "prepare_survey"]

#: Chunk files are read once, by the COG step: compress them fast (zstd level 1).
INTERMEDIATE: dict[str, Any] = {"compression": "zstd", "compression_level": 1}

#: Imagery layers: colour bands + an alpha band (0 = no data).
IMAGERY = frozenset({"ortho", "nir"})

#: Layers whose overviews take a value, not an average.
CATEGORICAL = frozenset({"classes", "dtm_interpolated"})

#: Output layers: role -> (file under OUT, bands, dtype, nodata).
LAYERS: dict[str, tuple[str, int, str, float | None]] = {
    "ortho": ("rasters/ortho.tif", 4, "uint8", None),
    "nir": ("rasters/nir.tif", 2, "uint8", None),
    "dsm": ("rasters/dsm.tif", 1, "float32", ELEVATION_NODATA),
    "dtm": ("rasters/dtm.tif", 1, "float32", ELEVATION_NODATA),
    "ndsm": ("rasters/ndsm.tif", 1, "float32", ELEVATION_NODATA),
    "dtm_interpolated": ("rasters/dtm_interpolated.tif", 1, "uint8", 255),
    "classes": ("rasters/classes.tif", 1, "uint8", None),
    "multi_return": ("rasters/multi_return.tif", 1, "float32", ELEVATION_NODATA),
    "plane_residual": ("rasters/plane_residual.tif", 1, "float32", ELEVATION_NODATA),
}


# --- tasks (run on dask workers) -------------------------------------------------------------


def _imagery_resampling(name: str, src_res: float, dst_res: float) -> Resampling:
    if name == "auto":
        return Resampling.average if dst_res > 1.5 * src_res else Resampling.nearest
    return Resampling[name]


def _warped(
    src: rasterio.DatasetReader, source: Mapping[str, Any], grid: WorkingGrid, **options: Any
) -> WarpedVRT:
    """``src`` as seen on the working grid (its CRS as normalised by the input checks)."""
    return WarpedVRT(
        src,
        src_crs=source["crs_wkt"],
        crs=grid.crs,
        transform=grid.transform,
        width=grid.width,
        height=grid.height,
        **options,
    )


def _warp_elevation(
    source: Mapping[str, Any], grid: WorkingGrid, window: Window, resampling: str
) -> np.ma.MaskedArray:
    with rasterio.open(source["path"]) as src:
        nodata = ELEVATION_NODATA if src.nodata is None else src.nodata
        with _warped(
            src,
            source,
            grid,
            resampling=Resampling[resampling],
            src_nodata=src.nodata,
            nodata=nodata,
        ) as vrt:
            data = vrt.read(1, window=window, masked=True).astype("float64")
    data = data * source["band_scale"] + source["band_offset"]
    return (data * source["scale_to_m"]).astype("float32")


def _warp_imagery(
    source: Mapping[str, Any], grid: WorkingGrid, window: Window, resampling: str
) -> np.ndarray:
    with rasterio.open(source["path"]) as src:
        method = _imagery_resampling(resampling, min(source["resolution"]), grid.resolution_m)
        with _warped(src, source, grid, resampling=method) as vrt:
            bands = vrt.read(list(source["rgb_bands"]), window=window)
            valid = vrt.dataset_mask(window=window) > 127
    if source["rescale"] is not None:
        lo, hi = source["rescale"]
        bands = np.clip((bands.astype("float32") - lo) * (255.0 / (hi - lo)), 0, 255)
        bands = np.rint(bands)
    n = bands.shape[0]
    out = np.zeros((n + 1, *valid.shape), dtype="uint8")
    out[:n] = np.where(valid, bands, 0)
    out[n] = np.where(valid, 255, 0)
    return out


def _write_layer(path: str, data: np.ndarray, wg: WorkingGrid, transform: Any, layer: str) -> None:
    _, _, dtype, nodata = LAYERS[layer]
    arr = data if data.ndim == 3 else data[None]
    write_geotiff(
        Path(path),
        arr.astype(dtype),
        crs_wkt=wg.crs,
        transform=transform,
        nodata=nodata,
        alpha=layer in IMAGERY,
        **INTERMEDIATE,
    )


def ingest_chunk(
    *,
    sources: Mapping[str, Mapping[str, Any]],
    grid: Mapping[str, Any],
    window: tuple[int, int, int, int],
    outputs: Mapping[str, str],
    params: Mapping[str, Any],
    point_cloud: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Task: every layer of one chunk ``window`` (col, row, width, height) of the grid.

    GeoTIFF sources are warped into the window; layers they do not give come from the chunk's
    points (``point_cloud``: arguments of :func:`rasterise_point_cloud`).
    """
    wg = WorkingGrid.from_dict(dict(grid))
    win = Window(*window)
    transform = window_transform(win, wg.transform)
    pc = rasterise_point_cloud(**point_cloud) if point_cloud is not None else {}
    elevation: dict[str, np.ma.MaskedArray] = {}
    try:
        with rasterio.Env(**GDAL_ENV):
            for layer in ("dsm", "dtm"):
                if layer in sources:
                    elevation[layer] = _warp_elevation(
                        sources[layer], wg, win, params["elevation_resampling"]
                    )
                else:
                    elevation[layer] = np.ma.masked_invalid(pc[layer])
            rgba = nir = None
            if "orthophoto" in sources:
                rgba = _warp_imagery(sources["orthophoto"], wg, win, params["imagery_resampling"])
            if "nir" in sources:
                nir = _warp_imagery(sources["nir"], wg, win, params["imagery_resampling"])
    except rasterio.errors.RasterioIOError as exc:
        raise InputIOError(f"read failed while warping window {window} (GDAL: {exc})") from None
    elevation["ndsm"] = elevation["dsm"] - elevation["dtm"]
    counts: dict[str, int] = {}
    for layer, arr in elevation.items():
        counts[layer] = int(np.ma.count(arr))
        _write_layer(outputs[layer], np.ma.filled(arr, ELEVATION_NODATA), wg, transform, layer)
    if rgba is None:
        rgba = pc.get("ortho")
    if rgba is not None:
        counts["ortho"] = int(np.count_nonzero(rgba[3]))
        _write_layer(outputs["ortho"], rgba, wg, transform, "ortho")
    if nir is not None:
        counts["nir"] = int(np.count_nonzero(nir[1]))
        _write_layer(outputs["nir"], nir, wg, transform, "nir")
    if "dtm_interpolated" in outputs:
        flag = np.where(np.ma.getmaskarray(elevation["dtm"]), 255, pc["dtm_interpolated"])
        counts["dtm_interpolated"] = int(np.count_nonzero(flag == 1))
        _write_layer(outputs["dtm_interpolated"], flag, wg, transform, "dtm_interpolated")
    if "classes" in outputs:
        _write_layer(outputs["classes"], pc["classes"], wg, transform, "classes")
    for layer in ("multi_return", "plane_residual"):  # float32 cues, NaN -> nodata
        if layer in outputs:
            value = pc[layer]
            counts[layer] = int(np.count_nonzero(np.isfinite(value)))
            value = np.where(np.isfinite(value), value, ELEVATION_NODATA)
            _write_layer(outputs[layer], value, wg, transform, layer)
    return {"valid_px": counts}


def ingest_mosaic(
    *,
    layer: str,
    chunks: list[tuple[str, tuple[int, int, int, int]]],
    grid: Mapping[str, Any],
    out_path: str,
    params: Mapping[str, Any],
) -> dict[str, Any]:
    """Stream one layer's chunk files into its COG."""
    wg = WorkingGrid.from_dict(dict(grid))
    _, bands, dtype, nodata = LAYERS[layer]
    mosaic_to_cog(
        [(Path(p), w) for p, w in chunks],
        Path(out_path),
        grid=wg,
        dtype=dtype,
        bands=bands,
        nodata=nodata,
        alpha=layer in IMAGERY,
        resample="nearest" if layer in CATEGORICAL else "average",
        compression=params["compression"],
        blocksize=params["cog_blocksize_px"],
    )
    return {}


# --- the stage -------------------------------------------------------------------------------


def _source_doc(info: RasterInfo) -> dict[str, Any]:
    with rasterio.open(info.path) as src:
        scale, offset = float(src.scales[0]), float(src.offsets[0])
    return {
        "path": str(info.path),
        "crs_wkt": info.crs_wkt,  # normalised: an equivalent EPSG CRS is not reprojected
        "scale_to_m": info.scale_to_m,
        "band_scale": scale,
        "band_offset": offset,
        "rgb_bands": list(info.rgb_bands),
        "resolution": list(info.resolution),
        "rescale": list(info.rescale) if info.rescale else None,
    }


def _chunk_raster(layer: str, chunk_id: str) -> str:
    """One chunk's GeoTIFF of a layer, relative to the run folder."""
    return f"{WORK_DIR}/ingest/{layer}/{chunk_id}.tif"


def _bin_tasks(ctx: StageContext, pc: PointCloudSurvey, chunks: Sequence[Tile]) -> list[TaskSpec]:
    """One task per point-cloud file: its points binned into every chunk's padded window
    (:func:`bin_point_cloud`), spilled to disk so each chunk reads only its own points."""
    grid_doc = ctx.survey.grid.to_dict()
    windows = [window_tuple(c.padded) for c in chunks]
    return [
        TaskSpec(
            name=f"bin-{Path(bin_folder(f.path)).name}",
            func=bin_point_cloud,
            kwargs={
                "survey": single_file(pc, i),
                "grid": grid_doc,
                "windows": windows,
                "work_dir": str(ctx.out_dir / bin_folder(f.path)),
            },
            outputs=tuple(
                f"{bin_folder(f.path)}/{spill_name(k, len(windows))}" for k in range(len(windows))
            ),
            inputs=(Path(f.path),),
            params={"grid": grid_doc, "windows": windows, "crs": pc.crs},
        )
        for i, f in enumerate(pc.files)
    ]


def _chunk_tasks(
    ctx: StageContext, chunks: Sequence[Tile], params: dict[str, Any]
) -> list[TaskSpec]:
    """One task per chunk core: every layer warped (rasters) or gridded (points) onto the
    working grid (:func:`ingest_chunk`)."""
    survey: Survey = ctx.survey
    pc, pc_params = survey.point_cloud, survey.point_cloud_params
    grid_doc = survey.grid.to_dict()
    sources = {role: _source_doc(info) for role, info in survey.rasters.items()}
    source_paths = tuple(info.path for info in survey.rasters.values())
    specs = []
    for k, c in enumerate(chunks):
        win = window_tuple(c.core)
        kwargs: dict[str, Any] = {
            "sources": sources,
            "grid": grid_doc,
            "window": win,
            "outputs": {
                layer: str(ctx.out_dir / _chunk_raster(layer, c.id)) for layer in survey.layers
            },
            "params": params,
        }
        inputs = source_paths
        if pc is not None and pc_params is not None:
            kwargs["point_cloud"], spills = chunk_point_cloud_args(
                pc, pc_params, c, k, len(chunks), ctx.out_dir
            )
            inputs = inputs + tuple(spills)
        specs.append(
            TaskSpec(
                name=f"chunk-{c.id}",
                func=ingest_chunk,
                kwargs=kwargs,
                outputs=tuple(_chunk_raster(layer, c.id) for layer in survey.layers),
                inputs=inputs,
                params={"grid": grid_doc, "window": win, "sources": sources},
            )
        )
    return specs


def _mosaic_tasks(
    ctx: StageContext, chunks: Sequence[Tile], params: dict[str, Any]
) -> list[TaskSpec]:
    """One task per layer: its chunks mosaicked into the layer's COG (:func:`ingest_mosaic`)."""
    survey: Survey = ctx.survey
    grid_doc = survey.grid.to_dict()
    specs = []
    for layer in survey.layers:
        parts = [
            (str(ctx.out_dir / _chunk_raster(layer, c.id)), window_tuple(c.core)) for c in chunks
        ]
        specs.append(
            TaskSpec(
                name=f"cog-{layer}",
                func=ingest_mosaic,
                kwargs={
                    "layer": layer,
                    "chunks": parts,
                    "grid": grid_doc,
                    "out_path": str(ctx.out_dir / LAYERS[layer][0]),
                    "params": params,
                },
                outputs=(LAYERS[layer][0],),
                inputs=tuple(Path(p) for p, _ in parts),
                params={"grid": grid_doc, "windows": [w for _, w in parts]},
            )
        )
    return specs


class IngestStage:
    """Survey inputs -> COGs on the working grid (roles ortho, dsm, dtm, ndsm, ...)."""

    name = "ingest"
    depends_on: tuple[str, ...] = ()

    def params(self, workflow: Workflow) -> dict[str, Any]:
        return {
            "ingest": workflow.stages.ingest.model_dump(mode="json"),
            "grid": workflow.grid.model_dump(mode="json"),
            "crs": workflow.crs,
            "vertical_unit": workflow.inputs.vertical_unit,
        }

    def plan(self, ctx: StageContext) -> StagePlan:
        survey: Survey = ctx.survey
        pc_params = survey.point_cloud_params
        chunks = make_tiles(
            survey.grid,
            tile_size_m=ctx.workflow.stages.ingest.chunk_size_px * survey.grid.resolution_m,
            overlap_m=pc_params.required_overlap_m() if pc_params is not None else 0.0,
        )
        if survey.point_cloud is not None:
            yield _bin_tasks(ctx, survey.point_cloud, chunks)
        params = ctx.workflow.stages.ingest.model_dump(mode="json")  # one dump for all tasks
        yield _chunk_tasks(ctx, chunks, params)
        yield _mosaic_tasks(ctx, chunks, params)
        return StageOutput(artifacts={layer: LAYERS[layer][0] for layer in survey.layers})
