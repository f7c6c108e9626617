"""The working grid and the tile grid shared by every stage.

The working grid is north-up with square pixels in a projected, metric CRS. Tiles partition it
into core windows (each pixel in exactly one core) padded by an overlap margin on every side,
clipped to the grid. Stages compute on the padded window and keep results of the core, so
results do not depend on the tile decomposition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from affine import Affine
from rasterio.crs import CRS
from rasterio.windows import Window, from_bounds
from rasterio.windows import bounds as window_bounds

from pipeline.types import BBox


@dataclass(frozen=True, slots=True)
class WorkingGrid:
    """A north-up raster grid in the working CRS.

    Attributes
    ----------
    crs:
        Working CRS as WKT (projected, metres).
    transform:
        Affine pixel -> CRS transform; ``transform.a`` is the pixel size in metres.
    width, height:
        Size in pixels.
    """

    crs: str
    transform: Affine
    width: int
    height: int

    @property
    def resolution_m(self) -> float:
        return float(self.transform.a)

    @property
    def bounds(self) -> BBox:
        """(left, bottom, right, top) in the working CRS, metres."""
        left, top = self.transform.c, self.transform.f
        return (
            left,
            top - self.height * self.resolution_m,
            left + self.width * self.resolution_m,
            top,
        )

    @property
    def rasterio_crs(self) -> CRS:
        return CRS.from_wkt(self.crs)

    @classmethod
    def from_bounds(
        cls,
        crs: str,
        bounds: BBox,
        resolution_m: float,
        *,
        origin_m: tuple[float, float] = (0.0, 0.0),
    ) -> WorkingGrid:
        """Smallest grid of ``resolution_m`` pixels covering ``bounds`` (CRS units, metres).

        Pixel edges are aligned to ``origin_m + k * resolution_m`` so that grids built from the
        same origin and resolution coincide cell for cell.
        """
        left, bottom, right, top = bounds
        ox, oy = origin_m
        r = resolution_m
        # Snap outwards; the tolerance (1e-6 px) keeps bounds that are multiples up to float error
        # (e.g. 6277600.2 / 0.2) from growing a spurious row or column.
        x0 = ox + math.floor((left - ox) / r + 1e-6) * r
        x1 = ox + math.ceil((right - ox) / r - 1e-6) * r
        y0 = oy + math.floor((bottom - oy) / r + 1e-6) * r
        y1 = oy + math.ceil((top - oy) / r - 1e-6) * r
        width = max(1, round((x1 - x0) / r))
        height = max(1, round((y1 - y0) / r))
        return cls(crs=crs, transform=Affine(r, 0.0, x0, 0.0, -r, y1), width=width, height=height)

    def to_dict(self) -> dict[str, object]:
        return {
            "crs": self.crs,
            "transform": list(self.transform)[:6],
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> WorkingGrid:
        t = data["transform"]
        return cls(
            crs=str(data["crs"]),
            transform=Affine(*t),  # type: ignore[misc]
            width=int(data["width"]),  # type: ignore[arg-type]
            height=int(data["height"]),  # type: ignore[arg-type]
        )


@dataclass(frozen=True, slots=True)
class Tile:
    """One tile: a core window and the padded window that stages read.

    ``row``/``col`` index the tile in the tile grid; ``id`` is ``"r{row:03d}c{col:03d}"``.
    Windows are in pixels of the working grid; ``core_in_padded`` locates the core inside the
    padded array.
    """

    row: int
    col: int
    core: Window
    padded: Window

    @property
    def id(self) -> str:
        return f"r{self.row:03d}c{self.col:03d}"

    @property
    def core_in_padded(self) -> Window:
        return Window(
            self.core.col_off - self.padded.col_off,
            self.core.row_off - self.padded.row_off,
            self.core.width,
            self.core.height,
        )

    def core_bounds(self, grid: WorkingGrid) -> BBox:
        return tuple(window_bounds(self.core, grid.transform))  # type: ignore[return-value]

    def padded_bounds(self, grid: WorkingGrid) -> BBox:
        return tuple(window_bounds(self.padded, grid.transform))  # type: ignore[return-value]


def covering_window(bounds: BBox, transform: Affine) -> Window:
    """The whole-pixel window holding ``bounds`` (xmin, ymin, xmax, ymax, CRS units) entirely:
    near edges floored, far edges ceiled (rounding offsets and lengths separately can lose the
    last pixel column or row). North-up ``transform``; not clipped to any raster."""
    win = from_bounds(*bounds, transform=transform)
    col0, row0 = math.floor(win.col_off), math.floor(win.row_off)
    col1 = math.ceil(win.col_off + win.width)
    row1 = math.ceil(win.row_off + win.height)
    return Window(col0, row0, col1 - col0, row1 - row0)


def window_tuple(window: Window) -> tuple[int, int, int, int]:
    """(col_off, row_off, width, height) of a whole-pixel window, as plain ints (JSON-able)."""
    return (int(window.col_off), int(window.row_off), int(window.width), int(window.height))


def make_tiles(grid: WorkingGrid, *, tile_size_m: float, overlap_m: float) -> list[Tile]:
    """Partition ``grid`` into tiles of ``tile_size_m`` (metres) padded by ``overlap_m``.

    Tile edges fall on whole pixels; the last row/column of tiles may be smaller. Returned in
    row-major order.
    """
    size_px = max(1, round(tile_size_m / grid.resolution_m))
    pad_px = max(0, round(overlap_m / grid.resolution_m))
    tiles: list[Tile] = []
    for row, r0 in enumerate(range(0, grid.height, size_px)):
        for col, c0 in enumerate(range(0, grid.width, size_px)):
            h = min(size_px, grid.height - r0)
            w = min(size_px, grid.width - c0)
            pr0, pc0 = max(0, r0 - pad_px), max(0, c0 - pad_px)
            pr1, pc1 = min(grid.height, r0 + h + pad_px), min(grid.width, c0 + w + pad_px)
            tiles.append(
                Tile(
                    row=row,
                    col=col,
                    core=Window(c0, r0, w, h),
                    padded=Window(pc0, pr0, pc1 - pc0, pr1 - pr0),
                )
            )
    return tiles
