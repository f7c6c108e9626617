"""Parameters of the heights library (pydantic v2, ``extra="forbid"``, units in the names)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class HeightsParams(BaseModel):
    """How building heights, ground levels and roof shapes are measured from DSM and DTM.

    Lengths are metres in the working CRS; elevations are in the rasters' vertical datum.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- ground ---
    ground_ring_inner_m: float = Field(1.0, ge=0.0, description="Ring starts this far outside.")
    ground_ring_outer_m: float = Field(3.0, gt=0.0, description="Ring ends this far outside.")
    ground_percentile: float = Field(
        50.0, ge=0.0, le=100.0, description="Percentile of the ring's DTM used as ground_z."
    )
    min_ground_pixels: int = Field(
        3, ge=1, description="Fewer valid ring pixels -> ground from the DTM under the footprint."
    )
    # --- roof ---
    roof_erosion_m: float | None = Field(
        0.15,
        ge=0.0,
        description="Width of the DSM's edge blur, metres: roof percentiles drop the footprint "
        "cells this close to the outline, in whole pixels rounded down (1 px at 0.1 m, none at "
        ">= 0.2 m); None = one pixel at any resolution (biased on coarse grids).",
    )
    height_percentile: float = Field(
        70.0, ge=0.0, le=100.0, description="Roof percentile for the LoD1.2 `height`."
    )
    min_roof_pixels: int = Field(3, ge=1, description="Fewer valid roof pixels -> unmeasurable.")
    min_valid_fraction: float = Field(
        0.3, ge=0.0, le=1.0, description="Below this DSM coverage -> unmeasurable."
    )
    truncated_below_fraction: float = Field(
        0.95, ge=0.0, le=1.0, description="Below this DSM coverage -> flag truncated_by_nodata."
    )
    min_height_m: float = Field(
        0.0, description="A height below this is reported as null with flag negative_height."
    )
    low_height_m: float = Field(2.0, description="A height below this gets flag low_height.")
    max_ground_offset_m: float = Field(
        1.0, gt=0.0, description="|p10 of DSM-DTM| in the ring above this -> flag ground_offset."
    )
    # --- roof from points (point-cloud surveys) ---
    roof_source: Literal["auto", "dsm", "points"] = Field(
        "auto",
        description="Roof percentiles from the DSM cells or from the cloud's roof points "
        "(auto: points when the survey is a point cloud with points of roof_point_classes).",
    )
    roof_point_classes: tuple[int, ...] = Field(
        (6,), description="ASPRS classes of roof points (6 = building; empty = all)."
    )
    roof_point_vertex_radius_m: float = Field(
        0.0,
        ge=0.0,
        description="Also count roof points within this distance of a footprint vertex "
        "(3dfier's building_radius_vertex_elevation, 3 m there); 0 = inside only.",
    )
    min_roof_points: int = Field(
        10, ge=1, description="Fewer roof points -> DSM roof statistics (flag roof_from_dsm)."
    )
    # --- roof planes ---
    plane_backend: Literal["auto", "open3d", "numpy"] = Field(
        "auto",
        description="RANSAC implementation; auto = numpy (reproducible). open3d's sampling "
        "is not reproducible across runs or thread counts.",
    )
    plane_distance_m: float = Field(0.15, gt=0.0, description="RANSAC inlier distance.")
    max_planes: int = Field(6, ge=1, le=20)
    max_plane_points: int = Field(4000, ge=50, description="Roof points sampled per building.")
    min_plane_area_m2: float = Field(6.0, gt=0.0, description="Smaller planes are ignored.")
    min_plane_fraction: float = Field(0.05, ge=0.0, le=1.0, description="Of roof points.")
    ransac_iterations: int = Field(300, ge=10)
    flat_slope_deg: float = Field(4.0, ge=0.0, lt=90.0, description="Flatter planes are flat.")
    level_step_m: float = Field(
        1.5, gt=0.0, description="Flat parts this much apart in height are separate levels."
    )
    min_level_area_m2: float = Field(12.0, gt=0.0, description="Smallest roof part (level).")
    tall_level_step_m: float | None = Field(
        4.5,
        gt=0.0,
        description="A smaller flat part (down to min_plane_area_m2) is a level too when it "
        "lies this far (m) from every level of min_level_area_m2: no rooftop unit or stair "
        "house (about one storey) stands that tall. None: off.",
    )
    gable_outline_fraction: float = Field(
        0.04,
        ge=0.0,
        le=1.0,
        description="Outline pixels above mid-roof above this fraction -> gable, else hip.",
    )
    shed_plane_fraction: float = Field(0.8, gt=0.0, le=1.0)
    vegetation_inlier_fraction: float = Field(
        0.5, ge=0.0, le=1.0, description="Plane inliers below this fraction -> possible_vegetation."
    )
    # --- quality ---
    dsm_noise_m: float = Field(0.05, ge=0.0, description="1-sigma DSM noise for uncertainty.")
    dtm_noise_m: float = Field(0.05, ge=0.0, description="1-sigma measured-DTM noise.")
    dtm_interpolated_noise_m: float = Field(
        0.25, ge=0.0, description="1-sigma error of interpolated DTM cells."
    )
    max_unmeasurable_fraction: float = Field(
        0.2, ge=0.0, le=1.0, description="More unmeasurable buildings than this fails the stage."
    )
    seed: int = Field(0, ge=0, description="Seed of the RANSAC sampling (results reproducible).")

    @model_validator(mode="after")
    def _ring_order(self) -> HeightsParams:
        if self.ground_ring_outer_m <= self.ground_ring_inner_m:
            raise ValueError("ground_ring_outer_m must be larger than ground_ring_inner_m")
        return self

    def roof_erosion_px(self, gsd_m: float) -> int:
        """Pixels the roof percentiles erode the footprint by (see ``roof_erosion_m``).

        Whole pixels that fit in the blur width: eroding a pixel wider than the blur removes
        real roof (the eaves) and biases pitched-roof percentiles upwards (measured on the
        sample at 2 m: median height error 0.32 m with 1 px, 0.14 m with none).
        """
        if self.roof_erosion_m is None:
            return 1
        return int(np.floor(self.roof_erosion_m / gsd_m + 1e-9))

    def required_overlap_m(self, gsd_m: float) -> float:
        """Margin (metres) a tile's padded window needs beyond the buildings it measures.

        ``2 * ring outer + 2 px``: the ground ring reaches ``ground_ring_outer_m`` (widened to
        ``inner + 2 px`` on coarse grids) beyond the footprint, and which building a ring cell
        belongs to depends on footprints up to that distance beyond it. Add the largest
        building extent from its representative point (the stage assigns a building to the
        tile containing its representative point).
        """
        outer = max(self.ground_ring_outer_m, self.ground_ring_inner_m + 2 * gsd_m)
        return 2 * outer + 2 * gsd_m
