"""Properties of one building as the twin publishes it (``twin/buildings.geojson``).

The ``buildings`` layer grows a column group per stage; this model is their union, the source of
``schemas/building.schema.json``: segment (``area_m2``, ``confidence``, ``source``), heights
(:class:`pipeline.heights.BuildingHeights`), crosscheck (match columns) and export (``tile``,
``lod``). A column group is absent (null) when its stage did not produce it. Heights are metres;
``*_z*`` values are absolute in the survey's vertical datum (see the twin index).
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field

from pipeline.crosscheck.report import DetectionClass
from pipeline.heights.models import BuildingHeights


class BuildingProperties(BuildingHeights):
    """GeoJSON feature properties of a building in the twin."""

    model_config = ConfigDict(extra="forbid")

    # segment
    area_m2: float | None = Field(None, ge=0, description="Footprint area, square metres.")
    confidence: float | None = Field(
        None, ge=0, le=1, description="Mean building probability over the footprint."
    )
    source: str | None = Field(None, description="Model name and version that found it.")
    # crosscheck
    match: DetectionClass | None = Field(None, description="Class against the public records.")
    record_id: str | None = Field(None, description="Matched record (1:1 classes).")
    record_ids: str | None = Field(None, description="All overlapping records, ';'-separated.")
    iou: float | None = Field(None, ge=0, le=1)
    record_height: float | None = Field(None, description="Record height (or storeys x m).")
    height_delta: float | None = Field(None, description="height - record_height, metres.")
    height_mismatch: bool | None = None
    offset_e: float | None = Field(None, description="Record minus detection, metres east.")
    offset_n: float | None = Field(None, description="Record minus detection, metres north.")
    # export
    tile: str | None = Field(None, description="Client tile holding the building's mesh.")
    lod: Literal["1.2", "1.3"] | None = Field(None, description="Mesh level of detail.")
