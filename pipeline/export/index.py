"""``twin/index.json``: what an AR client (or the correction module) reads first.

Paths are relative to the ``twin/`` folder, with ``/`` separators.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

INDEX_FORMAT = "twin-index/1"


class FileRef(BaseModel):
    model_config = ConfigDict(extra="forbid")
    path: str = Field(description="Relative to the twin/ folder.")
    sha256: str = Field(pattern="^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class LocalOrigin(BaseModel):
    """Origin of a tile's east-north-up frame (WGS 84, EPSG:4979)."""

    model_config = ConfigDict(extra="forbid")
    longitude: float = Field(ge=-180, le=180, description="Degrees.")
    latitude: float = Field(ge=-90, le=90, description="Degrees.")
    height: float = Field(description="Metres above the WGS 84 ellipsoid.")
    frame: str = Field(
        "ENU; glTF y-up: (x, y, z) = (east, up, -north)", description="Axes of the GLB."
    )
    transform: list[float] = Field(
        min_length=16, max_length=16, description="Local ENU -> ECEF, column-major 4x4."
    )


class TileEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str
    column: int
    row: int
    bounds_working: tuple[float, float, float, float] = Field(
        description="Tile square (left, bottom, right, top) in the working CRS, metres."
    )
    bounds_wgs84: tuple[float, float, float, float] | None = Field(
        description="(west, south, east, north) degrees of the tile's building footprints."
    )
    origin: LocalOrigin | None = Field(description="Null for a tile without a GLB.")
    glb: FileRef | None = Field(description="Null when no building of the tile has heights.")
    geojson: FileRef | None
    building_count: int = Field(ge=0, description="Buildings assigned to the tile.")
    mesh_count: int = Field(ge=0, description="Buildings meshed in the GLB.")


class HeightsInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")
    vertical_datum: str | None = Field(description="Datum of the input heights, as stated.")
    input_reference: str = Field(description="orthometric or ellipsoidal.")
    in_ecef: str = Field(
        description="ellipsoidal (input already), orthometric-converted (h = H + N with the "
        "geoid model), or orthometric-unconverted (explicitly accepted: off by N)."
    )
    geoid_model: str | None
    geoid_grid: str | None = Field(description="File name of the geoid grid used.")
    geoid_grid_sha256: str | None


class TileSchemeInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: str = "fixed-grid"
    tile_size_m: float
    origin: tuple[float, float]
    rule: str = (
        "half-open squares [x0+c*s, x0+(c+1)*s) x [y0+r*s, y0+(r+1)*s) in the working CRS; "
        "a building belongs to the tile holding its footprint's representative point "
        "(shapely point_on_surface); id = 'c_r'"
    )


class Counts(BaseModel):
    model_config = ConfigDict(extra="forbid")
    buildings: int = Field(ge=0, description="Rows of the input, all in buildings.geojson.")
    meshed: int = Field(ge=0)
    lod13: int = Field(ge=0)
    without_height: int = Field(ge=0, description="Footprints only, null heights.")
    geometry_repaired: int = Field(ge=0)
    geometry_skipped: int = Field(ge=0)
    mesh_failed: int = Field(ge=0)
    tiles: int = Field(ge=0)
    glbs: int = Field(ge=0)


class TwinIndex(BaseModel):
    """The twin index (``twin/index.json``)."""

    model_config = ConfigDict(extra="forbid")
    format: str = INDEX_FORMAT
    twin_version: str
    created: str = Field(description="UTC creation time, ISO 8601.")
    working_crs: str = Field(description="Authority code when known, else WKT.")
    heights: HeightsInfo
    tile_scheme: TileSchemeInfo
    buildings_geojson: FileRef
    tileset: FileRef
    counts: Counts
    tiles: list[TileEntry]
