"""Gap filling and interpolation on grids: harmonic (Laplace) fill and linear TIN.

Both are local in the sense the tiling needs: a hole is filled from its own rim, so a hole
that lies inside a padded window gets the same values in every tiling (up to float rounding).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay, QhullError

_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def laplace_fill(values: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Fill cells ``fill`` with the harmonic interpolation of the known cells around them.

    Solves the discrete Laplace equation (4-neighbour) on the ``fill`` cells with the other
    finite cells as fixed boundary values; the window edge is a no-flux boundary. Holes
    without any finite neighbour stay NaN.

    Parameters
    ----------
    values:
        2-D float grid (heights, metres); NaN where unknown.
    fill:
        Boolean grid, True where a value is wanted (usually a subset of the NaN cells).

    Returns
    -------
    numpy.ndarray
        float32 copy of ``values`` with the ``fill`` cells solved.
    """
    out = np.array(values, dtype=np.float32)
    known = np.isfinite(out) & ~fill
    labels, n = ndimage.label(fill)
    if n == 0:
        return out
    # Keep only holes touching a known cell: the others have no boundary value (singular).
    touching = np.unique(labels[ndimage.binary_dilation(known) & fill])
    solvable = np.isin(labels, touching[touching > 0])
    idx = np.full(out.shape, -1, dtype=np.int64)
    rows, cols = np.nonzero(solvable)
    m = rows.size
    if m == 0:
        return out
    idx[rows, cols] = np.arange(m)
    h, w = out.shape
    diag = np.zeros(m)
    rhs = np.zeros(m)
    ii, jj = [], []
    boundary = np.where(known, out, 0.0).astype(np.float64)
    for dr, dc in _NEIGHBOURS:
        r2, c2 = rows + dr, cols + dc
        inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        r2c, c2c = np.where(inside, r2, 0), np.where(inside, c2, 0)
        nb_unknown = inside & (idx[r2c, c2c] >= 0)
        nb_known = inside & known[r2c, c2c]
        diag += nb_unknown | nb_known
        rhs += np.where(nb_known, boundary[r2c, c2c], 0.0)
        ii.append(np.nonzero(nb_unknown)[0])
        jj.append(idx[r2c[nb_unknown], c2c[nb_unknown]])
    ii_all, jj_all = np.concatenate(ii), np.concatenate(jj)
    a = sparse.csr_matrix(
        (
            np.concatenate([diag, -np.ones(ii_all.size)]),
            (np.concatenate([np.arange(m), ii_all]), np.concatenate([np.arange(m), jj_all])),
        ),
        shape=(m, m),
    )
    out[rows, cols] = spsolve(a.tocsc(), rhs).astype(np.float32)
    return out


def small_gaps(valid: np.ndarray, max_gap_px: float) -> np.ndarray:
    """Cells of gaps (connected invalid areas) no wider than ``max_gap_px`` pixels.

    A gap's width is twice its largest distance to a valid cell, so a long one-pixel crack is
    small while a 10 m courtyard is not, whatever its length.
    """
    gaps = ~valid
    if max_gap_px <= 0 or not gaps.any() or not valid.any():
        return np.zeros_like(valid)
    dist = ndimage.distance_transform_edt(gaps)
    labels, n = ndimage.label(gaps)
    widest = ndimage.maximum(dist, labels, index=np.arange(1, n + 1))
    keep = np.zeros(n + 1, dtype=bool)
    keep[1:] = 2 * np.asarray(widest) - 1 <= max_gap_px
    return keep[labels]


def fill_small_gaps(values: np.ndarray, max_gap_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Laplace-fill NaN gaps no wider than ``max_gap_px``; returns (filled, filled_mask)."""
    mask = small_gaps(np.isfinite(values), max_gap_px)
    filled = laplace_fill(values, mask)
    return filled, mask & np.isfinite(filled)


def tie_break_offsets(gx: np.ndarray, gy: np.ndarray, scale: float = 1e-5) -> np.ndarray:
    """Tiny deterministic offsets (pixels, |d| < scale) from global grid positions.

    Quantised LAS coordinates put many points exactly on common circles, where the Delaunay
    diagonal is a coin toss decided by rounding, and rounding changes with the window origin.
    Offsets that depend only on a point's global position break those ties the same way in
    every window (they move points by micrometres: far below any LAS scale).
    """
    h = np.sin(gx * 12.9898 + gy * 78.233) * 43758.5453
    hx = h - np.floor(h)
    h2 = np.sin(gx * 39.3468 + gy * 11.135) * 24634.6345
    hy = h2 - np.floor(h2)
    return np.column_stack([(hx - 0.5) * scale, (hy - 0.5) * scale])


def tin_interpolate(
    px: np.ndarray,
    py: np.ndarray,
    pz: np.ndarray,
    shape: tuple[int, int],
    *,
    origin_px: tuple[int, int] | None = None,
) -> np.ndarray:
    """Linear TIN (Delaunay) of points, evaluated at cell centres; NaN outside the hull.

    Triangles are scan-converted directly (each triangle evaluates the cell centres in its
    bounding box with barycentric weights), which is much faster than point location for
    grid queries and exact for centres on shared edges (linear interpolation is continuous).

    Parameters
    ----------
    px, py:
        Point positions in (fractional) pixel units of the window: column, row. Small
        window-relative numbers keep Qhull precise (absolute map coordinates are not).
    pz:
        Heights, metres.
    shape:
        (height, width) of the window, pixels.
    origin_px:
        (col, row) of the window in the whole grid; when given, cocircular ties are broken by
        :func:`tie_break_offsets` of the global position so that every window triangulates
        alike.
    """
    out = np.full(shape, np.nan, dtype=np.float32)
    if px.size < 3:
        return out
    xy, z = _merge_coincident(px, py, pz)
    if xy.shape[0] < 3:
        return out
    tri = _delaunay(xy, origin_px)
    if tri is None:
        return out
    simplices = tri.simplices
    vx, vy, vz = xy[simplices, 0], xy[simplices, 1], np.asarray(z, dtype=np.float64)[simplices]
    _scan_triangles(out, vx, vy, vz)
    return out


#: Candidate cells per batch of the scan conversion: batches bound the candidate arrays (a
#: hull sliver may span the whole window).
_BATCH_CELLS = 4_000_000


def _merge_coincident(
    px: np.ndarray, py: np.ndarray, pz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unique (column, row) positions (float64, sorted) and the mean height (m) at each.

    Coincident points are common at LAS scales, and Qhull would keep an arbitrary one of them.
    """
    xy = np.column_stack([px, py]).astype(np.float64)
    xy, inverse = np.unique(xy, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    z = np.bincount(inverse, weights=pz) / np.bincount(inverse)
    return xy, z


def _delaunay(xy: np.ndarray, origin_px: tuple[int, int] | None) -> Delaunay | None:
    """Delaunay triangulation of ``xy`` (pixels), ties broken by the global position.

    None when Qhull finds no triangle (all points collinear or coincident).
    """
    if origin_px is not None:
        tri_xy = xy + tie_break_offsets(xy[:, 0] + origin_px[0], xy[:, 1] + origin_px[1])
    else:
        tri_xy = xy
    try:
        return Delaunay(tri_xy)
    except QhullError:
        return None


def _scan_triangles(out: np.ndarray, vx: np.ndarray, vy: np.ndarray, vz: np.ndarray) -> None:
    """Write into ``out`` each triangle's linear interpolation at the cell centres it covers.

    ``vx``, ``vy`` (pixels) and ``vz`` (m) are (triangles, 3) vertex arrays; the candidate
    cells are those with centres ``(c + 0.5, r + 0.5)`` in each triangle's bounding box.
    """
    shape = out.shape
    c0 = np.maximum(np.ceil(vx.min(1) - 0.5), 0).astype(np.int64)
    c1 = np.minimum(np.floor(vx.max(1) - 0.5), shape[1] - 1).astype(np.int64)
    r0 = np.maximum(np.ceil(vy.min(1) - 0.5), 0).astype(np.int64)
    r1 = np.minimum(np.floor(vy.max(1) - 0.5), shape[0] - 1).astype(np.int64)
    nc, nr = c1 - c0 + 1, r1 - r0 + 1
    live = (nc > 0) & (nr > 0)
    tids = np.nonzero(live)[0]
    sizes = nc[tids] * nr[tids]
    flat = out.ravel()
    cuts = np.searchsorted(
        np.cumsum(sizes), np.arange(_BATCH_CELLS, sizes.sum() + _BATCH_CELLS, _BATCH_CELLS)
    )
    start = 0
    for stop in np.unique(np.minimum(cuts + 1, tids.size)):
        t, n = tids[start:stop], sizes[start:stop]
        start = stop
        if t.size == 0:
            continue
        owner = np.repeat(t, n)
        k = np.arange(owner.size) - np.repeat(np.cumsum(n) - n, n)
        cc = c0[owner] + k % nc[owner]
        rr = r0[owner] + k // nc[owner]
        val, inside = _barycentric(cc + 0.5, rr + 0.5, vx, vy, vz, owner)
        flat[(rr * shape[1] + cc)[inside]] = val[inside]


def _barycentric(
    qx: np.ndarray,
    qy: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    vz: np.ndarray,
    owner: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Height at each cell centre ``(qx[i], qy[i])`` (pixels) on triangle ``owner[i]``, and
    whether the centre lies in it (edges included with 1e-9 slack; never in a flat triangle).

    ``vx``, ``vy``, ``vz``: (triangles, 3) vertex arrays; vertices are gathered per centre
    one column at a time (no (centres, 3) copies).
    """
    ax, ay = vx[owner, 0], vy[owner, 0]
    bx, by = vx[owner, 1] - ax, vy[owner, 1] - ay
    ex, ey = vx[owner, 2] - ax, vy[owner, 2] - ay
    det = bx * ey - by * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        u = ((qx - ax) * ey - (qy - ay) * ex) / det
        v = (bx * (qy - ay) - by * (qx - ax)) / det
    eps = 1e-9
    inside = (det != 0) & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
    za, zb, zc = vz[owner, 0], vz[owner, 1], vz[owner, 2]
    val = za + u * (zb - za) + v * (zc - za)
    return val, inside
