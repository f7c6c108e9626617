"""One footprint per building across tile seams: each core keeps its own tile's outlines.

Each tile segments its padded window and reports every footprint of it. Two tiles see a
building that crosses their seam through different windows, so their outlines of it differ by
a few pixels, and a block longer than the margin is cut off at the edge of a window.
:func:`resolve_seams` stitches the outlines along the cores: inside a tile's core only that
tile's outlines count (its window holds the core with the whole margin around it, so it sees
that part of every building with the most context), and the pieces of one building in
neighbouring cores are joined across the seam. No footprint is "owned" by the tile holding its
centroid or representative point, so a block of any length comes out once and whole, and L-
or U-shaped buildings whose ``point_on_surface`` jumps between arms (sample seed 502) are no
special case. Last, touching buildings are given one shared wall (:func:`share_walls`), so the
footprints form a polygon coverage.

All geometry in the working CRS (metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.segmentation.ids import building_ids

BBox = tuple[float, float, float, float]

#: Two footprints from different tiles are one building seen twice when their intersection is
#: at least this share of the smaller one's part inside the other tile's window (what both
#: tiles saw of it: a block cut off by one window is compared where both windows look).
SAME_BUILDING_SHARE = 0.5

#: Precision grid of the clipped and stitched outlines, metres: the pieces of a building that
#: two tiles outline meet exactly on the seam instead of 1e-14 m apart.
STITCH_GRID_M = 0.001


#: Pieces of two tiles closer than this, metres, meet on the seam (float round-off of the
#: shared core border).
SEAM_TOUCH_M = 0.01

#: Footprints per call of GEOS's coverage cleaner in :func:`share_walls` (whole groups of
#: touching footprints per call; its cost grows faster than linearly with the input).
CLEAN_BATCH = 1000


def in_core(points: np.ndarray, core_bounds: BBox) -> np.ndarray:
    """Whether (N, 2) x/y points (metres, working CRS) lie in the core.

    Half-open like the tiling: left inclusive, right exclusive, top inclusive, bottom exclusive
    (rows run south), so a point on a shared border belongs to exactly one core.
    """
    left, bottom, right, top = core_bounds
    x, y = points[:, 0], points[:, 1]
    return (x >= left) & (x < right) & (y > bottom) & (y <= top)


POLYGONAL = [shapely.GeometryType.POLYGON, shapely.GeometryType.MULTIPOLYGON]


def _polygonal(geoms: np.ndarray) -> np.ndarray:
    """The polygonal part of each geometry (clipping along a shared edge can add lines)."""
    out = geoms.copy()
    mixed = shapely.get_type_id(out) == shapely.GeometryType.GEOMETRYCOLLECTION
    for k in np.flatnonzero(mixed):
        parts = shapely.get_parts(out[k])
        polys = parts[np.isin(shapely.get_type_id(parts), POLYGONAL)]
        out[k] = shapely.union_all(polys, grid_size=STITCH_GRID_M) if len(polys) else None
    return out


def share_walls(geoms: np.ndarray, max_gap_m: float) -> np.ndarray:
    """``geoms`` (polygons, metres) as a polygon coverage: touching footprints share one wall.

    Touching buildings are outlined one by one (simplified and regularised, each edge moving
    up to the regularisation tolerance), so their shared wall lands on both sides of the
    line: strips both claim (up to 1.27 m2 on sample seed 502) and wedge-shaped gaps between
    them (up to 6.3 m2 on validation seed 502). For every two footprints that touch (within
    ``SEAM_TOUCH_M``), the smaller footprint's wall is moved onto the larger's:

    * the gap between them narrower than ``max_gap_m`` (what a morphological closing of the
      pair by ``max_gap_m / 2`` fills, within ``max_gap_m`` of both) goes to the smaller;
    * then GEOS's coverage cleaner gives every overlap to the larger (``max_area``) and
      makes the shared edges identical, vertex for vertex.

    Footprints that touch no other are returned as they are. A polygon that falls apart keeps
    its largest part.
    """
    n = len(geoms)
    if n < 2:
        return geoms
    i, j = shapely.STRtree(geoms).query(geoms, predicate="dwithin", distance=SEAM_TOUCH_M)
    pair = i < j
    i, j = i[pair], j[pair]
    if not len(i):
        return geoms
    out = geoms.copy()
    touching = np.unique(np.r_[i, j])
    if max_gap_m > 0:
        grid = STITCH_GRID_M
        union = _polygonal(shapely.union(geoms[i], geoms[j], grid_size=grid))
        r = max_gap_m / 2.0  # a closing by r fills what is narrower than 2 r
        closed = shapely.buffer(union, r, join_style="mitre")
        closed = shapely.buffer(closed, -r, join_style="mitre")
        reach = np.empty(n, dtype=object)  # only footprints in a pair need their reach
        reach[touching] = shapely.buffer(geoms[touching], max_gap_m, join_style="mitre")
        near = _polygonal(shapely.intersection(reach[i], reach[j]))
        gap = _polygonal(shapely.difference(closed, union, grid_size=grid))
        gap = _polygonal(shapely.intersection(gap, near, grid_size=grid))
        has = shapely.area(gap) > STITCH_GRID_M**2
        area = shapely.area(geoms)
        taker = np.where(area[i] < area[j], i, j)[has]
        order = np.argsort(taker, kind="stable")
        taker, gap = taker[order], gap[has][order]
        # most takers take one gap: united in one vectorised call; takers of several, a few
        first = np.r_[True, taker[1:] != taker[:-1]][: len(taker)]
        one = first & np.r_[first[1:], True][: len(taker)]
        out[taker[one]] = _largest(
            shapely.union(out[taker[one]], gap[one], grid_size=grid), out[taker[one]]
        )
        for k in np.unique(taker[~one]):
            pieces = np.concatenate([out[[k]], gap[taker == k]])
            out[[k]] = _largest(np.array([shapely.union_all(pieces, grid_size=grid)]), out[[k]])
    # clean groups of touching footprints (independent of each other) in batches of about
    # CLEAN_BATCH footprints: the cleaner's cost grows faster than linearly with its input
    _, group = connected_components(
        coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)), directed=False
    )
    touching = touching[np.argsort(group[touching], kind="stable")]
    starts = np.r_[True, group[touching][1:] != group[touching][:-1]]
    # a group belongs to the batch its first footprint falls in
    batch = np.maximum.accumulate(np.where(starts, np.arange(len(touching)) // CLEAN_BATCH, 0))
    for b in np.unique(batch):
        idx = touching[batch == b]
        cleaned = shapely.coverage_clean(
            out[idx], snapping_distance=STITCH_GRID_M, merge_strategy="max_area"
        )
        out[idx] = _largest(cleaned, out[idx])
    return out


def _largest(geoms: np.ndarray, default: np.ndarray) -> np.ndarray:
    """The largest polygon of each geometry (``default``'s where it has none)."""
    out = geoms.copy()
    for k in np.flatnonzero(shapely.get_type_id(out) != shapely.GeometryType.POLYGON):
        parts = shapely.get_parts(out[k])
        parts = parts[shapely.get_type_id(parts) == shapely.GeometryType.POLYGON]
        out[k] = parts[int(np.argmax(shapely.area(parts)))] if len(parts) else default[k]
    return out


def resolve_seams(
    frames: Sequence[gpd.GeoDataFrame],
    cores: Sequence[BBox],
    windows: Sequence[BBox],
    *,
    min_area_m2: float = 15.0,
    wall_gap_m: float = 0.5,
) -> gpd.GeoDataFrame:
    """One footprint per building from the tiles' frames (working CRS, metres).

    ``frames[k]`` holds every footprint of tile ``k``'s padded window ``windows[k]``
    (left, bottom, right, top); ``cores[k]`` is its core (the cores partition the survey).

    1. Each footprint's *piece* is its part inside its own tile's core.
    2. Footprints of different tiles are the same building when their intersection covers
       ``SAME_BUILDING_SHARE`` of the smaller one's part inside the other's window. Pieces of
       the same building join where they meet on the seam (connected components); pieces of
       one tile join only through another tile that sees them as one building across it.
    3. Where a footprint reaches into a neighbour's core and the neighbour has no footprint of
       that building at all (e.g. its part there was below ``min_area_m2`` in its window),
       the footprint's part there is added: a building is not cut at a seam.
    4. Each group's pieces are united on a ``STITCH_GRID_M`` grid; separate parts of at least
       ``min_area_m2`` are footprints of their own, smaller ones go.
    5. Touching buildings share one wall: the smaller footprint gives up its overlaps with
       the larger and takes the gaps narrower than ``wall_gap_m`` between them
       (:func:`share_walls`), so the footprints form a polygon coverage.

    A building that lies in one core and touches no other keeps its tile's outline unchanged.
    Ids derive from the geometry, so reruns and a changed neighbouring tile give the same ids;
    ``area_m2`` is recomputed, ``confidence`` is area-weighted over the pieces, the other
    columns come from the largest piece. Returns the frames' columns without ``owned``.
    """
    if not len(frames) == len(cores) == len(windows):
        raise ValueError("resolve_seams needs one core and one window per frame")
    used = [k for k, f in enumerate(frames) if len(f)]
    if not used:
        out = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
        return gpd.GeoDataFrame(out.drop(columns="owned", errors="ignore"))
    fp = _TileFootprints.collect(frames, used, cores, windows)
    piece, cut = _pieces(fp)  # 1.
    has_piece = shapely.area(piece) > 0
    si, sj = _seen_twice(fp)  # 2.
    group = _seam_groups(piece, has_piece, si, sj)
    src, parts = _with_spills(fp, piece, has_piece, si, sj)  # 3.
    has_conf = "confidence" in fp.frame
    conf = fp.frame["confidence"].to_numpy(float) if has_conf else np.zeros(len(fp.frame))
    rows, out_geoms, out_conf = _unite_groups(src, parts, group, cut, conf, min_area_m2)  # 4.
    out = fp.frame.iloc[rows].reset_index(drop=True)
    walls = share_walls(np.array(out_geoms), wall_gap_m)  # 5.
    out = gpd.GeoDataFrame(out, geometry=list(walls), crs=fp.frame.crs)
    if rows:
        g = out.geometry.to_numpy()
        out["id"] = building_ids(list(g))  # ties between tiles' outlines settled once, here
        out["area_m2"] = shapely.area(g).round(2)
        if has_conf:
            out["confidence"] = np.round(np.asarray(out_conf), 4)
    return out


@dataclass(frozen=True)
class _TileFootprints:
    """Every tile's footprints in one table, with the tile each came from (working CRS, m)."""

    frame: gpd.GeoDataFrame  # the frames' rows, without ``owned``
    geoms: np.ndarray  # the footprints
    tile: np.ndarray  # index of each footprint's tile
    core_box: np.ndarray  # each tile's core, a box
    win_box: np.ndarray  # each tile's padded window, a box

    @classmethod
    def collect(
        cls,
        frames: Sequence[gpd.GeoDataFrame],
        used: Sequence[int],
        cores: Sequence[BBox],
        windows: Sequence[BBox],
    ) -> _TileFootprints:
        """The footprints of the non-empty frames ``used`` (CRS: the first one's)."""
        allf = pd.concat([frames[k] for k in used], ignore_index=True)
        allf = gpd.GeoDataFrame(
            allf.drop(columns="owned", errors="ignore"), crs=frames[used[0]].crs
        )
        return cls(
            frame=allf,
            geoms=allf.geometry.to_numpy(),
            tile=np.concatenate([np.full(len(frames[k]), k) for k in used]),
            core_box=shapely.box(*np.asarray(cores, np.float64).T),
            win_box=shapely.box(*np.asarray(windows, np.float64).T),
        )


def _pieces(fp: _TileFootprints) -> tuple[np.ndarray, np.ndarray]:
    """Each footprint's part inside its own tile's core, and which footprints were cut to it
    (most lie inside their core and stay as they are)."""
    geoms, tile, core_box = fp.geoms, fp.tile, fp.core_box
    piece = geoms.copy()
    cut = ~shapely.within(geoms, core_box[tile])
    piece[cut] = _polygonal(
        shapely.intersection(geoms[cut], core_box[tile[cut]], grid_size=STITCH_GRID_M)
    )
    return piece, cut


def _seen_twice(fp: _TileFootprints) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(si, sj)`` of footprints of two tiles that are one building: compared where
    both windows look (``SAME_BUILDING_SHARE`` of the smaller one's part seen by both)."""
    geoms, tile, win_box = fp.geoms, fp.tile, fp.win_box
    i, j = shapely.STRtree(geoms).query(geoms, predicate="intersects")
    pair = (i < j) & (tile[i] != tile[j])
    i, j = i[pair], j[pair]
    inter = shapely.area(shapely.intersection(geoms[i], geoms[j]))
    seen_i = shapely.area(shapely.intersection(geoms[i], win_box[tile[j]]))
    seen_j = shapely.area(shapely.intersection(geoms[j], win_box[tile[i]]))
    same = (inter > 0) & (inter >= SAME_BUILDING_SHARE * np.minimum(seen_i, seen_j))
    return i[same], j[same]


def _seam_groups(
    piece: np.ndarray, has_piece: np.ndarray, si: np.ndarray, sj: np.ndarray
) -> np.ndarray:
    """Group label of each footprint: pieces of one building joined where they meet on a seam.

    A building that lies in one core keeps its own tile's outline, even when a neighbour,
    seeing it at its window's edge, merged it with a building crossing the seam.
    """
    link = has_piece[si] & has_piece[sj]
    link[link] = shapely.dwithin(piece[si[link]], piece[sj[link]], SEAM_TOUCH_M)
    n = len(piece)
    adj = coo_matrix((np.ones(int(link.sum())), (si[link], sj[link])), shape=(n, n))
    _, group = connected_components(adj, directed=False)
    return group


def _with_spills(
    fp: _TileFootprints,
    piece: np.ndarray,
    has_piece: np.ndarray,
    si: np.ndarray,
    sj: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The pieces plus, where a footprint reaches into a core whose tile has nothing of that
    building, its part there. Returns each part's footprint row and the parts."""
    geoms, tile, core_box = fp.geoms, fp.tile, fp.core_box
    m, c = shapely.STRtree(core_box).query(geoms, predicate="intersects")
    spill = has_piece[m] & (c != tile[m])
    m, c = m[spill], c[spill]
    n_tiles = len(core_box)
    seen_by = np.concatenate([si * n_tiles + tile[sj], sj * n_tiles + tile[si]])
    unseen = ~np.isin(m * n_tiles + c, seen_by)
    m, c = m[unseen], c[unseen]
    fill = _polygonal(shapely.intersection(geoms[m], core_box[c], grid_size=STITCH_GRID_M))
    ok = shapely.area(fill) > 0
    src = np.concatenate([np.flatnonzero(has_piece), m[ok]])
    parts = np.concatenate([piece[has_piece], fill[ok]])
    return src, parts


def _unite_groups(
    src: np.ndarray,
    parts: np.ndarray,
    group: np.ndarray,
    cut: np.ndarray,
    conf: np.ndarray,
    min_area_m2: float,
) -> tuple[list[int], list[object], list[float]]:
    """Each group's parts united on the ``STITCH_GRID_M`` grid, one footprint per polygon of
    at least ``min_area_m2``; most groups are one untouched outline, kept exactly.

    Returns, per footprint out: the row whose attributes it takes (the largest part's), its
    geometry and its confidence (area-weighted over the group's parts).
    """
    g_of = group[src]
    order = np.argsort(g_of, kind="stable")
    src, parts, g_of = src[order], parts[order], g_of[order]
    starts = np.flatnonzero(np.r_[True, g_of[1:] != g_of[:-1]])
    ends = np.r_[starts[1:], len(g_of)]
    part_area = shapely.area(parts)
    whole = (ends - starts == 1) & ~cut[src[starts]]
    rows = [int(r) for r in src[starts[whole]]]
    out_geoms = list(parts[starts[whole]])
    out_conf = list(conf[src[starts[whole]]])
    for s, e in zip(starts[~whole], ends[~whole], strict=True):
        w = part_area[s:e]
        lead = int(src[s + int(np.argmax(w))])
        polys = shapely.get_parts(shapely.union_all(parts[s:e], grid_size=STITCH_GRID_M))
        keep = (shapely.get_type_id(polys) == shapely.GeometryType.POLYGON) & (
            shapely.area(polys) >= min_area_m2
        )
        rows += [lead] * int(keep.sum())
        out_geoms += list(polys[keep])
        out_conf += [float(np.average(conf[src[s:e]], weights=w))] * int(keep.sum())
    return rows, out_geoms, out_conf
