"""Writing GeoTIFF chunks and assembling them into Cloud Optimized GeoTIFFs, window by window."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import rasterio
import rasterio.shutil
from affine import Affine

from pipeline.grid import WorkingGrid
from pipeline.io.atomic import atomic_path
from pipeline.io.overviews import Resample, build_level, level_sizes

#: GDAL settings for workers: a bounded block cache keeps memory independent of survey size.
GDAL_ENV = {"GDAL_CACHEMAX": 64, "GDAL_NUM_THREADS": 1, "GDAL_MAX_DATASET_POOL_SIZE": 16}

_GDAL_TYPES = {"uint8": "Byte", "float32": "Float32", "uint16": "UInt16", "int16": "Int16"}


def use_predictor(dtype: str, compression: str) -> bool:
    """Whether a COG of ``dtype`` under ``compression`` gets a TIFF predictor.

    Integers always (horizontal differencing: imagery a fifth smaller, decoded as fast).
    Floats only without zstd: GDAL's floating-point predictor makes a zstd nDSM 9 % smaller
    but its decoding 1.6x slower (the segment stage's window reads of a 400 m survey at
    0.1 m: 0.24 vs 0.15 CPU s), and every tile of the later stages decodes the working COGs.
    """
    return not dtype.startswith("float") or compression.lower() != "zstd"


def write_geotiff(
    path: Path,
    data: np.ndarray,
    *,
    crs_wkt: str,
    transform: Affine,
    nodata: float | None,
    compression: str = "deflate",
    compression_level: int | None = None,
    alpha: bool = False,
) -> None:
    """Write a (bands, rows, cols) array as a tiled GeoTIFF, atomically."""
    bands, height, width = data.shape
    profile = dict(
        driver="GTiff",
        width=width,
        height=height,
        count=bands,
        dtype=data.dtype.name,
        crs=crs_wkt,
        transform=transform,
        nodata=nodata,
        compress=compression,
        tiled=True,
        blockxsize=256,
        blockysize=256,
    )
    if compression_level is not None:
        profile[f"{compression}_level"] = compression_level
    if alpha:
        # the last band is alpha: RGBA, or one grey band (e.g. near infrared) + alpha
        profile["photometric"] = "RGB" if bands >= 4 else "MINISBLACK"
        profile["alpha"] = "YES"
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(data)


def _vrt_xml(
    chunks: Sequence[tuple[Path, tuple[int, int, int, int]]],
    *,
    crs_wkt: str,
    transform: Affine,
    width: int,
    height: int,
    dtype: str,
    bands: int,
    nodata: float | None,
    alpha: bool,
    overviews: Sequence[Path] = (),
    scale: float | None = None,
    offset: float | None = None,
) -> str:
    gt = (transform.c, transform.a, transform.b, transform.f, transform.d, transform.e)
    parts = [
        f'<VRTDataset rasterXSize="{width}" rasterYSize="{height}">',
        f'<SRS dataAxisToSRSAxisMapping="1,2">{escape(crs_wkt)}</SRS>',
        f"<GeoTransform>{', '.join(repr(float(v)) for v in gt)}</GeoTransform>",
    ]
    if alpha:
        interps = ["Red", "Green", "Blue", "Alpha"] if bands >= 4 else ["Gray"] * (bands - 1)
        interps += ["Alpha"] * (bands - len(interps))
    else:
        interps = ["Gray"] * bands
    for b in range(1, bands + 1):
        parts.append(f'<VRTRasterBand dataType="{_GDAL_TYPES[dtype]}" band="{b}">')
        if nodata is not None:
            parts.append(f"<NoDataValue>{nodata!r}</NoDataValue>")
        parts.append(f"<ColorInterp>{interps[b - 1]}</ColorInterp>")
        # band scale/offset (physical = stored * scale + offset); the COG driver copies them
        if offset is not None:
            parts.append(f"<Offset>{float(offset)!r}</Offset>")
        if scale is not None:
            parts.append(f"<Scale>{float(scale)!r}</Scale>")
        for path, (col, row, w, h) in chunks:
            parts.append(
                "<SimpleSource>"
                f'<SourceFilename relativeToVRT="0">{escape(str(path))}</SourceFilename>'
                f"<SourceBand>{b}</SourceBand>"
                f'<SrcRect xOff="0" yOff="0" xSize="{w}" ySize="{h}"/>'
                f'<DstRect xOff="{col}" yOff="{row}" xSize="{w}" ySize="{h}"/>'
                "</SimpleSource>"
            )
        for ovr in overviews:
            parts.append(
                "<Overview>"
                f'<SourceFilename relativeToVRT="0">{escape(str(ovr))}</SourceFilename>'
                f"<SourceBand>{b}</SourceBand>"
                "</Overview>"
            )
        parts.append("</VRTRasterBand>")
    parts.append("</VRTDataset>")
    return "\n".join(parts)


def mosaic_to_cog(
    chunks: Sequence[tuple[Path, tuple[int, int, int, int]]],
    out_path: Path,
    *,
    grid: WorkingGrid,
    dtype: str,
    bands: int,
    nodata: float | None,
    alpha: bool = False,
    resample: Resample = "average",
    compression: str = "deflate",
    blocksize: int = 512,
    scale: float | None = None,
    offset: float | None = None,
    overview_chunks: Sequence[Sequence[tuple[Path, tuple[int, int, int, int]]]] | None = None,
    compression_level: int | None = None,
    predictor: bool | None = None,
) -> None:
    """Assemble non-overlapping chunk GeoTIFFs into one COG at ``out_path``, atomically.

    ``chunks`` pairs each file with its (col_off, row_off, width, height) in ``grid``.
    The full resolution streams from a VRT of the chunks; overviews (``resample``: average or
    nearest for categorical layers) are built level by level in bounded windows
    (:mod:`pipeline.io.overviews`) and handed to the COG driver as the VRT's own overviews.
    Memory depends on the block and window sizes and GDAL_CACHEMAX, not on the grid size.
    ``scale`` / ``offset`` (None = not written) set the bands' GDAL scale and offset, for
    quantised layers: readers applying them get ``stored * scale + offset``.
    ``overview_chunks`` (None = build them here) gives, per overview level (2x, 4x, ...; as many
    as :func:`~pipeline.io.overviews.level_sizes` with ``min_px=blocksize``), chunk files of that
    level already downsampled as :func:`~pipeline.io.overviews.build_level` would, with windows
    in that level's pixels: workers that hold a chunk in memory build its pyramid in parallel.
    ``compression_level`` (None = GDAL's default) and ``predictor`` (None =
    :func:`use_predictor`) tune the codec.
    """
    width, height = grid.width, grid.height
    layout = _BandLayout(grid.crs, dtype, bands, nodata, alpha, scale, offset)
    with atomic_path(out_path) as tmp:
        sizes = level_sizes(width, height, min_px=blocksize)
        files = _MosaicFiles.beside(tmp, len(sizes), prebuilt=overview_chunks is not None)
        if overview_chunks is not None and len(overview_chunks) != len(sizes):
            raise ValueError(f"{len(overview_chunks)} overview levels given, {len(sizes)} due")
        try:
            with rasterio.Env(**GDAL_ENV):
                files.base.write_text(layout.vrt(chunks, grid.transform, width, height))
                if overview_chunks is None:
                    _build_overviews(files, nodata=nodata, alpha=alpha, resample=resample)
                else:
                    _write_overview_vrts(files, overview_chunks, sizes, layout, grid)
                files.vrt.write_text(
                    layout.vrt(chunks, grid.transform, width, height, overviews=files.levels)
                )
                _copy_to_cog(
                    files.vrt,
                    tmp,
                    compression=compression,
                    blocksize=blocksize,
                    compression_level=compression_level,
                    predictor=use_predictor(dtype, compression) if predictor is None else predictor,
                )
        finally:
            files.unlink()


@dataclass(frozen=True, slots=True)
class _BandLayout:
    """What every VRT of one mosaic shares: CRS (WKT), band type and count, nodata, alpha,
    band scale / offset."""

    crs_wkt: str
    dtype: str
    bands: int
    nodata: float | None
    alpha: bool
    scale: float | None
    offset: float | None

    def vrt(
        self,
        chunks: Sequence[tuple[Path, tuple[int, int, int, int]]],
        transform: Affine,
        width: int,
        height: int,
        *,
        overviews: Sequence[Path] = (),
    ) -> str:
        """VRT XML of ``chunks`` on a ``width`` x ``height`` px grid, ``transform`` pixel -> CRS."""
        # the field names are _vrt_xml's keywords
        return _vrt_xml(
            chunks,
            width=width,
            height=height,
            transform=transform,
            overviews=overviews,
            **asdict(self),
        )


@dataclass(frozen=True, slots=True)
class _MosaicFiles:
    """The side files of one mosaic, beside its temporary COG (all removed at the end)."""

    base: Path  # VRT of the full-resolution chunks, the source of the first overview
    levels: list[Path]  # overview k = 1, 2, ...: built GeoTIFFs, or VRTs of given chunks
    vrt: Path  # the full-resolution VRT with the levels as its overviews: the COG's source

    @classmethod
    def beside(cls, tmp: Path, n_levels: int, *, prebuilt: bool) -> _MosaicFiles:
        """Names next to ``tmp``; ``prebuilt`` overview levels are VRTs of their chunks."""
        levels = [tmp.with_name(f"{tmp.stem}.ovr{k}.tif") for k in range(1, n_levels + 1)]
        if prebuilt:
            levels = [lv.with_suffix(".vrt") for lv in levels]
        return cls(tmp.with_suffix(".vrt"), levels, tmp.with_name(f"{tmp.stem}.full.vrt"))

    def unlink(self) -> None:
        """Remove whichever of the side files exist."""
        for p in (self.base, self.vrt, *self.levels):
            p.unlink(missing_ok=True)


def _build_overviews(
    files: _MosaicFiles, *, nodata: float | None, alpha: bool, resample: Resample
) -> None:
    """Each overview level downsampled 2x from the one before, starting at the full VRT."""
    previous = files.base
    for level in files.levels:
        build_level(previous, level, nodata=nodata, alpha=alpha, resample=resample)
        previous = level


def _write_overview_vrts(
    files: _MosaicFiles,
    overview_chunks: Sequence[Sequence[tuple[Path, tuple[int, int, int, int]]]],
    sizes: Sequence[tuple[int, int]],
    layout: _BandLayout,
    grid: WorkingGrid,
) -> None:
    """One VRT per level of its given chunks, on the grid coarsened to that level's size."""
    for k, level in enumerate(files.levels):
        w, h = sizes[k]
        transform = grid.transform * Affine.scale(grid.width / w, grid.height / h)
        level.write_text(layout.vrt(overview_chunks[k], transform, w, h))


def _copy_to_cog(
    vrt: Path,
    tmp: Path,
    *,
    compression: str,
    blocksize: int,
    compression_level: int | None,
    predictor: bool,
) -> None:
    """GDAL's COG driver: tiles of ``blocksize`` px, the VRT's overviews taken as they are."""
    level_option = {} if compression_level is None else {"LEVEL": compression_level}
    rasterio.shutil.copy(
        vrt,
        tmp,
        driver="COG",
        COMPRESS=compression.upper(),
        PREDICTOR="YES" if predictor else "NO",
        BLOCKSIZE=blocksize,
        OVERVIEWS="FORCE_USE_EXISTING",
        BIGTIFF="IF_SAFER",
        NUM_THREADS=1,
        **level_option,
    )
