"""Client tile scheme: fixed-size square tiles in the working CRS.

Why not a TileMatrixSet (e.g. WebMercatorQuad via morecantile)? The twin lives in a projected,
metric working CRS; Web Mercator tiles are not metric (scale 1/cos(lat)), do not line up with
the survey's grid, and would force a resampling of footprints into EPSG:3857 for no gain. AR
clients do not need a pyramid of buildings (one LoD): they fetch the few tiles around the user,
and pick them from ``twin/index.json``, which gives every tile's WGS 84 bounds, so a client
never needs the working CRS to choose tiles.

Rule: tile ``(col, row)`` covers ``[x0 + col*s, x0 + (col+1)*s) x [y0 + row*s, y0 + (row+1)*s)``
(half-open; ``s`` = ``tile_size_m``, ``(x0, y0)`` = ``tile_origin``). A building belongs to the
one tile containing its footprint's *representative point* (``shapely.point_on_surface``:
always inside the footprint, the same rule as the heights stage). A building is never split
nor duplicated; its geometry may reach beyond its tile, and the tile's bounding volumes are
computed from the actual geometry, not from the tile square.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray


@dataclass(frozen=True)
class TileScheme:
    """Fixed square tiles in the working CRS (metres)."""

    tile_size_m: float
    origin: tuple[float, float] = (0.0, 0.0)

    def tile_id(self, col: int, row: int) -> str:
        """Stable text id, e.g. ``"800_2200"`` (column, row of the tile grid; may be negative)."""
        return f"{col}_{row}"

    def col_row(self, x: NDArray, y: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Tile column and row of points (working CRS, metres); half-open tiles."""
        s = self.tile_size_m
        col = np.floor((np.asarray(x, float) - self.origin[0]) / s).astype(np.int64)
        row = np.floor((np.asarray(y, float) - self.origin[1]) / s).astype(np.int64)
        return col, row

    def bounds(self, col: int, row: int) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) of a tile square, working CRS metres."""
        s = self.tile_size_m
        x0 = self.origin[0] + col * s
        y0 = self.origin[1] + row * s
        return (x0, y0, x0 + s, y0 + s)

    def assign(self, footprints: NDArray) -> list[str]:
        """Tile id of every footprint (shapely geometries in the working CRS)."""
        pts = shapely.point_on_surface(np.asarray(footprints, dtype=object))
        col, row = self.col_row(shapely.get_x(pts), shapely.get_y(pts))
        return [self.tile_id(int(c), int(r)) for c, r in zip(col, row, strict=True)]
