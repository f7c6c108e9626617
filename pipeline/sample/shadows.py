"""Cast shadows from a fixed sun, using the DSM heights.

The ray march runs once on a coarse DSM of the whole survey and yields, per coarse cell, the
"horizon height" H: the lowest surface height that still sees the sun. A fine pixel is in
shadow where its own DSM height is below H resampled to it, which keeps shadow edges at the
fine resolution's heights while the march stays cheap.
"""

from __future__ import annotations

import numpy as np

from pipeline.sample.grid import Grid
from pipeline.sample.noise import bilinear_outer

MAX_OBJECT_M = 40.0  # tallest object above the terrain that can cast a shadow
SOFT_M = 0.25  # height band over which a pixel goes from lit to shadowed


def horizon_height(
    dsm: np.ndarray, gsd_m: float, azimuth_deg: float, elevation_deg: float
) -> np.ndarray:
    """Lowest lit height (m) per cell of a coarse DSM (m) for a sun at azimuth/elevation (deg).

    Azimuth is clockwise from grid north; the march starts 1 m from the cell so a surface
    never shades itself at its own cell.
    """
    tan_e = np.tan(np.radians(elevation_deg))
    az = np.radians(azimuth_deg)
    # toward the sun: east = +col, north = -row
    sc, sr = np.sin(az), -np.cos(az)
    h, w = dsm.shape
    horizon = np.full(dsm.shape, -1.0e4, np.float32)  # finite: resampled later
    d_max = MAX_OBJECT_M / tan_e
    for d in np.arange(1.0, d_max + gsd_m, gsd_m):
        dr = int(round(d * sr / gsd_m))
        dc = int(round(d * sc / gsd_m))
        if abs(dr) >= h or abs(dc) >= w:
            break
        # horizon[r, c] = max(horizon, dsm[r + dr, c + dc] - d * tan_e) where inside
        dst_r = slice(max(0, -dr), h - max(0, dr))
        src_r = slice(max(0, dr), h - max(0, -dr))
        dst_c = slice(max(0, -dc), w - max(0, dc))
        src_c = slice(max(0, dc), w - max(0, -dc))
        np.maximum(
            horizon[dst_r, dst_c],
            dsm[src_r, src_c] - np.float32(d * tan_e),
            out=horizon[dst_r, dst_c],
        )
    return horizon


def shadow_fraction(
    horizon: np.ndarray, coarse: Grid, fine: Grid, row0: int, dsm_fine: np.ndarray
) -> np.ndarray:
    """Shadow fraction (0 lit .. 1 shadowed) of fine rows ``row0:`` with heights ``dsm_fine``."""
    h = dsm_fine.shape[0]
    ys = fine.row_y(row0, row0 + h)
    xs = fine.col_x(0, fine.width)
    rows = (coarse.y0 - ys) / coarse.gsd_m - 0.5
    cols = (xs - coarse.x0) / coarse.gsd_m - 0.5
    hz = bilinear_outer(horizon, rows, cols)
    return np.clip((hz - dsm_fine) / np.float32(SOFT_M) + 0.5, 0.0, 1.0)
