"""Small synthetic DSM/DTM scenes with known buildings, for tests and the benchmark."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from affine import Affine


@dataclass(frozen=True)
class SyntheticBuilding:
    id: str
    footprint: shapely.Polygon
    roof_type: str  # flat | shed | gable | hip | multi-level
    eave_height: float  # metres above the terrain at the centroid
    ridge_height: float


def terrain(x: np.ndarray, y: np.ndarray, slope: tuple[float, float] = (0.03, -0.02)) -> np.ndarray:
    """A tilted plane (metres), 50 m at the origin."""
    return 50.0 + slope[0] * x + slope[1] * y


def roof_height(b: SyntheticBuilding, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Roof above the building's ground (metres) at points inside its axis-aligned footprint."""
    x0, y0, x1, y1 = b.footprint.bounds
    rise = b.ridge_height - b.eave_height
    if b.roof_type == "flat":
        return np.full(np.shape(x), b.eave_height)
    if b.roof_type == "shed":
        return b.eave_height + rise * (y - y0) / (y1 - y0)
    if b.roof_type == "gable":  # ridge along x (the long side)
        half = (y1 - y0) / 2
        return b.eave_height + rise * (1 - np.abs(y - (y0 + half)) / half)
    if b.roof_type == "hip":
        half = min(x1 - x0, y1 - y0) / 2
        d = np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))
        return b.eave_height + rise * np.clip(d / half, 0, 1)
    if b.roof_type == "multi-level":  # west half low, east half high
        return np.where(x < (x0 + x1) / 2, b.eave_height, b.ridge_height)
    raise ValueError(b.roof_type)


def render(
    buildings: list[SyntheticBuilding],
    *,
    width: int,
    height: int,
    gsd_m: float,
    origin: tuple[float, float] = (0.0, 0.0),
    noise_m: float = 0.0,
    seed: int = 0,
    slope: tuple[float, float] = (0.03, -0.02),
) -> tuple[np.ndarray, np.ndarray, Affine]:
    """DSM and DTM (float32, metres) of ``buildings`` on a sloped terrain; their transform.

    ``origin`` is the upper-left corner (x, y). A building's ground is the terrain at its
    centroid (as in ``pipeline.sample``); its walls are vertical.
    """
    transform = Affine(gsd_m, 0, origin[0], 0, -gsd_m, origin[1])
    cols = origin[0] + (np.arange(width) + 0.5) * gsd_m
    rows = origin[1] - (np.arange(height) + 0.5) * gsd_m
    xx, yy = np.meshgrid(cols, rows)
    dtm = terrain(xx, yy, slope)
    dsm = dtm.copy()
    for b in buildings:
        x0, y0, x1, y1 = b.footprint.bounds
        c0 = max(0, int(np.floor((x0 - origin[0]) / gsd_m)))
        c1 = min(width, int(np.ceil((x1 - origin[0]) / gsd_m)) + 1)
        r0 = max(0, int(np.floor((origin[1] - y1) / gsd_m)))
        r1 = min(height, int(np.ceil((origin[1] - y0) / gsd_m)) + 1)
        if c0 >= c1 or r0 >= r1:
            continue
        sx, sy = xx[r0:r1, c0:c1], yy[r0:r1, c0:c1]
        inside = shapely.contains_xy(b.footprint, sx, sy)
        c = b.footprint.centroid
        g = terrain(np.array(c.x), np.array(c.y), slope)
        z = g + roof_height(b, sx, sy)
        dsm[r0:r1, c0:c1] = np.where(inside, np.maximum(z, dsm[r0:r1, c0:c1]), dsm[r0:r1, c0:c1])
    if noise_m > 0:
        rng = np.random.default_rng(seed)
        dsm = dsm + rng.normal(0, noise_m, dsm.shape)
        dtm = dtm + rng.normal(0, noise_m / 2, dtm.shape)
    return dsm.astype(np.float32), dtm.astype(np.float32), transform


def grid_of_boxes(
    n_side: int, *, cell_m: float, origin: tuple[float, float] = (0.0, 0.0), seed: int = 0
) -> list[shapely.Polygon]:
    """``n_side**2`` non-overlapping rectangles of random size, one per ``cell_m`` cell."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side))
    i, j = i.ravel(), j.ravel()
    w = rng.uniform(0.3, 0.8, (2, i.size)) * cell_m
    x0 = origin[0] + i * cell_m + rng.uniform(0.05, 0.15, i.size) * cell_m
    y1 = origin[1] - j * cell_m - rng.uniform(0.05, 0.15, i.size) * cell_m
    return list(shapely.box(x0, y1 - w[1], x0 + w[0], y1))
