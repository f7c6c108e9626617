"""One-pass binning of points into per-window spill files (LAS has no spatial index).

A single streaming pass over every file (chunk by chunk) assigns each point to the grid cell
it falls in and appends it to the spill file of every padded window containing that cell
(points in overlaps go to several windows). Each window's spill becomes one compact ``.npy``
of :data:`SPILL_DTYPE` records (30 bytes a point), so rasterising a window later reads only
its own points. Memory is bounded by one chunk; disk by the points times the overlap factor.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pyproj import CRS as ProjCRS
from pyproj import Transformer
from rasterio.windows import Window

from pipeline.errors import CRSError
from pipeline.io.atomic import atomic_path
from pipeline.pointcloud.reader import PointChunk, PointCloudSurvey, iter_chunks

#: Spill record: cell column and row in the window, position inside the cell (fraction of a
#: pixel, 0-1, +x east, +y south), height (metres), ASPRS class, return number and count,
#: flags (bit 0 = withheld), 16-bit colour. Cell and fraction are computed from the global grid
#: position in float64, so a point gets identical values in every window holding it.
SPILL_DTYPE = np.dtype(
    [
        ("col", "<i4"),
        ("row", "<i4"),
        ("fx", "<f4"),
        ("fy", "<f4"),
        ("z", "<f4"),
        ("classification", "u1"),
        ("return_number", "u1"),
        ("number_of_returns", "u1"),
        ("flags", "u1"),
        ("red", "<u2"),
        ("green", "<u2"),
        ("blue", "<u2"),
    ]
)
FLAG_WITHHELD = 1


class GridLike(Protocol):
    """Anything with the working-grid attributes (see :class:`pipeline.grid.WorkingGrid`)."""

    crs: str
    transform: Any
    width: int
    height: int


def _window_ints(window: Window) -> tuple[int, int, int, int]:
    """(col_off, row_off, width, height) as ints; windows must lie on whole pixels."""
    vals = (window.col_off, window.row_off, window.width, window.height)
    ints = tuple(round(v) for v in vals)
    if any(abs(v - i) > 1e-6 for v, i in zip(vals, ints, strict=True)):
        raise ValueError(f"window {window} is not on whole pixels")
    return ints  # type: ignore[return-value]


class _Projector:
    """x, y of the survey CRS -> grid CRS (identity when they are equivalent)."""

    def __init__(self, survey: PointCloudSurvey, grid: GridLike) -> None:
        src, dst = ProjCRS.from_wkt(survey.crs), ProjCRS.from_user_input(grid.crs)
        if not dst.is_projected:
            raise CRSError(
                f"working grid CRS {dst.name!r} is not projected; expected metres", field="crs"
            )
        same = src.equals(dst, ignore_axis_order=True)
        self._tf = None if same else Transformer.from_crs(src, dst, always_xy=True)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._tf is None:
            return x, y
        return self._tf.transform(x, y)


def grid_position(grid: GridLike, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fractional grid (column, row) of points (grid CRS, metres), float64."""
    t = grid.transform
    res = float(t.a)
    return (x - t.c) / res, (t.f - y) / res


def _records(
    chunk: PointChunk,
    gx: np.ndarray,
    gy: np.ndarray,
    col: np.ndarray,
    row: np.ndarray,
    sel: np.ndarray,
    col_off: int,
    row_off: int,
) -> np.ndarray:
    out = np.empty(int(sel.sum()), dtype=SPILL_DTYPE)
    out["col"] = col[sel] - col_off
    out["row"] = row[sel] - row_off
    out["fx"] = np.clip(gx[sel] - col[sel], 0.0, np.nextafter(np.float32(1), np.float32(0)))
    out["fy"] = np.clip(gy[sel] - row[sel], 0.0, np.nextafter(np.float32(1), np.float32(0)))
    out["z"] = chunk.z[sel]
    out["classification"] = chunk.classification[sel]
    out["return_number"] = chunk.return_number[sel]
    out["number_of_returns"] = chunk.number_of_returns[sel]
    out["flags"] = np.where(chunk.withheld[sel], FLAG_WITHHELD, 0)
    if chunk.rgb is not None:
        rgb = chunk.rgb[sel]
        out["red"], out["green"], out["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    else:
        out["red"] = out["green"] = out["blue"] = 0
    return out


def _iter_window_records(
    survey: PointCloudSurvey, grid: GridLike, windows: Sequence[Window]
) -> Iterator[tuple[int, np.ndarray]]:
    """Stream (window index, records) for every chunk of every file of the survey."""
    project = _Projector(survey, grid)
    wins = np.array([_window_ints(w) for w in windows], dtype=np.int64).reshape(-1, 4)
    for info in survey.files:
        for chunk in iter_chunks(info.path, chunk_points=survey.chunk_points):
            x, y = project(chunk.x, chunk.y)
            gx, gy = grid_position(grid, x, y)
            col, row = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
            c0, c1, r0, r1 = col.min(), col.max(), row.min(), row.max()
            # Chunks are spatially coherent in practice: test only windows the chunk touches.
            near = np.nonzero(
                (wins[:, 0] <= c1)
                & (wins[:, 0] + wins[:, 2] > c0)
                & (wins[:, 1] <= r1)
                & (wins[:, 1] + wins[:, 3] > r0)
            )[0]
            for i in near:
                wc, wr, ww, wh = wins[i]
                sel = (col >= wc) & (col < wc + ww) & (row >= wr) & (row < wr + wh)
                if sel.any():
                    yield int(i), _records(chunk, gx, gy, col, row, sel, wc, wr)


@dataclass(frozen=True, slots=True)
class PointBins:
    """Spill files of :func:`bin_points`: ``paths[i]`` holds the points of ``windows[i]``."""

    windows: tuple[Window, ...]
    paths: tuple[Path, ...]
    counts: tuple[int, ...]

    def index_of(self, window: Window) -> int:
        key = _window_ints(window)
        for i, w in enumerate(self.windows):
            if _window_ints(w) == key:
                return i
        raise KeyError(f"window {window} was not binned")

    def load(self, window: Window) -> np.ndarray:
        """Records of ``window`` (memory-mapped, read-only)."""
        path = self.paths[self.index_of(window)]
        return np.load(path, mmap_mode="r") if self.counts[self.index_of(window)] else np.load(path)


def _write_npy_from_raw(raw: Path, final: Path, n: int) -> None:
    """Header + raw records -> ``final`` atomically, streaming (no whole-array copy in memory)."""
    with atomic_path(final) as tmp, open(tmp, "wb") as out:
        header = {"descr": np.lib.format.dtype_to_descr(SPILL_DTYPE), "fortran_order": False}
        header["shape"] = (n,)
        np.lib.format.write_array_header_1_0(out, header)
        if n:
            with open(raw, "rb") as src:
                shutil.copyfileobj(src, out, 4 << 20)
    raw.unlink(missing_ok=True)


def bin_points(
    survey: PointCloudSurvey,
    grid: GridLike,
    windows: Sequence[Window],
    work_dir: str | Path,
) -> PointBins:
    """Bin every point of ``survey`` into one spill file per padded window, in one pass.

    Parameters
    ----------
    survey:
        Scanned files (:func:`~pipeline.pointcloud.reader.scan_point_clouds`).
    grid:
        Working grid (CRS WKT, north-up transform in metres, width, height). Points are
        reprojected to its CRS when the survey's differs.
    windows:
        Padded windows (pixels of ``grid``), typically ``[tile.padded for tile in tiles]``.
    work_dir:
        Folder for ``points_XXXX.npy`` (created; files appear only when complete).

    Returns
    -------
    PointBins
        Paths and point counts per window.
    """
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    width = max(4, int(math.log10(max(len(windows), 1))) + 1)
    finals = [work / f"points_{i:0{width}d}.npy" for i in range(len(windows))]
    raws = [f.with_name(f".{f.stem}.tmp-raw") for f in finals]
    counts = [0] * len(windows)
    try:
        for r in raws:
            r.unlink(missing_ok=True)
        for i, records in _iter_window_records(survey, grid, windows):
            with open(raws[i], "ab") as fh:
                fh.write(records.tobytes())
            counts[i] += len(records)
        for raw, final, n in zip(raws, finals, counts, strict=True):
            _write_npy_from_raw(raw, final, n)
    finally:
        for r in raws:
            if r.exists():
                os.unlink(r)
    return PointBins(windows=tuple(windows), paths=tuple(finals), counts=tuple(counts))


def window_points(survey: PointCloudSurvey, grid: GridLike, window: Window) -> np.ndarray:
    """Records of one window by streaming the whole survey (no spill; for small surveys)."""
    parts = [rec for _, rec in _iter_window_records(survey, grid, [window])]
    return np.concatenate(parts) if parts else np.empty(0, dtype=SPILL_DTYPE)
