"""Overview pyramids built level by level, each from the one before, in bounded windows.

GDAL's own overview generation (COG driver, ``OVERVIEWS=AUTO``) reads strips whose height grows
with the decimation factor across the raster's whole width, so its memory grows with the survey
(about 230 MB for an 8000 px wide float raster). Here level k is a tiled GeoTIFF computed from
level k-1 in windows of ``WINDOW_PX`` output pixels, so memory depends on that window only.

Downsampling is 2x2: ``average`` ignores nodata (a cell is nodata only when all four are) and,
for RGBA, averages colour over pixels with alpha and keeps alpha 255 where any pixel had it;
``nearest`` (categorical layers: classes, flags) keeps the top-left valid value.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np
import rasterio
from rasterio.windows import Window

WINDOW_PX = 256

Resample = Literal["average", "nearest"]


def level_sizes(width: int, height: int, *, min_px: int) -> list[tuple[int, int]]:
    """Sizes of the overview levels (halving) until both sides are at most ``min_px``."""
    sizes = []
    while max(width, height) > min_px:
        width, height = (width + 1) // 2, (height + 1) // 2
        sizes.append((width, height))
    return sizes


def _pad_even(data: np.ndarray, fill: float) -> np.ndarray:
    _, h, w = data.shape
    if h % 2 or w % 2:
        data = np.pad(data, ((0, 0), (0, h % 2), (0, w % 2)), constant_values=fill)
    return data


def downsample2(
    data: np.ndarray, *, nodata: float | None, alpha: bool, resample: Resample
) -> np.ndarray:
    """2x2 downsampling of a (bands, rows, cols) block (see the module docstring)."""
    fill = 0 if alpha or nodata is None else nodata
    data = _pad_even(data, fill)
    b, h, w = data.shape
    quad = (
        data.reshape(b, h // 2, 2, w // 2, 2).transpose(0, 1, 3, 2, 4).reshape(b, h // 2, w // 2, 4)
    )
    if alpha:
        valid = quad[-1] > 0
    elif nodata is not None:
        valid = (quad != nodata).all(axis=0)
    else:
        valid = np.ones(quad.shape[1:], dtype=bool)
    any_valid = valid.any(axis=-1)
    if resample == "nearest":
        first = np.argmax(valid, axis=-1)
        out = np.take_along_axis(quad, first[None, ..., None], axis=-1)[..., 0]
    else:
        weights = valid.astype(np.float32)
        total = weights.sum(axis=-1)
        mean = (quad.astype(np.float64) * weights).sum(axis=-1) / np.maximum(total, 1)
        out = np.rint(mean) if np.issubdtype(data.dtype, np.integer) else mean
        out = out.astype(data.dtype)
    if alpha:
        out[-1] = np.where(any_valid, 255, 0)
        out[:-1] = np.where(any_valid, out[:-1], 0)
    elif nodata is not None:
        out = np.where(any_valid, out, np.asarray(nodata, dtype=data.dtype))
    return out


def _windows(width: int, height: int) -> Iterator[Window]:
    for row in range(0, height, WINDOW_PX):
        for col in range(0, width, WINDOW_PX):
            yield Window(col, row, min(WINDOW_PX, width - col), min(WINDOW_PX, height - row))


def build_level(
    src_path: Path, dst_path: Path, *, nodata: float | None, alpha: bool, resample: Resample
) -> None:
    """Write ``dst_path``: ``src_path`` halved (tiled GeoTIFF, zstd level 1: read once)."""
    with rasterio.open(src_path) as src:
        width, height = (src.width + 1) // 2, (src.height + 1) // 2
        profile = dict(
            driver="GTiff",
            width=width,
            height=height,
            count=src.count,
            dtype=src.dtypes[0],
            crs=src.crs,
            transform=src.transform * src.transform.scale(src.width / width, src.height / height),
            nodata=nodata,
            tiled=True,
            blockxsize=256,
            blockysize=256,
            compress="zstd",
            zstd_level=1,
        )
        with rasterio.open(dst_path, "w", **profile) as dst:
            for win in _windows(width, height):
                src_win = Window(
                    win.col_off * 2,
                    win.row_off * 2,
                    min(win.width * 2, src.width - win.col_off * 2),
                    min(win.height * 2, src.height - win.row_off * 2),
                )
                block = src.read(window=src_win)
                out = downsample2(block, nodata=nodata, alpha=alpha, resample=resample)
                dst.write(out[:, : int(win.height), : int(win.width)], window=win)
