"""One footprint per building across tile seams.

Each tile segments its padded window and reports the footprints whose centroid lies in its
core (``owned``) plus, as candidates, those whose centroid lies within a narrow band outside it.
Two tiles see a building crossing their seam through different windows, so their outlines of it
differ by a few pixels. Ownership by the centroid (a continuous function of the outline) keeps
those differences from mattering except within centimetres of a border; ownership by
``point_on_surface``, which jumps between the arms of an L- or U-shaped outline, dropped such
buildings from every tile (sample seed 502). :func:`resolve_seams` settles the remaining
border cases: a building owned twice keeps one outline, a building nobody owns keeps a
candidate's.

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

#: Candidates: footprints whose centroid lies this far outside a tile's core, metres. Two
#: tiles' outlines of one building differ by a few pixels, which moves the centroid by less.
CANDIDATE_BAND_M = 2.0

#: Two footprints from different tiles are one building seen twice when this share of the
#: smaller one lies inside the larger.
SAME_BUILDING_SHARE = 0.5


def in_core(
    points: np.ndarray, core_bounds: tuple[float, float, float, float], band_m: float = 0.0
) -> np.ndarray:
    """Whether (N, 2) x/y points lie in the core grown by ``band_m`` metres.

    Half-open like the tiling: left inclusive, right exclusive, top inclusive, bottom exclusive
    (rows run south), so a point on a shared border belongs to exactly one core.
    """
    left, bottom, right, top = core_bounds
    x, y = points[:, 0], points[:, 1]
    return (x >= left - band_m) & (x < right + band_m) & (y > bottom - band_m) & (y <= top + band_m)


def resolve_seams(frames: Sequence[gpd.GeoDataFrame]) -> gpd.GeoDataFrame:
    """Concatenate tile frames (each with a bool ``owned`` column) into one footprint each.

    Footprints from different tiles that are the same building (``SAME_BUILDING_SHARE``) form
    groups. A group keeps its owned footprints, minus the larger-id one of every owned pair
    (the building was owned twice); a group without an owned footprint keeps the candidates of
    the one tile holding most of its area (no tile owned it). Deterministic: ids derive from
    the geometry. Returns the frames' columns without ``owned``, in input order.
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
    return gpd.GeoDataFrame(out, geometry="geometry", crs=frames[0].crs)
