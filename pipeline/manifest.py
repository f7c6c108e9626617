"""The run manifest ``OUT/manifest.json``: models (source of ``schemas/manifest.schema.json``).

The manifest is rewritten atomically after every stage, so a killed run leaves a valid one that
says how far it got.
"""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.io.atomic import write_json_atomic

#: Roles of artefacts, relative to OUT. Later stages add theirs here.
ArtifactRole = Literal[
    "ortho",
    "nir",
    "dsm",
    "dtm",
    "ndsm",
    "dtm_interpolated",
    "classes",
    "multi_return",
    "plane_residual",
    "tiles",
    "buildings",
    "building_probability",
    "buildings_geojson",
    "twin_index",
    "tileset",
    "crosscheck_report",
    "registrations_report",
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InputRecord(_Model):
    role: str = Field(description="Input role in the workflow (orthophoto, dsm, dtm, records...).")
    path: str = Field(description="Absolute path as read.")
    sha256: str
    size_bytes: int


class RasterInputInfo(_Model):
    """What ingest learnt about one input raster."""

    role: str
    crs: str = Field(description="CRS name or EPSG code as read.")
    crs_normalised: bool = Field(
        False, description="The file's non-authority WKT was recognised as this EPSG CRS."
    )
    width: int
    height: int
    resolution: tuple[float, float] = Field(description="Pixel size in the raster's CRS units.")
    dtype: str
    band_count: int
    nodata: float | None
    vertical_unit: str | None = Field(None, description="For elevations: unit values were in.")
    vertical_unit_source: str | None = Field(
        None, description="Where the vertical unit came from: crs, workflow, or assumed."
    )
    rescale: tuple[float, float] | None = Field(
        None, description="uint16 imagery: input values mapped to 0 and 255."
    )


class TileRecord(_Model):
    id: str
    row: int
    col: int
    core_bounds: tuple[float, float, float, float] = Field(
        description="(left, bottom, right, top), working CRS, metres."
    )
    padded_bounds: tuple[float, float, float, float]
    core_window: tuple[int, int, int, int] = Field(
        description="(col_off, row_off, width, height) in working-grid pixels."
    )


class StageRecord(_Model):
    name: str
    status: Literal["pending", "running", "done", "failed"] = "pending"
    seconds: float = 0.0
    tasks_total: int = 0
    tasks_executed: int = 0
    tasks_cached: int = 0
    summary: dict[str, Any] = Field(
        default_factory=dict, description="Stage-specific counts (buildings, flags, classes...)."
    )


class ErrorRecord(_Model):
    stage: str | None = None
    kind: str = Field(description="Error class name.")
    message: str
    path: str | None = None
    field: str | None = None


class GridRecord(_Model):
    crs_wkt: str
    transform: tuple[float, float, float, float, float, float] = Field(
        description="Affine (a, b, c, d, e, f), pixel to working CRS."
    )
    width: int
    height: int
    resolution_m: float


class Manifest(_Model):
    """``OUT/manifest.json``."""

    pipeline_version: str
    status: Literal["running", "succeeded", "failed"] = "running"
    started_at: str
    finished_at: str | None = None
    workflow_path: str
    workflow_sha256: str
    inputs: list[InputRecord] = []
    rasters: list[RasterInputInfo] = []
    working_crs: str | None = Field(None, description="Working CRS name (EPSG code when known).")
    vertical_datum: str | None = Field(
        None, description="Vertical CRS of elevations when the inputs state it."
    )
    grid: GridRecord | None = None
    tiles: list[TileRecord] = []
    stages: list[StageRecord] = []
    errors: list[ErrorRecord] = []
    artifacts: dict[ArtifactRole, str] = Field(
        default_factory=dict, description="Role -> path relative to OUT."
    )

    def stage(self, name: str) -> StageRecord:
        for rec in self.stages:
            if rec.name == name:
                return rec
        rec = StageRecord(name=name)
        self.stages.append(rec)
        return rec

    def write(self, out_dir: Path) -> None:
        write_json_atomic(out_dir / "manifest.json", self.model_dump(mode="json"))

    @classmethod
    def read(cls, out_dir: Path) -> Manifest:
        return cls.model_validate_json((out_dir / "manifest.json").read_text())


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
