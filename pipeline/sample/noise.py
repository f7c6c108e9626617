"""Coordinate-hashed value noise: the same world point always gets the same value.

Hashing the lattice (instead of drawing from a stream) makes textures seamless across the
horizontal strips the generator renders one at a time, whatever the strip height.
"""

from __future__ import annotations

import numpy as np

from pipeline.sample.grid import Grid

_P1 = np.uint64(0x9E3779B97F4A7C15)
_P2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def stream_key(seed: int, stream: int) -> int:
    """A 64-bit key for one named noise stream of one seed."""
    return (int(seed) * 1_000_003 + int(stream) * 7_919 + 12_345) % (1 << 64)


def hash_uniform(iy: np.ndarray, ix: np.ndarray, key: int) -> np.ndarray:
    """Uniform [0, 1) values from integer lattice coordinates (broadcast) and a key."""
    h = (np.asarray(iy).astype(np.uint64) * _P1) ^ (np.asarray(ix).astype(np.uint64) * _P2)
    h = h ^ np.uint64(key)
    h ^= h >> np.uint64(30)
    h *= _M1
    h ^= h >> np.uint64(27)
    h *= _M2
    h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) * (2.0**-53)


def bilinear_outer(
    lattice: np.ndarray, rows: np.ndarray, cols: np.ndarray, *, smooth: bool = False
) -> np.ndarray:
    """Sample a 2-D array bilinearly at the outer product of fractional row/col coordinates.

    Parameters
    ----------
    lattice:
        (m, n) array.
    rows, cols:
        Fractional indices into ``lattice`` (clamped to its edges), shapes (h,) and (w,).
    smooth:
        Use smoothstep weights (value noise) instead of linear ones.

    Returns
    -------
    numpy.ndarray
        (h, w) float32 array.
    """
    m, n = lattice.shape
    rows = np.clip(rows, 0.0, m - 1.000001)
    cols = np.clip(cols, 0.0, n - 1.000001)
    r0 = np.floor(rows).astype(np.intp)
    c0 = np.floor(cols).astype(np.intp)
    tr = rows - r0
    tc = cols - c0
    if smooth:
        tr = tr * tr * (3.0 - 2.0 * tr)
        tc = tc * tc * (3.0 - 2.0 * tc)
    lat = lattice.astype(np.float32, copy=False)
    r1 = np.minimum(r0 + 1, m - 1)
    c1 = np.minimum(c0 + 1, n - 1)
    # rows first on the small lattice, then columns at full size
    tmp = lat[r0] * (1.0 - tr)[:, None].astype(np.float32) + lat[r1] * tr[:, None].astype(
        np.float32
    )
    out = tmp[:, c0] * (1.0 - tc).astype(np.float32) + tmp[:, c1] * tc.astype(np.float32)
    return out


def value_noise(grid: Grid, row0: int, row1: int, cell_m: float, key: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] on rows ``row0:row1`` of a grid, lattice of ``cell_m`` m.

    The lattice is anchored to the grid origin, so values depend only on the world position.
    """
    fx = (grid.col_x(0, grid.width) - grid.x0) / cell_m
    fy = (grid.y0 - grid.row_y(row0, row1)) / cell_m
    ix0 = int(np.floor(fx[0]))
    iy0 = int(np.floor(fy[0]))
    ix = np.arange(ix0, int(np.floor(fx[-1])) + 2)
    iy = np.arange(iy0, int(np.floor(fy[-1])) + 2)
    lattice = hash_uniform(iy[:, None], ix[None, :], key) * 2.0 - 1.0
    return bilinear_outer(lattice, fy - iy0, fx - ix0, smooth=True)


def fbm(grid: Grid, row0: int, row1: int, cell_m: float, key: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value-noise octaves (halving cell size and amplitude), about [-1, 1]."""
    out = np.zeros((row1 - row0, grid.width), np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        out += np.float32(amp) * value_noise(grid, row0, row1, cell_m / 2**k, key + 97 * k)
        total += amp
        amp *= 0.5
    out /= np.float32(total)
    return out
