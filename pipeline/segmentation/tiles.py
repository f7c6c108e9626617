"""Reference tile loop (what the segment stage does): padded tiles -> one footprint layer.

Used by the bench and the evaluation scripts on in-memory rasters; the stage reads the same
padded windows from the working-grid COGs instead.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import geopandas as gpd
import numpy as np
from affine import Affine

from pipeline.grid import WorkingGrid, make_tiles
from pipeline.segmentation.card import ModelCard
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.seams import resolve_seams
from pipeline.segmentation.segment import footprints_from_mask, segment_window

#: Padded margin: model context around each core. Buildings longer than it are stitched
#: across the seams (:mod:`pipeline.segmentation.seams`); 16 m gives the footprints of one
#: survey-wide window to IoU >= 0.99 on the samples and exactly on Alexandria and Delft.
RECOMMENDED_OVERLAP_M = 16.0


def segment_arrays(
    rasters: Mapping[str, np.ndarray],
    transform: Affine,
    crs: str,
    *,
    card: ModelCard,
    session: object,
    params: SegmentParams | None = None,
    tile_size_m: float = 200.0,
    overlap_m: float = RECOMMENDED_OVERLAP_M,
    profile: dict[str, float] | None = None,
) -> tuple[gpd.GeoDataFrame, np.ndarray]:
    """Footprints (working CRS) and the building probability of whole-survey arrays."""
    params = params or SegmentParams()
    ndsm = rasters["ndsm"]
    grid = WorkingGrid(crs=crs, transform=transform, width=ndsm.shape[1], height=ndsm.shape[0])
    prob = np.full(ndsm.shape, np.nan, np.float32)
    frames, cores, windows = [], [], []
    for tile in make_tiles(grid, tile_size_m=tile_size_m, overlap_m=overlap_m):
        pw = tile.padded
        rs = slice(int(pw.row_off), int(pw.row_off + pw.height))
        cs = slice(int(pw.col_off), int(pw.col_off + pw.width))
        win = {k: (v[:, rs, cs] if v.ndim == 3 else v[rs, cs]) for k, v in rasters.items()}
        wt = transform * Affine.translation(pw.col_off, pw.row_off)
        p, labels = segment_window(
            win, wt, card=card, session=session, params=params, profile=profile
        )
        t0 = time.perf_counter()
        frames.append(
            footprints_from_mask(
                labels,
                p,
                win["ndsm"],
                wt,
                params=params,
                core_bounds=tile.core_bounds(grid),
                flag_owned=True,  # every footprint: resolve_seams stitches them
                source=card.source,
                crs=crs,
            )
        )
        cores.append(tile.core_bounds(grid))
        windows.append(tile.padded_bounds(grid))
        if profile is not None:
            profile["vectorise"] = profile.get("vectorise", 0.0) + time.perf_counter() - t0
        c = tile.core_in_padded
        r0, c0 = int(c.row_off), int(c.col_off)
        prob[
            int(tile.core.row_off) : int(tile.core.row_off + tile.core.height),
            int(tile.core.col_off) : int(tile.core.col_off + tile.core.width),
        ] = p[r0 : r0 + int(c.height), c0 : c0 + int(c.width)]
    gdf = resolve_seams(
        frames,
        cores,
        windows,
        min_area_m2=params.min_area_m2,
        wall_gap_m=params.regularise_tolerance_m,
    )
    gdf = gpd.GeoDataFrame(gdf, crs=crs)
    return gdf, prob
