"""Building heights, ground levels, roof shapes and quality from DSM minus DTM.

Typical use (the ``heights`` stage, per tile)::

    table = measure_buildings(tile_footprints, dsm, dtm, window_transform, params=params,
                              ground_interpolated=mask, other_footprints=neighbours)
    ...
    check_unmeasurable(all_tables, params)   # once per run
"""

from __future__ import annotations

from pipeline.heights.core import COLUMNS, measure_buildings
from pipeline.heights.io import measure_from_rasters
from pipeline.heights.models import BuildingHeights, Flag, RoofPart, RoofPlane
from pipeline.heights.params import HeightsParams
from pipeline.heights.points import RoofPointAccumulator, roof_point_stats
from pipeline.heights.quality import (
    FLAG_CODES,
    UnmeasurableBuildingsError,
    check_unmeasurable,
    summarise,
)
from pipeline.heights.zonal import (
    ZonalStats,
    group_pixels,
    polygon_pixels,
    polygon_zonal_stats,
    rasterize_labels,
    zonal_stats,
    zone_stats,
)

__all__ = [
    "COLUMNS",
    "FLAG_CODES",
    "BuildingHeights",
    "Flag",
    "HeightsParams",
    "RoofPart",
    "RoofPointAccumulator",
    "RoofPlane",
    "UnmeasurableBuildingsError",
    "ZonalStats",
    "check_unmeasurable",
    "group_pixels",
    "measure_buildings",
    "measure_from_rasters",
    "polygon_pixels",
    "polygon_zonal_stats",
    "rasterize_labels",
    "roof_point_stats",
    "summarise",
    "zonal_stats",
    "zone_stats",
]
