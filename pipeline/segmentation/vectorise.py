"""Polygonise instance labels, simplify, and regularise outlines (working CRS, metres).

Regularisation (per polygon), for each of two axes: the dominant orientation (the
length-weighted circular mean of the simplified edges' directions modulo 90 degrees) and the
orientation of the pixel outline's minimum rotated rectangle. Edges within
``right_angle_tolerance_deg`` of the axis or its perpendicular are snapped to it (each edge
keeps its length-weighted mean offset along the normal); other edges shorter than twice the
tolerance are dropped (cut corners); consecutive parallel edges merge; vertices become the
intersections of consecutive edge lines. A result counts only if it is valid and its Hausdorff
distance to the pixel outline is at most ``regularise_tolerance_m`` -- no edge moves farther
than that; of the two, the one whose boundary lies closer to the pixel outline's (mean
distance of points every 0.1 m along it) is kept.
"""

from __future__ import annotations

import math

import numpy as np
import rasterio.features
import shapely
from affine import Affine
from scipy import ndimage
from shapely.geometry import Polygon

MISFIT_SAMPLE_M = 0.1  # spacing of the outline samples that pick between two regularisations


def polygonise(labels: np.ndarray, transform: Affine) -> tuple[list[Polygon], np.ndarray]:
    """One polygon per instance label (the largest part if it falls apart), and its labels.

    Each instance is traced inside its bounding box only (buildings cover a fraction of a
    window, so this skips most background pixels).
    """
    geoms: list[Polygon] = []
    keys: list[int] = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        sub = (labels[sl] == k).astype(np.uint8)
        t = transform * Affine.translation(sl[1].start, sl[0].start)
        best = None
        for geom, _ in rasterio.features.shapes(sub, mask=sub > 0, connectivity=4, transform=t):
            # numpy rings take shapely's C path (shape() walks the coordinates in Python)
            rings = [np.asarray(r, dtype=float) for r in geom["coordinates"]]
            poly = Polygon(rings[0], rings[1:])
            if best is None or poly.area > best.area:
                best = poly
        if best is not None:
            geoms.append(best)
            keys.append(k)
    return geoms, np.array(keys, dtype=np.int64)


def dominant_orientation(ring: np.ndarray) -> float:
    """Dominant edge direction of a closed ring (N, 2), radians in [0, pi/2)."""
    d = np.diff(ring, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    ang = np.arctan2(d[:, 1], d[:, 0])
    # 4*angle folds directions modulo 90 degrees onto one circle
    c, s = (length * np.cos(4 * ang)).sum(), (length * np.sin(4 * ang)).sum()
    return float(np.mod(math.atan2(s, c) / 4.0, math.pi / 2))


def _regularise_ring(
    ring: np.ndarray, theta: float, tol_rad: float, short_edge_m: float = 1.0
) -> np.ndarray | None:
    """Snap edges of a closed ring (N+1, 2) to the axes ``theta`` / ``theta + 90``."""
    pts = ring[:-1]
    n = len(pts)
    if n < 4:
        return None
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, s], [-s, c]])  # world -> frame of the dominant axes
    p = pts @ rot.T
    q = np.roll(p, -1, axis=0)
    d = q - p
    length = np.hypot(d[:, 0], d[:, 1])
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), math.pi)
    # class 0: along x (horizontal), 1: along y, -1: free
    dev_x = np.minimum(ang, math.pi - ang)
    dev_y = np.abs(ang - math.pi / 2)
    cls = np.where(dev_x <= tol_rad, 0, np.where(dev_y <= tol_rad, 1, -1))
    # lines: unit direction u and a point m (midpoint, or axis offset for snapped edges)
    mid = (p + q) / 2
    u = np.where(length[:, None] > 0, d / np.maximum(length, 1e-12)[:, None], 0.0)
    u[cls == 0] = (1.0, 0.0)
    u[cls == 1] = (0.0, 1.0)
    # short free edges (corners cut by the simplification, pixel noise) are dropped: their
    # neighbours' lines meet instead; runs of the same snapped class merge (weighted offset)
    keep_idx = [i for i in range(n) if cls[i] >= 0 or length[i] >= short_edge_m]
    if len(keep_idx) < 3:
        return None
    groups: list[list[int]] = []
    for i in keep_idx:
        if groups and cls[i] >= 0 and cls[groups[-1][-1]] == cls[i]:
            groups[-1].append(i)
        else:
            groups.append([i])
    if len(groups) > 1 and cls[groups[0][0]] >= 0 and cls[groups[0][0]] == cls[groups[-1][-1]]:
        groups[0] = groups.pop() + groups[0]
    lines = []
    for g in groups:
        gi = np.array(g)
        w = np.maximum(length[gi], 1e-9)
        m = (mid[gi] * w[:, None]).sum(0) / w.sum()
        lines.append((m, u[gi[0]] if cls[gi[0]] >= 0 else u[gi].mean(0)))
    if len(lines) < 3:
        return None
    out = []
    for k in range(len(lines)):
        (m1, u1), (m2, u2) = lines[k - 1], lines[k]
        det = u1[0] * (-u2[1]) - u1[1] * (-u2[0])
        if abs(det) < 1e-6:  # parallel neighbours (a free edge folded): keep the join point
            out.append((m1 + m2) / 2)
            continue
        t = ((m2[0] - m1[0]) * (-u2[1]) - (m2[1] - m1[1]) * (-u2[0])) / det
        out.append(m1 + t * u1)
    res = np.array(out) @ rot  # back to world
    return np.vstack([res, res[:1]])


def rectangle_orientation(poly: Polygon) -> float:
    """Orientation of the minimum rotated rectangle of ``poly``, radians in [0, pi/2)."""
    r = np.asarray(shapely.oriented_envelope(poly).exterior.coords)
    if len(r) < 3:
        return 0.0
    d = r[1] - r[0]
    return float(np.mod(math.atan2(d[1], d[0]), math.pi / 2))


def regularise(
    poly: Polygon,
    *,
    tolerance_m: float,
    right_angle_tolerance_deg: float,
    reference: Polygon | None = None,
) -> Polygon:
    """Right-angled outline of ``poly`` if it stays within ``tolerance_m`` of ``reference``.

    ``reference`` (default ``poly``) is the unsimplified outline; otherwise ``poly`` is
    returned unchanged. Two axes are tried, the dominant orientation of ``poly``'s edges and
    the orientation of ``reference``'s minimum rotated rectangle, and the outline closer to
    ``reference`` (smaller ``outline_misfit``) is kept: the simplification of a pixel
    outline can end an edge on a notch pixel at a corner, which tilts its edges and so their
    dominant orientation (by 0.4 degrees on a 13 m x 11 m rectangle with two 0.2 m notches).
    """
    ref = reference or poly
    ext = np.asarray(poly.exterior.coords)
    tol = math.radians(right_angle_tolerance_deg)
    short = 2.0 * tolerance_m
    thetas = [dominant_orientation(ext)]
    theta_rect = rectangle_orientation(ref)
    if abs(theta_rect - thetas[0]) > 1e-9:
        thetas.append(theta_rect)
    cands: list[Polygon] = []
    for theta in thetas:
        new_ext = _regularise_ring(ext, theta, tol, short)
        if new_ext is None:
            continue
        holes = []
        for ring in poly.interiors:
            r = _regularise_ring(np.asarray(ring.coords), theta, tol, short)
            holes.append(r if r is not None else np.asarray(ring.coords))
        cand = Polygon(new_ext, holes)
        if (
            cand.is_valid
            and not cand.is_empty
            and shapely.hausdorff_distance(cand, ref) <= tolerance_m
        ):
            cands.append(cand)
    if len(cands) < 2:
        return cands[0] if cands else poly
    return cands[int(np.argmin(outline_misfit(cands, ref)))]


def outline_misfit(polys: list[Polygon], reference: Polygon) -> np.ndarray:
    """Mean distance (m) from ``reference``'s boundary to each of ``polys``' boundaries.

    ``reference``'s boundary is sampled every ``MISFIT_SAMPLE_M``. The mean ranks candidates
    almost always as their symmetric-difference area with ``reference`` would (63 of 65
    notched sample footprints, the other two within 0.003 m2), at a fraction of an overlay's
    cost (pixel outlines have hundreds of vertices, regularised ones a dozen).
    """
    xy = shapely.get_coordinates(shapely.segmentize(reference.boundary, MISFIT_SAMPLE_M))
    rings = [[np.asarray(r.coords) for r in (p.exterior, *p.interiors)] for p in polys]
    a = np.concatenate([r[:-1] for rs in rings for r in rs])
    ab = np.concatenate([np.diff(r, axis=0) for rs in rings for r in rs])
    counts = [sum(len(r) - 1 for r in rs) for rs in rings]
    # squared distance of every sample (rows) to every segment (columns)
    dx, dy = xy[:, :1] - a[:, 0], xy[:, 1:] - a[:, 1]
    t = np.clip((dx * ab[:, 0] + dy * ab[:, 1]) / np.maximum((ab * ab).sum(1), 1e-18), 0.0, 1.0)
    d2 = (dx - t * ab[:, 0]) ** 2 + (dy - t * ab[:, 1]) ** 2
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return np.sqrt(np.minimum.reduceat(d2, first, axis=1)).mean(axis=0)


def outlines(
    labels: np.ndarray,
    transform: Affine,
    *,
    simplify_m: float,
    regularise_outline: bool,
    tolerance_m: float,
    right_angle_tolerance_deg: float,
) -> tuple[list[Polygon], np.ndarray]:
    """Simplified (and regularised) polygons of the instance ``labels``, and their labels."""
    polys, keys = polygonise(labels, transform)
    if not polys:
        return [], keys
    arr = shapely.simplify(np.array(polys, dtype=object), simplify_m, preserve_topology=True)
    out = []
    for p, raw in zip(arr, polys, strict=True):
        if regularise_outline and isinstance(p, Polygon) and not p.is_empty:
            p = regularise(
                p,
                tolerance_m=tolerance_m,
                right_angle_tolerance_deg=right_angle_tolerance_deg,
                reference=raw,
            )
        out.append(p)
    return out, keys
