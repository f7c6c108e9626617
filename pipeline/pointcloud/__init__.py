"""LAS/LAZ point-cloud surveys: streaming scan, spatial binning, DSM/DTM/ortho/class rasters.

Typical use (the ingest stage)::

    survey = scan_point_clouds(paths, crs_override=workflow_crs)
    validate_survey(survey, params)
    bins = bin_points(survey, grid, [t.padded for t in tiles], work_dir)
    for tile in tiles:
        rasters = rasterise_window(survey, grid, tile.padded, params=params, bins=bins)
"""

from __future__ import annotations

from pipeline.pointcloud.binning import SPILL_DTYPE, PointBins, bin_points, window_points
from pipeline.pointcloud.params import PointCloudParams
from pipeline.pointcloud.rasterise import (
    PointCloudRasters,
    ground_source,
    rasterise_records,
    rasterise_window,
    validate_survey,
)
from pipeline.pointcloud.reader import (
    PointChunk,
    PointCloudFileInfo,
    PointCloudSurvey,
    iter_chunks,
    scan_point_cloud,
    scan_point_clouds,
)

__all__ = [
    "SPILL_DTYPE",
    "PointBins",
    "PointChunk",
    "PointCloudFileInfo",
    "PointCloudParams",
    "PointCloudRasters",
    "PointCloudSurvey",
    "bin_points",
    "ground_source",
    "iter_chunks",
    "rasterise_records",
    "rasterise_window",
    "scan_point_cloud",
    "scan_point_clouds",
    "validate_survey",
    "window_points",
]
