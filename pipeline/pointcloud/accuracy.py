"""Accuracy of point-cloud rasters on the real datasets of issue 3 (evaluation, not ingest).

* Montpellier (IGN LiDAR HD tile 77055_627760): DSM and DTM on the cells of IGN's own 0.5 m
  rasters, absolute differences over cells valid in both.
* Delft (AHN3 + BGT footprints): nDSM inside footprints and interpolated ground under them
  against the 10th-percentile ground of the points in a 3 m ring around each footprint.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from affine import Affine
from rasterio.windows import Window

from pipeline.grid import WorkingGrid
from pipeline.pointcloud.params import PointCloudParams
from pipeline.pointcloud.rasterise import PointCloudRasters, rasterise_window
from pipeline.pointcloud.reader import (
    PointChunk,
    PointCloudSurvey,
    iter_chunks,
    scan_point_clouds,
)

MONTPELLIER_TILE = "77055_627760"
#: Plain highest-point DSM, the baseline of issue 3.
HIGHEST_POINT = {"dsm_returns": "first", "dsm_percentile": 100.0, "dsm_sample_radius_m": None}


def abs_diff_stats(ours: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Median, p90, p95 of |ours - ref| (metres) over cells finite in both, and that count."""
    valid = np.isfinite(ours) & np.isfinite(ref)
    d = np.abs(ours[valid].astype(np.float64) - ref[valid])
    if d.size == 0:
        return {"cells": 0, "median_m": np.nan, "p90_m": np.nan, "p95_m": np.nan}
    return {
        "cells": int(valid.sum()),
        "median_m": round(float(np.median(d)), 4),
        "p90_m": round(float(np.percentile(d, 90)), 4),
        "p95_m": round(float(np.percentile(d, 95)), 4),
    }


def _read_reference(path: Path) -> tuple[np.ndarray, Affine, str]:
    with rasterio.open(path) as ds:
        a = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        return a, ds.transform, ds.crs.to_wkt()


def _rasterise_aligned(
    survey: PointCloudSurvey, transform: Affine, shape: tuple[int, int], crs: str, params: Any
) -> PointCloudRasters:
    """Rasterise the survey on a grid that contains the reference cells, then crop them."""
    res = transform.a
    grid = WorkingGrid.from_bounds(
        crs, survey.bounds, res, origin_m=(transform.c % res, transform.f % res)
    )
    whole = rasterise_window(survey, grid, Window(0, 0, grid.width, grid.height), params=params)
    col0 = round((transform.c - grid.transform.c) / res)
    row0 = round((grid.transform.f - transform.f) / res)

    def crop(a: np.ndarray | None) -> Any:
        if a is None:
            return None
        out = np.full(a.shape[:-2] + shape, np.nan if a.dtype.kind == "f" else 0, dtype=a.dtype)
        r0, c0 = max(row0, 0), max(col0, 0)
        r1, c1 = min(row0 + shape[0], a.shape[-2]), min(col0 + shape[1], a.shape[-1])
        out[..., r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = a[..., r0:r1, c0:c1]
        return out

    return PointCloudRasters(
        **{
            k: crop(getattr(whole, k)) if k != "ground_source" else whole.ground_source
            for k in PointCloudRasters.__dataclass_fields__
        }
    )


def montpellier_accuracy(
    folder: Path, params: PointCloudParams | None = None, *, baselines: bool = True
) -> dict[str, Any]:
    """DSM/DTM differences against IGN's reference rasters of tile 77055_627760.

    With ``baselines``, also the plain highest-point DSM and the DTM of the ground filter run
    as if the cloud were unclassified.
    """
    params = params or PointCloudParams()
    survey = scan_point_clouds(sorted(folder.glob("*.laz")), crs_override=None)
    dsm_ref, transform, crs = _read_reference(
        folder / "reference" / f"dsm_{MONTPELLIER_TILE}_50cm.tif"
    )
    dtm_ref, _, _ = _read_reference(folder / "reference" / f"dtm_{MONTPELLIER_TILE}_50cm.tif")
    ours = _rasterise_aligned(survey, transform, dsm_ref.shape, crs, params)
    dsm = abs_diff_stats(ours.dsm, dsm_ref)
    dtm = abs_diff_stats(ours.dtm, dtm_ref)
    dsm["pass"] = bool(dsm["median_m"] <= 0.10 and dsm["p90_m"] <= 1.5)
    dtm["pass"] = bool(dtm["median_m"] <= 0.05 and dtm["p95_m"] <= 0.3)
    dtm["interpolated_fraction"] = round(float(ours.dtm_interpolated.mean()), 3)
    out: dict[str, Any] = {"dsm": dsm, "dtm": dtm}
    if baselines:
        base = _rasterise_aligned(
            survey, transform, dsm_ref.shape, crs, params.model_copy(update=HIGHEST_POINT)
        )
        first = _rasterise_aligned(
            survey,
            transform,
            dsm_ref.shape,
            crs,
            params.model_copy(update={"dsm_returns": "first"}),
        )
        filt = _rasterise_aligned(
            survey,
            transform,
            dsm_ref.shape,
            crs,
            params.model_copy(update={"use_ground_filter": "always"}),
        )
        out["dsm_highest_point_baseline"] = abs_diff_stats(base.dsm, dsm_ref)
        out["dsm_first_returns_only"] = abs_diff_stats(first.dsm, dsm_ref)
        out["dtm_ground_filter_ignoring_classes"] = abs_diff_stats(filt.dtm, dtm_ref)
    return out


#: Footprints of at most this area (m², EPSG:7415) are sheds and kiosks, left out of the check.
_MIN_FOOTPRINT_M2 = 20.0
#: Width of the ring of ground points around each footprint, metres.
_RING_M = 3.0


def delft_accuracy(folder: Path, params: PointCloudParams | None = None) -> dict[str, Any]:
    """nDSM in BGT footprints and ground under them vs a 3 m ring of ground points (AHN3).

    ``folder`` holds the AHN3 ``*.laz`` tiles (read as EPSG:7415, metres) and the BGT
    footprints ``bgt_pand.sqlite``; footprints over 20 m² are scored. Returns the ``ndsm`` and
    ``ground`` summaries (heights in metres), each with its ``pass`` verdict.
    """
    params = params or PointCloudParams()
    survey = scan_point_clouds(sorted(folder.glob("*.laz")), crs_override="EPSG:7415")
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, params.resolution_m)
    r = rasterise_window(survey, grid, Window(0, 0, grid.width, grid.height), params=params)
    geoms = _large_footprints(folder / "bgt_pand.sqlite")
    cells = _FootprintCells.burn(geoms, grid)
    ndsm_med = cells.median(r.dsm - r.dtm)
    ground_med = cells.median(r.dtm)
    interp_frac = cells.median(r.dtm_interpolated.astype(np.float64))
    ring_p10 = _ring_ground_p10(survey, geoms, params.ground_classes)
    return {
        "ndsm": _ndsm_summary(ndsm_med),
        "ground": _ground_summary(ground_med, ring_p10, interp_frac),
    }


def _large_footprints(path: Path) -> np.ndarray:
    """The valid BGT footprint polygons (EPSG:7415) of more than 20 m², in file order."""
    import geopandas as gpd
    import shapely

    footprints = gpd.read_file(path)
    geoms = shapely.make_valid(footprints.geometry.values)
    return geoms[shapely.area(geoms) > _MIN_FOOTPRINT_M2]


@dataclass(frozen=True, slots=True)
class _FootprintCells:
    """The grid cells inside each footprint, grouped by footprint (cell centre inside)."""

    n: int  # footprints
    inside: np.ndarray  # bool per flat cell: inside some footprint
    order: np.ndarray  # stable sort of the inside cells by footprint id
    fid: np.ndarray  # footprint id (1-based) of the sorted inside cells

    @classmethod
    def burn(cls, geoms: np.ndarray, grid: WorkingGrid) -> _FootprintCells:
        """Burn footprint ``i`` as id ``i + 1`` on ``grid`` (overlaps: the later wins)."""
        from rasterio.features import rasterize

        ids = rasterize(
            [(g, i + 1) for i, g in enumerate(geoms)],
            out_shape=(grid.height, grid.width),
            transform=grid.transform,
            fill=0,
            dtype="int32",
        )
        flat_ids = ids.ravel()
        inside = flat_ids > 0
        order = np.argsort(flat_ids[inside], kind="stable")
        return cls(len(geoms), inside, order, flat_ids[inside][order])

    def median(self, a: np.ndarray) -> np.ndarray:
        """Median of the finite cells of raster ``a`` in each footprint (NaN where none)."""
        n = self.n
        v = a.ravel()[self.inside][self.order].astype(np.float64)
        out = np.full(n, np.nan)
        bounds = np.searchsorted(self.fid, np.arange(1, n + 2))
        for i in range(n):  # 150 footprints: a loop over footprints, not pixels
            seg = v[bounds[i] : bounds[i + 1]]
            seg = seg[np.isfinite(seg)]
            if seg.size:
                out[i] = np.median(seg)
        return out


def _ring_ground_p10(
    survey: PointCloudSurvey, geoms: np.ndarray, ground_classes: Sequence[int]
) -> np.ndarray:
    """10th-percentile height (m) of the ground points in a 3 m ring around each footprint.

    The ring excludes every footprint (a neighbour's roof is no ground); NaN where a ring
    holds no ground point.
    """
    import shapely

    n = len(geoms)
    union = shapely.union_all(geoms)
    rings = shapely.difference(shapely.buffer(geoms, _RING_M), union)
    x, y, z = _ground_points(survey, ground_classes)
    tree = shapely.STRtree(rings)
    pidx, ridx = tree.query(shapely.points(x, y), predicate="within")
    ring_p10 = np.full(n, np.nan)
    order2 = np.argsort(ridx, kind="stable")
    ridx, pidx = ridx[order2], pidx[order2]
    bounds2 = np.searchsorted(ridx, np.arange(n + 1))
    for i in range(n):
        seg = z[pidx[bounds2[i] : bounds2[i + 1]]]
        if seg.size:
            ring_p10[i] = np.percentile(seg, 10)
    return ring_p10


def _ground_points(
    survey: PointCloudSurvey, ground_classes: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z (EPSG:7415, metres) of every point of a ground class in ``survey``."""
    gx, gy, gz = [], [], []
    for chunk in iter_chunks_survey(survey):
        g = np.isin(chunk.classification, ground_classes)
        gx.append(chunk.x[g]), gy.append(chunk.y[g]), gz.append(chunk.z[g])
    return np.concatenate(gx), np.concatenate(gy), np.concatenate(gz)


def _ndsm_summary(ndsm_med: np.ndarray) -> dict[str, Any]:
    """Share of footprints whose median nDSM tops 2 m (pass: 95 %)."""
    ok_ndsm = ndsm_med > 2.0
    return {
        "footprints_over_20m2": len(ndsm_med),
        "fraction_ndsm_over_2m": round(float(ok_ndsm.mean()), 4),
        "median_ndsm_m": round(float(np.nanmedian(ndsm_med)), 2),
        "pass": bool(ok_ndsm.mean() >= 0.95),
    }


def _ground_summary(
    ground_med: np.ndarray, ring_p10: np.ndarray, interp_frac: np.ndarray
) -> dict[str, Any]:
    """Share of footprints whose median ground is within 0.3 m of its ring's (pass: 90 %)."""
    ground_err = np.abs(ground_med - ring_p10)
    ok_ground = ground_err <= 0.3
    return {
        "footprints_with_ring_points": int(np.isfinite(ring_p10).sum()),
        "fraction_within_0.3m": round(float(ok_ground.mean()), 4),
        "median_abs_err_m": round(float(np.nanmedian(ground_err)), 3),
        "p90_abs_err_m": round(float(np.nanpercentile(ground_err, 90)), 3),
        "median_interpolated_fraction": round(float(np.nanmedian(interp_frac)), 3),
        "pass": bool(ok_ground.mean() >= 0.90),
    }


def iter_chunks_survey(survey: PointCloudSurvey) -> Iterator[PointChunk]:
    """Every chunk of every file of ``survey``."""
    for info in survey.files:
        yield from iter_chunks(info.path, chunk_points=survey.chunk_points)
