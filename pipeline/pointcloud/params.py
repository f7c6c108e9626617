"""Parameters of point-cloud rasterisation (pydantic v2, strict: unknown keys are errors)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: ASPRS classes never used for surfaces: 7 = low noise, 18 = high noise.
NOISE_CLASSES: tuple[int, ...] = (7, 18)


class PointCloudParams(BaseModel):
    """How LAS/LAZ points become DSM, DTM, ortho and class rasters.

    Lengths are metres in the working CRS; heights are metres in the cloud's vertical datum.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    resolution_m: float = Field(0.5, gt=0, description="Working-grid pixel size for lidar, m.")
    chunk_points: int = Field(
        1_000_000, ge=1_000, description="Points decoded per laspy chunk (bounds memory)."
    )

    # --- DSM -------------------------------------------------------------------------------
    dsm_returns: Literal["first", "all"] = Field(
        "all",
        description=(
            "'first' uses first/only returns; 'all' every return. 'all' matches national "
            "products (IGN's DSM triangulates all returns) and leaves canopy gaps filled."
        ),
    )
    dsm_percentile: float = Field(
        75.0, ge=0, le=100, description="Percentile of the cell's point heights (100 = highest)."
    )
    dsm_sample_radius_m: float | None = Field(
        0.25,
        gt=0,
        description=(
            "Only points within this distance of the cell centre enter the DSM (None: the "
            "whole cell). Samples the surface at the centre like a TIN does, so roof edges do "
            "not leak into the neighbouring ground cell. At most half the resolution."
        ),
    )
    dsm_exclude_classes: list[int] = Field(
        default_factory=lambda: list(NOISE_CLASSES),
        description="Classes never used for the DSM (noise 7 and 18 by default).",
    )
    max_fill_gap_m: float = Field(
        2.0,
        ge=0,
        description="DSM/DTM gaps narrower than this are filled; wider DSM gaps stay nodata.",
    )

    # --- DTM -------------------------------------------------------------------------------
    ground_classes: list[int] = Field(
        default_factory=lambda: [2], description="Ground classes ([2], or [2, 9] with water)."
    )
    use_ground_filter: Literal["auto", "always", "never"] = Field(
        "auto",
        description="'auto': filter only clouds without any ground-class point.",
    )
    ground_filter_max_window_m: float = Field(
        24.0, gt=0, description="Largest opening window of the morphological filter (>= building)."
    )
    ground_filter_slope: float = Field(
        0.3, ge=0, description="Terrain slope allowance of the filter, m per m."
    )
    ground_filter_initial_dh_m: float = Field(0.3, ge=0, description="Initial height threshold.")
    ground_filter_max_dh_m: float = Field(2.5, gt=0, description="Largest height threshold.")
    ground_tolerance_m: float = Field(
        0.3, gt=0, description="Points within this height above the filtered surface are ground."
    )
    max_dtm_interpolation_m: float | None = Field(
        None,
        gt=0,
        description="Leave DTM nodata farther than this from any ground cell (None: fill all).",
    )

    # --- ortho -----------------------------------------------------------------------------
    ortho_returns: Literal["first", "all"] = Field(
        "first", description="Returns averaged into the orthophoto colour."
    )

    @model_validator(mode="after")
    def _radius_within_cell(self) -> PointCloudParams:
        if self.dsm_sample_radius_m is not None and self.dsm_sample_radius_m > (
            self.resolution_m / 2 + 1e-9
        ):
            raise ValueError(
                f"dsm_sample_radius_m ({self.dsm_sample_radius_m} m) must be at most half of "
                f"resolution_m ({self.resolution_m} m) or null"
            )
        if self.ground_filter_max_dh_m < self.ground_filter_initial_dh_m:
            raise ValueError("ground_filter_max_dh_m must be >= ground_filter_initial_dh_m")
        return self

    def required_overlap_m(self) -> float:
        """Tile overlap (metres) beyond which the core no longer depends on the tiling.

        Morphological openings reach half their window, gap fills half the gap width;
        DTM holes (buildings) wider than twice this may still differ near far margins.
        """
        return max(self.ground_filter_max_window_m, self.max_fill_gap_m) + 2 * self.resolution_m
