"""Closed, outward-wound prism meshes (LoD1.2 / LoD1.3 blocks) in a tile's ENU frame.

A block is a footprint polygon (holes allowed) extruded from ``z_bottom`` to ``z_top`` (input
heights, metres). Every vertex is placed exactly: working CRS (x, y) -> lon/lat, height ->
ellipsoidal (geoid), -> ECEF -> tile ENU; walls follow the ellipsoid normal at each vertex.

Triangulation of caps: mapbox_earcut (the C++ earcut of Mapbox, used by MapLibre/Mapbox GL),
checked by area; shapely's constrained Delaunay triangulation (GEOS) is the fallback.
Faces are counter-clockwise seen from outside (glTF front faces). Caps and walls have their
own vertices (flat shading needs per-face normals), so the mesh is closed geometrically: every
edge is shared by exactly two triangles of opposite direction once coincident vertices are
merged (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import mapbox_earcut
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon

from pipeline.export.enu import TileFrame, lonlat_of
from pipeline.export.geoid import HeightModel

_AREA_RTOL = 1e-6


@dataclass(frozen=True)
class Block:
    """One prism: footprint (working CRS, oriented), bottom and top heights (input datum, m)."""

    polygon: Polygon
    z_bottom: float
    z_top: float
    feature: int


@dataclass
class TileMesh:
    """Triangles in a tile frame (ENU, metres, z up)."""

    positions: NDArray[np.float64]  # (n, 3) ENU
    normals: NDArray[np.float64]  # (n, 3) unit, ENU
    feature_ids: NDArray[np.int64]  # (n,)
    indices: NDArray[np.uint32]  # (m, 3)

    @property
    def empty(self) -> bool:
        return len(self.indices) == 0


def triangulate(polygon: Polygon) -> tuple[NDArray, list[NDArray], NDArray] | None:
    """Cap triangulation of a polygon (oriented here).

    Returns
    -------
    (coords, rings, triangles) or None
        ``coords`` (n, 2) working-CRS vertices without closing points; ``rings`` the vertex
        index arrays of exterior then holes; ``triangles`` (k, 3) counter-clockwise seen from
        above. None when neither earcut nor the Delaunay fallback covers the polygon's area.
    """
    # Exterior counter-clockwise, holes clockwise: the walls' winding depends on it.
    polygon = shapely.orient_polygons(polygon, exterior_cw=False)
    rings_xy = [np.asarray(polygon.exterior.coords)[:-1, :2]]
    rings_xy += [np.asarray(r.coords)[:-1, :2] for r in polygon.interiors]
    if any(len(r) < 3 for r in rings_xy):
        return None
    coords = np.concatenate(rings_xy)
    ends = np.cumsum([len(r) for r in rings_xy]).astype(np.uint32)
    starts = np.concatenate([[0], ends[:-1]])
    rings = [np.arange(s, e) for s, e in zip(starts, ends, strict=True)]
    # Earcut in coordinates relative to the first vertex: large map coordinates lose bits.
    local = coords - coords[0]
    tri = np.asarray(mapbox_earcut.triangulate_float64(local, ends), dtype=np.int64).reshape(-1, 3)
    tri = _ccw(local, tri)
    if not _covers(local, tri, polygon.area):
        tri = _delaunay(polygon, coords)
        if tri is None:
            return None
        tri = _ccw(local, tri)
        if not _covers(local, tri, polygon.area):
            return None
    return coords, rings, tri


def _signed_area2(xy: NDArray, tri: NDArray) -> NDArray:
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _ccw(xy: NDArray, tri: NDArray) -> NDArray:
    if len(tri) == 0:
        return tri
    flip = _signed_area2(xy, tri) < 0
    tri = tri.copy()
    tri[flip] = tri[flip][:, ::-1]
    # Zero-area triangles (collinear vertices) add nothing and only upset normals.
    return tri[np.abs(_signed_area2(xy, tri)) > 1e-12]


def _covers(xy: NDArray, tri: NDArray, area: float) -> bool:
    if len(tri) == 0:
        return False
    return bool(abs(_signed_area2(xy, tri).sum() / 2.0 - area) <= _AREA_RTOL * max(area, 1.0))


def _delaunay(polygon: Polygon, coords: NDArray) -> NDArray | None:
    """Triangles of shapely's constrained Delaunay triangulation as indices into ``coords``."""
    tris = shapely.get_parts(shapely.constrained_delaunay_triangles(polygon))
    if len(tris) == 0:
        return None
    lookup = {(float(x), float(y)): i for i, (x, y) in enumerate(coords)}
    out = []
    for t in tris:
        pts = np.asarray(t.exterior.coords)[:3, :2]
        idx = [lookup.get((float(x), float(y))) for x, y in pts]
        if any(i is None for i in idx):
            return None  # a Steiner point: cannot be expressed with the ring vertices
        out.append(idx)
    return np.asarray(out, dtype=np.int64)


def build_mesh(
    blocks: list[Block], crs: str, heights: HeightModel, frame: TileFrame
) -> tuple[TileMesh, list[int]]:
    """Mesh of all blocks of a tile; also the indices of blocks that could not be triangulated.

    Parameters
    ----------
    blocks:
        Prisms in the working CRS ``crs`` (metres) with input-datum heights (metres).
    heights:
        Input heights -> ellipsoidal heights.
    frame:
        Tile ENU frame of the output positions.
    """
    tris, failed = [], []
    for k, b in enumerate(blocks):
        t = triangulate(b.polygon)
        if t is None:
            failed.append(k)
        else:
            tris.append((b, *t))
    if not tris:
        z3 = np.zeros((0, 3))
        return TileMesh(z3, z3, np.zeros(0, np.int64), np.zeros((0, 3), np.uint32)), failed

    # All cap vertices of the tile at once: one PROJ call per step, no per-building transforms.
    counts = np.array([len(c) for _, c, _, _ in tris])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    xy = np.concatenate([c for _, c, _, _ in tris])
    zb = np.repeat([b.z_bottom for b, *_ in tris], counts)
    zt = np.repeat([b.z_top for b, *_ in tris], counts)
    fid = np.repeat([b.feature for b, *_ in tris], counts)
    lon, lat = lonlat_of(crs, xy[:, 0], xy[:, 1])
    bottom = frame.from_geodetic(lon, lat, heights.to_ellipsoidal(lon, lat, zb))
    top = frame.from_geodetic(lon, lat, heights.to_ellipsoidal(lon, lat, zt))
    up = frame.up_vectors(lon, lat)

    cap_tri = np.concatenate([t + s for (_, _, _, t), s in zip(tris, starts, strict=True)])
    # A working CRS with a west- or south-pointing axis mirrors the plane: detect it in ENU.
    mirrored = _signed_area2(top[:, :2], cap_tri).sum() < 0
    # next vertex along each ring, for the walls
    nxt = np.empty(len(xy), dtype=np.int64)
    for (_, _, rings, _), s in zip(tris, starts, strict=True):
        for r in rings:
            nxt[s + r] = s + np.roll(r, -1)
    i = np.arange(len(xy))
    n = len(xy)

    # Walls: quad (bottom_i, bottom_next, top_next, top_i); with exteriors CCW and holes CW
    # (seen from above) its normal (edge x up) points out of the solid.
    a, b, c, d = bottom[i], bottom[nxt], top[nxt], top[i]
    wall_n = np.cross(b - a, d - a) * (-1.0 if mirrored else 1.0)
    norm = np.linalg.norm(wall_n, axis=1)
    keep = norm > 1e-9  # zero-height blocks or repeated vertices give no wall
    a, b, c, d, wall_n = a[keep], b[keep], c[keep], d[keep], wall_n[keep] / norm[keep, None]
    w = len(a)
    wall_pos = np.stack([a, b, c, d], axis=1).reshape(-1, 3)
    wall_nrm = np.repeat(wall_n, 4, axis=0)
    wall_fid = np.repeat(fid[i][keep], 4)
    q = 2 * n + 4 * np.arange(w)
    wall_tri = np.concatenate(
        [np.stack([q, q + 1, q + 2], axis=1), np.stack([q, q + 2, q + 3], axis=1)]
    )

    positions = np.concatenate([top, bottom, wall_pos])
    normals = np.concatenate([up, -up, wall_nrm])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    feature_ids = np.concatenate([fid, fid, wall_fid])
    if mirrored:
        cap_tri, wall_tri = cap_tri[:, ::-1], wall_tri[:, ::-1]
    indices = np.concatenate([cap_tri, cap_tri[:, ::-1] + n, wall_tri]).astype(np.uint32)
    return TileMesh(positions, normals, feature_ids, indices), failed
