"""Small synthetic LAS/LAZ scenes for tests and benchmarks (ground plane, box buildings)."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
from pyproj import CRS as ProjCRS


def ground_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True terrain of the synthetic scene: a gentle tilted plane, metres."""
    return 10.0 + 0.02 * (x - 1000.0) + 0.01 * (y - 2000.0)


def synthetic_points(
    *,
    size_m: float = 60.0,
    density_per_m2: float = 16.0,
    origin: tuple[float, float] = (1000.0, 2000.0),
    buildings: tuple[tuple[float, float, float, float, float], ...] = (
        (12.0, 12.0, 20.0, 22.0, 6.0),
        (35.0, 30.0, 47.0, 38.0, 9.0),
    ),
    rgb: bool = True,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Points of a tilted ground with box buildings ``(x0, y0, x1, y1, height_m)`` (local m).

    Ground points are class 2, roof points class 6; colour encodes the class (16 bit).
    """
    rng = np.random.default_rng(seed)
    n = int(size_m * size_m * density_per_m2)
    x = origin[0] + rng.uniform(0, size_m, n)
    y = origin[1] + rng.uniform(0, size_m, n)
    z = ground_z(x, y) + rng.normal(0, 0.02, n)
    cls = np.full(n, 2, np.uint8)
    for bx0, by0, bx1, by1, h in buildings:
        on = (x >= origin[0] + bx0) & (x < origin[0] + bx1) & (y >= origin[1] + by0)
        on &= y < origin[1] + by1
        z[on] = ground_z(np.full(on.sum(), origin[0] + bx0), np.full(on.sum(), origin[1] + by0)) + h
        cls[on] = 6
    red = np.where(cls == 6, 200 * 256, 60 * 256).astype(np.uint16)
    green = np.where(cls == 6, 40 * 256, 160 * 256).astype(np.uint16)
    blue = np.full(n, 30 * 256, np.uint16)
    ones = np.ones(n, np.uint8)
    out = {"x": x, "y": y, "z": z, "classification": cls}
    out.update(return_number=ones, number_of_returns=ones)
    if rgb:
        out.update(red=red, green=green, blue=blue)
    return out


def write_las(
    path: str | Path,
    points: dict[str, np.ndarray],
    *,
    crs: str | None = None,
    point_format: int | None = None,
    scale_m: float = 0.01,
) -> Path:
    """Write ``points`` (x, y, z, optional classification, rgb, return info) to LAS/LAZ.

    LAZ when ``path`` ends in ``.laz`` (lazrs). ``crs`` (e.g. ``"EPSG:2154"``) is stored as a
    WKT VLR; None writes no CRS.
    """
    path = Path(path)
    has_rgb = "red" in points
    fmt = point_format if point_format is not None else (7 if has_rgb else 6)
    header = laspy.LasHeader(point_format=fmt, version="1.4")
    header.scales = np.array([scale_m] * 3)
    header.offsets = np.array(
        [np.floor(np.nanmin(points["x"])), np.floor(np.nanmin(points["y"])), 0.0]
    )
    if crs is not None:
        header.add_crs(ProjCRS.from_user_input(crs))
    las = laspy.LasData(header)
    for key, values in points.items():
        setattr(las, key, values)
    las.write(path)
    return path
