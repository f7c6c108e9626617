"""Small synthetic LAS/LAZ scenes for tests and benchmarks (ground plane, box buildings,
flat-topped canopies whose pulses split and dense crowns whose rough tops return once)."""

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
    canopies: tuple[tuple[float, float, float, float, float], ...] = (),
    dense_crowns: tuple[tuple[float, float, float, float, float], ...] = (),
    crown_roughness_m: float = 0.3,
    rgb: bool = True,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Points of a tilted ground with box buildings ``(x0, y0, x1, y1, height_m)`` (local m).

    Ground points are class 2, roof points class 6; colour encodes the class (16 bit).
    ``canopies`` (same tuples) are tree crowns with a smooth, flat top: every pulse there
    returns twice, first from the top (class 5) and then from the ground (class 2), as
    lidar pulses do in leaf-off crowns. ``dense_crowns`` (same tuples) are crowns no pulse
    gets through: every pulse returns once (class 5, ``number_of_returns`` 1, no ground return
    below), from a rough top: ``height_m`` above the ground plus independent Gaussian noise of
    standard deviation ``crown_roughness_m`` (metres) per return (leaves and twigs). Without
    ``dense_crowns`` the scene (and the random stream) is the same as before the option.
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
    n_returns = np.ones(n, np.uint8)
    return_no = np.ones(n, np.uint8)
    extra = []
    for cx0, cy0, cx1, cy1, h in canopies:
        on = (x >= origin[0] + cx0) & (x < origin[0] + cx1) & (y >= origin[1] + cy0)
        on &= y < origin[1] + cy1
        extra.append((x[on], y[on], z[on].copy()))  # the second return, on the ground
        z[on] = ground_z(x[on], y[on]) + h + rng.normal(0, 0.02, int(on.sum()))
        cls[on] = 5
        n_returns[on] = 2
    for dx0, dy0, dx1, dy1, h in dense_crowns:
        on = (x >= origin[0] + dx0) & (x < origin[0] + dx1) & (y >= origin[1] + dy0)
        on &= y < origin[1] + dy1
        z[on] = ground_z(x[on], y[on]) + h + rng.normal(0, crown_roughness_m, int(on.sum()))
        cls[on] = 5
        n_returns[on] = 1
    if extra:
        gx, gy, gz = (np.concatenate(a) for a in zip(*extra, strict=True))
        x, y, z = np.concatenate([x, gx]), np.concatenate([y, gy]), np.concatenate([z, gz])
        cls = np.concatenate([cls, np.full(len(gx), 2, np.uint8)])
        n_returns = np.concatenate([n_returns, np.full(len(gx), 2, np.uint8)])
        return_no = np.concatenate([return_no, np.full(len(gx), 2, np.uint8)])
        n = len(x)
    red = np.where(cls == 6, 200 * 256, 60 * 256).astype(np.uint16)
    green = np.where(cls == 6, 40 * 256, 160 * 256).astype(np.uint16)
    blue = np.full(n, 30 * 256, np.uint16)
    out = {"x": x, "y": y, "z": z, "classification": cls}
    out.update(return_number=return_no, number_of_returns=n_returns)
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
