"""Pydantic models of the heights attributes (for ``schemas/``; one per building)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

RoofType = Literal["flat", "shed", "gable", "hip", "multi-level", "complex"]


class Flag(BaseModel):
    model_config = ConfigDict(extra="forbid")
    code: str = Field(description="Machine-readable code, see pipeline.heights.FLAG_CODES.")
    reason: str = Field(description="Human-readable reason, with the numbers that raised it.")


class RoofPlane(BaseModel):
    model_config = ConfigDict(extra="forbid")
    slope_deg: float = Field(ge=0, le=90, description="Inclination from horizontal, degrees.")
    azimuth_deg: float | None = Field(
        None, ge=0, le=360, description="Downslope direction, degrees clockwise from grid north; "
        "null for flat planes.",
    )  # fmt: skip
    area_m2: float = Field(ge=0, description="Horizontal area of the plane's cells, m2.")
    roof_z: float = Field(description="Median elevation of the plane, metres (datum of DSM).")


class RoofPart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    level: int = Field(ge=0, description="0 = lowest level.")
    roof_z: float = Field(description="Roof elevation of the part (height percentile), metres.")
    height: float = Field(description="roof_z - ground_z, metres.")
    area_m2: float = Field(ge=0)
    wkt: str = Field(description="Footprint of the part, WKT polygon in the working CRS.")


class BuildingHeights(BaseModel):
    """Height, ground and roof attributes of one building (metres; elevations absolute)."""

    model_config = ConfigDict(extra="forbid")
    id: str
    ground_z: float | None = Field(
        description="Terrain: DTM percentile in the ring 1-3 m out, or under the footprint."
    )
    ground_z_min: float | None = Field(description="Lowest DTM cell of the ground ring.")
    ground_z_max: float | None = Field(description="Highest DTM cell of the ground ring.")
    roof_z_p50: float | None
    roof_z_p70: float | None
    roof_z_p90: float | None
    roof_z_max: float | None
    roof_z_min: float | None
    height: float | None = Field(description="LoD1.2 height: roof percentile - ground_z.")
    eave_height: float | None = Field(description="Lowest eave (flat: deck) above ground_z.")
    ridge_height: float | None = Field(description="Highest ridge (flat: parapet) above ground.")
    roof_type: RoofType | None
    roof_planes: list[RoofPlane] | None
    roof_parts: list[RoofPart] | None = Field(description="Multi-level roofs only (LoD1.3).")
    valid_fraction: float = Field(ge=0, le=1, description="Footprint cells with DSM data.")
    ground_interpolated_fraction: float | None = Field(
        None, ge=0, le=1, description="Ground cells interpolated in the DTM; null if unknown."
    )
    height_spread: float | None = Field(description="roof_z_p90 - roof_z_p50, metres.")
    height_uncertainty_m: float | None = Field(description="1-sigma estimate of height's error.")
    roof_pixel_count: int = Field(ge=0)
    ground_pixel_count: int = Field(ge=0)
    flags: list[Flag]
