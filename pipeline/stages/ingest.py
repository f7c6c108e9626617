"""Stage ``ingest``: input rasters onto one working grid, as COGs (ortho, dsm, dtm, ndsm).

1. :func:`prepare_survey` (before any work) checks every input raster and fixes the working
   grid: CRS (the workflow's, else the inputs' projected CRS, else the UTM zone of the centre),
   resolution (the workflow's, else the orthophoto's, else the DSM's) and extent.
2. One task per chunk warps every input into the chunk's window (GDAL WarpedVRT, so only the
   source pixels under the window are read), computes nDSM = DSM - DTM and writes chunk files.
3. One task per layer streams the chunks into a Cloud Optimized GeoTIFF.

Elevations are float32 metres with nodata :data:`~pipeline.constants.ELEVATION_NODATA`;
the orthophoto is RGBA uint8 (alpha 0 = no data).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from pyproj import CRS as ProjCRS
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT
from rasterio.warp import calculate_default_transform, transform_bounds
from rasterio.windows import Window
from rasterio.windows import transform as window_transform

from pipeline.config import Workflow
from pipeline.constants import ELEVATION_NODATA, WORK_DIR
from pipeline.errors import InputDataError, InputIOError, UserInputError
from pipeline.grid import WorkingGrid, make_tiles
from pipeline.io.cog import GDAL_ENV, mosaic_to_cog, write_geotiff
from pipeline.io.raster import RasterInfo, inspect_raster
from pipeline.manifest import GridRecord, Manifest, RasterInputInfo
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec
from pipeline.types import BBox

#: Chunk files are read once, by the COG step: compress them fast (zstd level 1).
INTERMEDIATE: dict[str, Any] = {"compression": "zstd", "compression_level": 1}

#: Output layers: role -> (file under OUT, bands, dtype, nodata).
LAYERS: dict[str, tuple[str, int, str, float | None]] = {
    "ortho": ("rasters/ortho.tif", 4, "uint8", None),
    "dsm": ("rasters/dsm.tif", 1, "float32", ELEVATION_NODATA),
    "dtm": ("rasters/dtm.tif", 1, "float32", ELEVATION_NODATA),
    "ndsm": ("rasters/ndsm.tif", 1, "float32", ELEVATION_NODATA),
}


@dataclass(frozen=True)
class Survey:
    """Checked inputs and the working grid: everything later stages need to know up front."""

    rasters: dict[str, RasterInfo]
    grid: WorkingGrid
    other_inputs: dict[str, Path] = field(default_factory=dict)

    @property
    def layers(self) -> list[str]:
        return [r for r in LAYERS if r != "ortho" or "orthophoto" in self.rasters]

    def input_files(self) -> list[tuple[str, Path]]:
        files = [(role, info.path) for role, info in self.rasters.items()]
        return files + list(self.other_inputs.items())

    def describe(self, manifest: Manifest) -> None:
        """Fill the manifest fields known before any work."""
        manifest.rasters = [
            RasterInputInfo(
                role=info.role,
                crs=info.crs_name,
                crs_normalised=info.crs_normalised,
                width=info.width,
                height=info.height,
                resolution=info.resolution,
                dtype=info.dtype,
                band_count=info.band_count,
                nodata=info.nodata,
                vertical_unit=info.vertical_unit,
                vertical_unit_source=info.vertical_unit_source,
                rescale=info.rescale,
            )
            for info in self.rasters.values()
        ]
        crs = ProjCRS.from_wkt(self.grid.crs)
        epsg = crs.to_epsg()
        manifest.working_crs = f"EPSG:{epsg}" if epsg else crs.name
        manifest.vertical_datum = next(
            (i.vertical_crs for i in self.rasters.values() if i.vertical_crs), None
        )
        manifest.grid = GridRecord(
            crs_wkt=self.grid.crs,
            transform=tuple(self.grid.transform)[:6],  # type: ignore[arg-type]
            width=self.grid.width,
            height=self.grid.height,
            resolution_m=self.grid.resolution_m,
        )


def _working_crs(workflow: Workflow, infos: list[RasterInfo]) -> ProjCRS:
    if workflow.crs:
        return ProjCRS.from_user_input(workflow.crs)
    for info in infos:
        if info.is_projected:
            crs = ProjCRS.from_wkt(info.crs_wkt)
            # A compound CRS (e.g. RD New + NAP) works horizontally in its projected part.
            return crs.sub_crs_list[0] if crs.sub_crs_list else crs
    dsm = next(i for i in infos if i.role == "dsm")
    w, s, e, n = transform_bounds(dsm.crs_wkt, "EPSG:4326", *dsm.bounds)
    lon, lat = (w + e) / 2, (s + n) / 2
    utm = query_utm_crs_info(
        datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat)
    )
    return ProjCRS.from_epsg(utm[0].code)


def _resolution_m(workflow: Workflow, infos: list[RasterInfo], crs_wkt: str) -> float:
    if workflow.grid.resolution_m:
        return workflow.grid.resolution_m
    ref = next((i for i in infos if i.role == "orthophoto"), None) or next(
        i for i in infos if i.role == "dsm"
    )
    if ProjCRS.from_wkt(ref.crs_wkt).equals(ProjCRS.from_wkt(crs_wkt), ignore_axis_order=True):
        return min(ref.resolution)
    transform, _, _ = calculate_default_transform(
        ref.crs_wkt, crs_wkt, ref.width, ref.height, *ref.bounds
    )
    return abs(transform.a)


def _intersect(a: BBox, b: BBox) -> BBox | None:
    box = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return box if box[0] < box[2] and box[1] < box[3] else None


def _extent(workflow: Workflow, infos: list[RasterInfo], crs_wkt: str) -> BBox:
    boxes = {i.role: transform_bounds(i.crs_wkt, crs_wkt, *i.bounds, densify_pts=21) for i in infos}
    roles = list(boxes)
    for i, a in enumerate(roles):
        for b in roles[i + 1 :]:
            if _intersect(boxes[a], boxes[b]) is None:
                raise InputDataError(
                    f"the {a} and {b} rasters do not overlap ({a} covers "
                    f"{_fmt(boxes[a])}, {b} covers {_fmt(boxes[b])} in the working CRS)",
                    path=next(x.path for x in infos if x.role == b),
                )
    values = list(boxes.values())
    if workflow.grid.extent == "union":
        return (
            min(v[0] for v in values),
            min(v[1] for v in values),
            max(v[2] for v in values),
            max(v[3] for v in values),
        )
    box = values[0]
    for v in values[1:]:
        nxt = _intersect(box, v)
        if nxt is None:
            raise InputDataError("the input rasters have no area in common", path=infos[0].path)
        box = nxt
    return box


def _fmt(b: BBox) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in b) + ")"


def prepare_survey(workflow: Workflow) -> Survey:
    """Check every input and fix the working grid; no output is written.

    Raises
    ------
    UserInputError
        A missing, corrupt, unreferenced or implausible input, or inputs that do not overlap.
    """
    inputs = workflow.inputs
    infos = []
    for role in ("orthophoto", "dsm", "dtm"):
        path = getattr(inputs, role)
        if path is not None:
            infos.append(inspect_raster(path, role, vertical_unit=inputs.vertical_unit))
    others = {}
    if inputs.records is not None:
        if not inputs.records.exists():
            raise InputIOError(
                "records file not found", path=inputs.records, field="inputs.records"
            )
        others["records"] = inputs.records
    crs = _working_crs(workflow, infos)
    if not crs.is_projected:
        raise UserInputError("working CRS is not projected", field="crs")
    crs_wkt = crs.to_wkt()
    res = _resolution_m(workflow, infos, crs_wkt)
    grid = WorkingGrid.from_bounds(
        crs_wkt, _extent(workflow, infos, crs_wkt), res, origin_m=workflow.grid.origin_m
    )
    return Survey(rasters={i.role: i for i in infos}, grid=grid, other_inputs=others)


# --- tasks (run on dask workers) -------------------------------------------------------------


def _imagery_resampling(name: str, src_res: float, dst_res: float) -> Resampling:
    if name == "auto":
        return Resampling.average if dst_res > 1.5 * src_res else Resampling.nearest
    return Resampling[name]


def _warp_elevation(
    source: Mapping[str, Any], grid: WorkingGrid, window: Window, resampling: str
) -> np.ma.MaskedArray:
    with (
        rasterio.open(source["path"]) as src,
        WarpedVRT(
            src,
            src_crs=source["crs_wkt"],
            crs=grid.crs,
            transform=grid.transform,
            width=grid.width,
            height=grid.height,
            resampling=Resampling[resampling],
            src_nodata=src.nodata,
            nodata=ELEVATION_NODATA if src.nodata is None else src.nodata,
        ) as vrt,
    ):
        data = vrt.read(1, window=window, masked=True).astype("float64")
    data = data * source["band_scale"] + source["band_offset"]
    return (data * source["scale_to_m"]).astype("float32")


def _warp_imagery(
    source: Mapping[str, Any], grid: WorkingGrid, window: Window, resampling: str
) -> np.ndarray:
    with rasterio.open(source["path"]) as src:
        method = _imagery_resampling(resampling, min(source["resolution"]), grid.resolution_m)
        with WarpedVRT(
            src,
            src_crs=source["crs_wkt"],
            crs=grid.crs,
            transform=grid.transform,
            width=grid.width,
            height=grid.height,
            resampling=method,
        ) as vrt:
            rgb = vrt.read(list(source["rgb_bands"]), window=window)
            valid = vrt.dataset_mask(window=window) > 127
    if source["rescale"] is not None:
        lo, hi = source["rescale"]
        rgb = np.clip((rgb.astype("float32") - lo) * (255.0 / (hi - lo)), 0, 255)
        rgb = np.rint(rgb)
    out = np.zeros((4, *valid.shape), dtype="uint8")
    out[:3] = np.where(valid, rgb, 0)
    out[3] = np.where(valid, 255, 0)
    return out


def ingest_chunk(
    *,
    sources: Mapping[str, Mapping[str, Any]],
    grid: Mapping[str, Any],
    window: tuple[int, int, int, int],
    outputs: Mapping[str, str],
    params: Mapping[str, Any],
) -> dict[str, Any]:
    """Warp every input into one chunk ``window`` (col, row, width, height) of the grid."""
    wg = WorkingGrid.from_dict(dict(grid))
    win = Window(*window)
    transform = window_transform(win, wg.transform)
    counts: dict[str, int] = {}
    try:
        with rasterio.Env(**GDAL_ENV):
            dsm = _warp_elevation(sources["dsm"], wg, win, params["elevation_resampling"])
            dtm = _warp_elevation(sources["dtm"], wg, win, params["elevation_resampling"])
            ndsm = dsm - dtm
            for layer, arr in (("dsm", dsm), ("dtm", dtm), ("ndsm", ndsm)):
                filled = np.ma.filled(arr, ELEVATION_NODATA).astype("float32")[None]
                counts[layer] = int(np.count_nonzero(~np.ma.getmaskarray(arr)))
                write_geotiff(
                    Path(outputs[layer]),
                    filled,
                    crs_wkt=wg.crs,
                    transform=transform,
                    nodata=ELEVATION_NODATA,
                    **INTERMEDIATE,
                )
            if "orthophoto" in sources:
                rgba = _warp_imagery(sources["orthophoto"], wg, win, params["imagery_resampling"])
                counts["ortho"] = int(np.count_nonzero(rgba[3]))
                write_geotiff(
                    Path(outputs["ortho"]),
                    rgba,
                    crs_wkt=wg.crs,
                    transform=transform,
                    nodata=None,
                    **INTERMEDIATE,
                    alpha=True,
                )
    except rasterio.errors.RasterioIOError as exc:
        raise InputIOError(f"read failed while warping window {window} (GDAL: {exc})") from None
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
        crs_wkt=wg.crs,
        transform=wg.transform,
        width=wg.width,
        height=wg.height,
        dtype=dtype,
        bands=bands,
        nodata=nodata,
        alpha=layer == "ortho",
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


class IngestStage:
    """GeoTIFF inputs -> COGs on the working grid (roles ortho, dsm, dtm, ndsm)."""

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
        params = ctx.workflow.stages.ingest.model_dump(mode="json")
        grid_doc = survey.grid.to_dict()
        sources = {role: _source_doc(info) for role, info in survey.rasters.items()}
        source_paths = tuple(info.path for info in survey.rasters.values())
        layers = survey.layers
        chunk_m = params["chunk_size_px"] * survey.grid.resolution_m
        chunks = make_tiles(survey.grid, tile_size_m=chunk_m, overlap_m=0.0)

        def rel(layer: str, chunk_id: str) -> str:
            return f"{WORK_DIR}/ingest/{layer}/{chunk_id}.tif"

        specs = []
        for c in chunks:
            win = (int(c.core.col_off), int(c.core.row_off), int(c.core.width), int(c.core.height))
            outs = {layer: str(ctx.out_dir / rel(layer, c.id)) for layer in layers}
            specs.append(
                TaskSpec(
                    name=f"chunk-{c.id}",
                    func=ingest_chunk,
                    kwargs={
                        "sources": sources,
                        "grid": grid_doc,
                        "window": win,
                        "outputs": outs,
                        "params": params,
                    },
                    outputs=tuple(rel(layer, c.id) for layer in layers),
                    inputs=source_paths,
                    params={"grid": grid_doc, "window": win, "sources": sources},
                )
            )
        yield specs

        mosaics = []
        for layer in layers:
            parts = [
                (
                    str(ctx.out_dir / rel(layer, c.id)),
                    (
                        int(c.core.col_off),
                        int(c.core.row_off),
                        int(c.core.width),
                        int(c.core.height),
                    ),
                )
                for c in chunks
            ]
            mosaics.append(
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
        yield mosaics
        return StageOutput(artifacts={layer: LAYERS[layer][0] for layer in layers})
