"""Plane-fit residual per cell: how far the first returns around a cell are from one plane.

A roof facet is a plane: the first returns of a cell's 3 x 3 neighbourhood fit ``z = a x + b y
+ c`` to within the lidar's ranging noise (a few cm). A tree crown is not: its first returns
scatter by tens of cm around any plane, also where every pulse returns once (dense crowns, so
the split-pulse share of :mod:`pipeline.pointcloud.returns` reads ~0 there).

Computation (vectorised; float64 throughout):

1. Per cell, from the counted points (the point selection of
   :func:`~pipeline.pointcloud.returns.multi_return_counts` with ``returns="first"``), by
   ``np.bincount``: the moment sums n, x, y, z, xx, xy, yy, xz, yz, zz, with x and y in metres
   from the cell's own top-left corner (y grows south) and z the point heights.
2. Per window of ``window_cells`` x ``window_cells`` cells: the sums moved into the frame of
   the centre cell (a neighbour ``dc`` cells east has ``x + dc * res``, so its ``xx`` becomes
   ``xx + 2 dc res x + dc^2 res^2 n``, ...) and added up, as separable row and column sums of
   shifted copies in a fixed order (exact; no running sums).
3. Centred covariances give the least-squares plane and its residual variance
   ``var_z - c^T Cxy^-1 c`` (``c`` = covariances of x and y with z, ``Cxy`` = the x/y
   covariance matrix).

Every coordinate is relative to a cell (never to the window being rasterised) and sums run in
record order, so a cell's value does not depend on the tiling: a tile core is exact (bit for
bit) when its padded window reaches ``window_cells // 2`` cells beyond it, far less than
:meth:`~pipeline.pointcloud.params.PointCloudParams.required_overlap_m`. Heights are not
centred (no reference would be the same in every window): ``var_z = zz / n - mean_z^2``
loses ~``1e-16 * z^2`` m2 to rounding, less than the float32 heights of the spill records
already lose (their step is 8e-6 m at 100 m, 2.4e-4 m at 4000 m); measured against
``np.linalg.lstsq`` on an exact plane at 4000 m: within 2e-6 m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.pointcloud.params import NOISE_CLASSES
from pipeline.pointcloud.returns import counted_points

#: Fewest points a window needs for a plane residual (3 parameters + 3 degrees of freedom).
MIN_POINTS = 6

#: Moment sums kept per cell, in this order.
MOMENTS = ("n", "x", "y", "z", "xx", "xy", "yy", "xz", "yz", "zz")


@dataclass(frozen=True, slots=True)
class CellMoments:
    """Moment sums of the counted points of each cell (float64 arrays of the window's shape).

    Attributes
    ----------
    sums:
        :data:`MOMENTS` -> per-cell sums of 1, x, y, z, x*x, ... over the cell's points; x, y
        in metres from the cell's top-left corner (y grows south), z in metres (the cloud's
        heights).
    resolution_m:
        Cell size, m.
    """

    sums: dict[str, np.ndarray]
    resolution_m: float

    @property
    def n(self) -> np.ndarray:
        """Points per cell."""
        return self.sums["n"]


@dataclass(frozen=True, slots=True)
class PlaneFit:
    """Least-squares planes over each cell's window (float32 arrays; NaN = undefined).

    Attributes
    ----------
    residual:
        RMS vertical residual of the plane ``z = a x + b y + c``, metres.
    slope:
        ``hypot(a, b)`` of that plane, m per m.
    lmin:
        Square root of the smallest eigenvalue of the points' 3-D covariance (RMS distance
        to the total-least-squares plane, metres), or None when not asked for.
    n:
        Points in the window (float64, exact counts).
    """

    residual: np.ndarray
    slope: np.ndarray
    lmin: np.ndarray | None
    n: np.ndarray


def cell_moments(
    records: np.ndarray,
    shape: tuple[int, int],
    resolution_m: float,
    *,
    exclude_classes: Sequence[int] = NOISE_CLASSES,
) -> CellMoments:
    """Per-cell moment sums of the first/only returns of spill ``records`` of one window.

    Points counted: inside the window, not withheld, class not in ``exclude_classes`` (noise
    7 and 18), ``return_number <= 1`` (0, malformed, counts as first):
    :func:`~pipeline.pointcloud.returns.counted_points` with ``returns="first"``.
    """
    idx, keep = counted_points(records, shape, returns="first", exclude_classes=exclude_classes)
    idx = idx[keep]
    size = shape[0] * shape[1]
    coords = {
        "x": np.asarray(records["fx"][keep], dtype=np.float64) * resolution_m,
        "y": np.asarray(records["fy"][keep], dtype=np.float64) * resolution_m,
        "z": np.asarray(records["z"][keep], dtype=np.float64),
    }
    sums = {"n": np.bincount(idx, minlength=size).astype(np.float64).reshape(shape)}
    for name in MOMENTS[1:]:
        # One product at a time: memory stays at the three coordinates plus one temporary.
        w = coords[name] if len(name) == 1 else coords[name[0]] * coords[name[1]]
        sums[name] = np.bincount(idx, weights=w, minlength=size).reshape(shape)
    return CellMoments(sums=sums, resolution_m=float(resolution_m))


def _weighted_sum(a: np.ndarray, h: int, power: int, axis: int) -> np.ndarray:
    """``out[i] = sum over d in -h..h of d**power * a[i + d]`` along ``axis`` (0 outside ``a``).

    Shifted copies are added in a fixed order (d = -h..h), so a value depends only on the
    ``2h + 1`` inputs around it, not on where the array starts.
    """
    pad = [(0, 0), (0, 0)]
    pad[axis] = (h, h)
    p = np.pad(a, pad)
    length = a.shape[axis]
    out = np.zeros_like(a)
    for d in range(-h, h + 1):
        w = d**power
        if w == 0:
            continue
        view = p[h + d : h + d + length] if axis == 0 else p[:, h + d : h + d + length]
        if w == 1:
            out += view
        else:
            out += w * view
    return out


def _window_sum(a: np.ndarray, h: int, row_power: int = 0, col_power: int = 0) -> np.ndarray:
    """Sum over the (2h+1)^2 cells around each cell of ``dr**row_power * dc**col_power * a``."""
    return _weighted_sum(_weighted_sum(a, h, col_power, axis=1), h, row_power, axis=0)


def window_plane_fit(
    moments: CellMoments,
    window_cells: int = 3,
    *,
    min_points: int = MIN_POINTS,
    eigen: bool = False,
) -> PlaneFit:
    """Least-squares plane of the points in each cell's ``window_cells`` x ``window_cells``
    neighbourhood (odd; cells outside the window's raster count as empty).

    NaN where the neighbourhood has fewer than ``min_points`` points or its x/y covariance is
    (nearly) singular (points on a line).
    """
    if window_cells < 1 or window_cells % 2 == 0:
        raise ValueError(f"window_cells must be odd and >= 1, not {window_cells}")
    h = window_cells // 2
    res = moments.resolution_m
    m = moments.sums

    def box(name: str, row_power: int = 0, col_power: int = 0) -> np.ndarray:
        return _window_sum(m[name], h, row_power, col_power)

    # Sums in the centre cell's frame: a neighbour (dr, dc) cells away has x + dc*res,
    # y + dr*res (dc east, dr south).
    n = box("n")
    wc_n, wr_n = box("n", 0, 1), box("n", 1, 0)
    s = {
        "x": box("x") + res * wc_n,
        "y": box("y") + res * wr_n,
        "z": box("z"),
    }
    wc_x, wr_y = box("x", 0, 1), box("y", 1, 0)
    q = {
        "xx": box("xx") + 2 * res * wc_x + res * res * box("n", 0, 2),
        "xy": box("xy") + res * (box("y", 0, 1) + box("x", 1, 0)) + res * res * box("n", 1, 1),
        "yy": box("yy") + 2 * res * wr_y + res * res * box("n", 2, 0),
        "xz": box("xz") + res * box("z", 0, 1),
        "yz": box("yz") + res * box("z", 1, 0),
        "zz": box("zz"),
    }
    ok = n >= min_points
    inv = np.where(ok, 1.0 / np.maximum(n, 1.0), 0.0)
    mx, my, mz = s["x"] * inv, s["y"] * inv, s["z"] * inv
    cxx = q["xx"] * inv - mx * mx
    cxy = q["xy"] * inv - mx * my
    cyy = q["yy"] * inv - my * my
    cxz = q["xz"] * inv - mx * mz
    cyz = q["yz"] * inv - my * mz
    czz = q["zz"] * inv - mz * mz
    det = cxx * cyy - cxy * cxy
    # A 1.5 m window's x variance is ~0.19 m2; 1e-6 of cxx*cyy flags collinear points.
    ok &= det > 1e-6 * np.maximum(cxx * cyy, 1e-12)
    safe = np.where(ok, det, 1.0)
    a = (cyy * cxz - cxy * cyz) / safe
    b = (cxx * cyz - cxy * cxz) / safe
    var = np.clip(czz - (a * cxz + b * cyz), 0.0, None)
    lmin = None
    if eigen:
        cov = np.stack([cxx, cxy, cxz, cxy, cyy, cyz, cxz, cyz, czz], axis=-1)
        cov = cov.reshape(*n.shape, 3, 3)[ok]
        lmin = np.full(n.shape, np.nan, dtype=np.float32)
        lmin[ok] = np.sqrt(np.clip(np.linalg.eigvalsh(cov)[:, 0], 0.0, None))
    return PlaneFit(
        residual=np.where(ok, np.sqrt(var), np.nan).astype(np.float32),
        slope=np.where(ok, np.hypot(a, b), np.nan).astype(np.float32),
        lmin=lmin,
        n=n,
    )


def plane_residual(
    records: np.ndarray,
    shape: tuple[int, int],
    resolution_m: float = 0.5,
    *,
    window_cells: int = 3,
    min_points: int = MIN_POINTS,
    exclude_classes: Sequence[int] = NOISE_CLASSES,
) -> np.ndarray:
    """RMS residual (metres) of the least-squares plane through each cell's neighbourhood.

    Parameters
    ----------
    records:
        Spill records (:data:`~pipeline.pointcloud.binning.SPILL_DTYPE`) of one window; ``col``
        and ``row`` are cells of that window (records outside it are ignored).
    shape:
        ``(height, width)`` of the window, cells.
    resolution_m:
        Cell size, metres.
    window_cells:
        Side of the neighbourhood, cells (odd; 3: 1.5 m at 0.5 m).
    min_points:
        Fewest counted points in the neighbourhood for a value (6).
    exclude_classes:
        Classes never counted (noise 7 and 18). Withheld points and later returns
        (``return_number > 1``) are never counted.

    Returns
    -------
    numpy.ndarray
        float32 of ``shape``: RMS of ``z - (a x + b y + c)`` over the first/only returns of the
        neighbourhood, metres; NaN with fewer than ``min_points`` points or collinear points.
        ~the ranging noise (a few cm) inside roof facets, tens of cm in tree crowns; higher
        across roof ridges, edges and steps (two planes in one window).
    """
    moments = cell_moments(records, shape, resolution_m, exclude_classes=exclude_classes)
    return window_plane_fit(moments, window_cells, min_points=min_points).residual
