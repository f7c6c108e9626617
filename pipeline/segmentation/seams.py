"""One footprint per building across tile seams.

Each tile segments its padded window and reports every footprint of it, flagged ``owned``
when its centroid lies in the tile's core. Two tiles see a building crossing their seam
through different windows, so their outlines of it differ by a few pixels. Ownership by the
centroid (a continuous function of the outline) keeps those differences from mattering except
within centimetres of a border; ownership by ``point_on_surface``, which jumps between the arms
of an L- or U-shaped outline, dropped such buildings from every tile (sample seed 502).
:func:`resolve_seams` settles the rest: a building owned twice keeps one outline, a building
nobody owns keeps a candidate's, and a block longer than the margin, cut off in its owner's
window, keeps what the neighbours' outlines add (Alexandria's terraced rows).

All geometry in the working CRS (metres).
"""

from __future__ import annotations

from collections.abc import Sequence

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.segmentation.ids import building_ids

#: Two footprints from different tiles are one building seen twice when this share of the
#: smaller one lies inside the larger.
SAME_BUILDING_SHARE = 0.5

#: A dropped footprint's remainder beyond the kept ones counts where it is at least twice
#: this wide, metres (narrower: the sliver between two outlines of one building).
REMAINDER_OPENING_M = 1.0


def in_core(points: np.ndarray, core_bounds: tuple[float, float, float, float]) -> np.ndarray:
    """Whether (N, 2) x/y points (metres, working CRS) lie in the core.

    Half-open like the tiling: left inclusive, right exclusive, top inclusive, bottom exclusive
    (rows run south), so a point on a shared border belongs to exactly one core.
    """
    left, bottom, right, top = core_bounds
    x, y = points[:, 0], points[:, 1]
    return (x >= left) & (x < right) & (y > bottom) & (y <= top)


def resolve_seams(
    frames: Sequence[gpd.GeoDataFrame], *, min_area_m2: float = 15.0
) -> gpd.GeoDataFrame:
    """Concatenate tile frames (each with a bool ``owned`` column) into one footprint each.

    Footprints from different tiles that are the same building (``SAME_BUILDING_SHARE``) form
    groups. A group keeps its owned footprints, minus the larger-id one of every owned pair
    (the building was owned twice); a group without an owned footprint keeps the candidates of
    the one tile holding most of its area (no tile owned it). What a dropped footprint covers
    beyond the kept ones is added where it is a building part (at least ``min_area_m2`` and
    2 m wide, :func:`_extend`): a block longer than the tile margin is cut off in its owner's
    window, and the neighbours' outlines hold the rest. Deterministic: ids derive from the
    geometry. Returns the frames' columns without ``owned``: the kept rows in input order
    (grown ones with new ids), then any remainders that touch no kept footprint.
    """
    if not any(len(f) for f in frames):
        out = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
        return gpd.GeoDataFrame(out.drop(columns="owned", errors="ignore"))
    frames = [f for f in frames if len(f)]
    tile = np.concatenate([np.full(len(f), k) for k, f in enumerate(frames)])
    allf = gpd.GeoDataFrame(pd.concat(frames, ignore_index=True), crs=frames[0].crs)
    owned = allf["owned"].to_numpy(bool)
    geoms = allf.geometry.to_numpy()
    area = shapely.area(geoms)
    ids = allf["id"].astype(str).to_numpy()
    i, j = shapely.STRtree(geoms).query(geoms, predicate="intersects")
    pair = (i < j) & (tile[i] != tile[j])
    i, j = i[pair], j[pair]
    inter = shapely.area(shapely.intersection(geoms[i], geoms[j]))
    same = inter >= SAME_BUILDING_SHARE * np.minimum(area[i], area[j])
    i, j = i[same], j[same]
    n = len(allf)
    keep = owned.copy()
    both = owned[i] & owned[j]
    # owned twice: the larger id goes (either outline is whole; the id rule makes it stable)
    keep[np.where(ids[i[both]] > ids[j[both]], i[both], j[both])] = False
    _, group = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)))
    has_owner = np.bincount(group, weights=owned, minlength=group.max() + 1) > 0
    orphan = ~has_owner[group]
    if orphan.any():
        # per orphan group, the tile with most of its area keeps its candidates
        key = group[orphan] * len(frames) + tile[orphan]
        uniq, inv = np.unique(key, return_inverse=True)
        tile_area = np.bincount(inv, weights=area[orphan])
        g_of = uniq // len(frames)
        order = np.lexsort((uniq % len(frames), -tile_area, g_of))
        first = order[np.r_[True, g_of[order][1:] != g_of[order][:-1]]]
        keep[np.flatnonzero(orphan)[np.isin(inv, first)]] = True
    out = allf.loc[keep].drop(columns="owned").reset_index(drop=True)
    out = _extend(out, allf.loc[~keep].drop(columns="owned"), min_area_m2)
    return gpd.GeoDataFrame(out, geometry="geometry", crs=frames[0].crs)


def _extend(
    kept: gpd.GeoDataFrame, dropped: gpd.GeoDataFrame, min_area_m2: float
) -> gpd.GeoDataFrame:
    """``kept`` grown by what the dropped footprints cover beyond it, where that is a building.

    A dropped footprint's remainder outside every kept one, opened by ``REMAINDER_OPENING_M``
    (which removes the slivers two outlines of one building leave along each other), counts
    where a part has ``min_area_m2``. A part touching the kept footprint that the dropped one
    overlaps most joins it (the block comes out whole, as from one window); other parts become
    footprints of their own. Dropped footprints are taken in id order. Changed and new rows
    get their id from the geometry and ``area_m2`` recomputed.
    """
    if not len(dropped) or not len(kept):
        return kept
    # most dropped footprints lie inside kept ones: only the rest are looked at
    kg, dg = kept.geometry.to_numpy(), dropped.geometry.to_numpy()
    d, k = shapely.STRtree(kg).query(dg, predicate="intersects")
    inter = shapely.area(shapely.intersection(dg[d], kg[k]))
    covered = np.bincount(d, weights=inter, minlength=len(dg))
    todo = np.flatnonzero(shapely.area(dg) - covered >= min_area_m2)
    if not todo.size:
        return kept
    todo = todo[np.argsort(dropped["id"].astype(str).to_numpy()[todo], kind="stable")]
    geoms = list(kg)
    changed: set[int] = set()
    extra: list[pd.Series] = []
    r = REMAINDER_OPENING_M
    for j in todo:
        g = dg[j]
        hosts = k[d == j]
        near = [geoms[h] for h in hosts] + [e.geometry for e in extra if e.geometry.intersects(g)]
        rem = g.difference(shapely.union_all(near)) if near else g
        opened = rem.buffer(-r, join_style="mitre").buffer(r, join_style="mitre")
        parts = shapely.get_parts(shapely.intersection(opened, rem))
        parts = [p for p in parts if p.geom_type == "Polygon" and p.area >= min_area_m2]
        host = int(hosts[np.argmax(inter[d == j])]) if hosts.size else None
        for part in parts:
            grown = shapely.union_all([geoms[host], part]) if host is not None else None
            if grown is not None and grown.geom_type == "Polygon":
                geoms[host] = grown
                changed.add(host)
            else:
                row = dropped.iloc[j].copy()
                row["geometry"] = part
                extra.append(row)
    out = kept.copy()
    if changed:
        rows = sorted(changed)
        out.loc[out.index[rows], "geometry"] = [geoms[h] for h in rows]
    if extra:
        out = pd.concat([out, gpd.GeoDataFrame(extra, crs=kept.crs)], ignore_index=True)
        rows = sorted(changed) + list(range(len(kept), len(out)))
    else:
        rows = sorted(changed)
    if rows:
        g = out.geometry.to_numpy()[rows]
        out.loc[out.index[rows], "id"] = building_ids(list(g))
        out.loc[out.index[rows], "area_m2"] = shapely.area(g).round(2)
    return gpd.GeoDataFrame(out, geometry="geometry", crs=kept.crs)
