"""Parameters of the twin export (pydantic v2, ``extra="forbid"``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class ExportParams(BaseModel):
    """How buildings are tiled, meshed, placed and written.

    Lengths in metres of the working CRS; heights in metres.
    """

    model_config = ConfigDict(extra="forbid")

    tile_size_m: float = Field(
        250.0, gt=0, description="Side of the square client tiles in the working CRS, metres."
    )
    tile_origin: tuple[float, float] = Field(
        (0.0, 0.0),
        description="Working-CRS point (x, y) on a tile corner; the default aligns tiles to "
        "multiples of tile_size_m so that tile ids are stable across runs and surveys.",
    )
    geoid_grid: Path | None = Field(
        None,
        description="PROJ geoid grid (.gtx or GeoTIFF) giving N with h = H + N; needed when "
        "the heights are orthometric (e.g. /usr/share/proj/egm96_15.gtx from proj-data).",
    )
    geoid_model: str | None = Field(
        None, description="Name of the geoid model for the index (default: the grid's stem)."
    )
    heights_ref: Literal["auto", "orthometric", "ellipsoidal"] = Field(
        "auto",
        description="Reference of the input heights. auto: ellipsoidal only when the vertical "
        "datum says so (ellipsoidal, EPSG:4979, WGS84 ellipsoid), else orthometric.",
    )
    accept_orthometric: bool = Field(
        False,
        description="Place orthometric heights in ECEF unconverted when no geoid grid is given "
        "(models then sit N metres off; recorded in the index as 'orthometric-unconverted').",
    )
    coordinate_decimals: int = Field(
        7, ge=5, le=9, description="Decimals of GeoJSON degrees; 7 is about 1 cm."
    )
    attribute_decimals: int = Field(
        3, ge=0, le=6, description="Decimals of floating-point attributes in the GeoJSON."
    )
    min_area_m2: float = Field(
        0.01, ge=0, description="Footprints (or parts) smaller than this are skipped, flagged."
    )
    lod13: bool = Field(True, description="Use roof_parts for LoD1.3 blocks where present.")
    root_geometric_error_m: float | None = Field(
        None,
        ge=0,
        description="Geometric error of the tileset root (metres); default: tile_size_m / 2, "
        "so CesiumJS loads the building tiles within a few kilometres.",
    )
    twin_version: str = Field("1", description="Version string written into the index.")
    per_tile_geojson: bool = Field(True, description="Also write one GeoJSON file per tile.")
