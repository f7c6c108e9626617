"""Pydantic v2 models of ``reports/crosscheck.json`` (the schema is generated from these)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

from pipeline.crosscheck.params import CrosscheckParams, RecordsMapping
from pipeline.io.atomic import write_bytes_atomic

SCHEMA_VERSION = 2

#: Classes of a detected building.
DetectionClass = Literal[
    "matched", "offset", "changed", "extended", "split", "merged", "part", "new"
]
#: Classes (status) of a record.
RecordClass = Literal[
    "matched", "offset", "changed", "split", "merged", "missing", "out_of_coverage"
]
DETECTION_CLASSES: tuple[str, ...] = get_args(DetectionClass)
RECORD_CLASSES: tuple[str, ...] = get_args(RecordClass)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RecordsInputSummary(_Model):
    """What reading the records found: counts are numbers of features."""

    path: str
    layer: str | None
    driver: str | None
    source_crs: str
    id_field: str | None = Field(description="Resolved id field (None: FID or OSM id).")
    height_field: str | None = Field(description="Resolved height field (None: not used).")
    levels_field: str | None = Field(description="Resolved storeys field (None: not used).")
    features_read: int = Field(ge=0)
    records_used: int = Field(ge=0, description="Records with a usable polygonal footprint.")
    geometry_repaired: int = Field(ge=0, description="Invalid footprints fixed by make_valid.")
    geometry_dropped_empty: int = Field(ge=0, description="Null, empty or zero-area footprints.")
    geometry_dropped_not_polygon: int = Field(ge=0, description="Points and lines dropped.")
    not_building_dropped: int = Field(ge=0, description="OSM features without building=*.")
    duplicate_ids_renamed: int = Field(ge=0, description="Repeated ids suffixed '#2', '#3'...")
    height_unparseable: int = Field(ge=0, description="Height text that is not a length.")
    height_out_of_range: int = Field(ge=0, description="Heights <= 0 m or > max_height_m.")
    levels_unparseable: int = Field(ge=0)
    levels_out_of_range: int = Field(ge=0)
    height_from_levels: int = Field(ge=0, description="Heights taken as storeys x storey height.")
    height_missing: int = Field(ge=0, description="Records left without any height.")
    unparseable_examples: list[str] = Field(description="Up to 10 rejected raw values.")


class DetectionCounts(_Model):
    matched: int = 0
    offset: int = 0
    changed: int = 0
    extended: int = 0
    split: int = 0
    merged: int = 0
    part: int = 0
    new: int = 0


class RecordCounts(_Model):
    matched: int = 0
    offset: int = 0
    changed: int = 0
    split: int = 0
    merged: int = 0
    missing: int = 0
    out_of_coverage: int = 0


class DriftEstimate(_Model):
    """Global translation of the records relative to the survey: record minus detection."""

    estimated: bool = Field(description="False when too few agreeing overlap groups.")
    applied: bool = Field(description="Whether it was removed before classifying.")
    east_m: float | None
    north_m: float | None
    east_ci_m: tuple[float, float] | None = Field(description="Confidence interval, m.")
    north_ci_m: tuple[float, float] | None
    confidence: float
    pairs: int = Field(
        ge=0,
        description=(
            "Overlap groups used: clean 1:1 pairs and split/merged groups whose unions agree."
        ),
    )
    spread_m: float | None = Field(
        description="Median distance of the groups' displacements from the estimate, m."
    )
    method: str


class HeightSummary(_Model):
    """Agreement of record heights with measured heights (measured minus record, m)."""

    compared: int = Field(ge=0, description="Records with both a record and a measured height.")
    mismatched: int = Field(ge=0)
    median_delta_m: float | None
    median_abs_delta_m: float | None
    no_record_height: int = Field(ge=0, description="Paired records without a height.")
    no_measured_height: int = Field(ge=0, description="Paired detections without a height.")


class ClassIds(_Model):
    detections: dict[DetectionClass, list[str]]
    records: dict[RecordClass, list[str]]
    height_mismatch_detections: list[str]
    height_mismatch_records: list[str]


class CrosscheckReport(_Model):
    """Contents of ``reports/crosscheck.json``."""

    schema_version: Literal[2] = SCHEMA_VERSION
    working_crs: str
    detections: int = Field(ge=0)
    records_total: int = Field(ge=0)
    detection_counts: DetectionCounts
    record_counts: RecordCounts
    drift: DriftEstimate
    heights: HeightSummary
    ids: ClassIds
    records_input: RecordsInputSummary | None
    coverage: str = Field(description="Where coverage came from: polygon, raster path, none.")
    params: CrosscheckParams
    mapping: RecordsMapping | None
    warnings: list[str]

    def summary_line(self) -> str:
        """One line for the run summary."""
        d, r = self.detection_counts, self.record_counts
        drift = (
            f"drift {self.drift.east_m:+.2f} E {self.drift.north_m:+.2f} N m"
            if self.drift.estimated
            else "drift not estimated"
        )
        return (
            f"crosscheck: {d.matched} matched, {d.offset} offset, {d.changed} changed, "
            f"{d.extended} extended, "
            f"{r.split} records split, {d.merged} detections merged, {d.part} parts, {d.new} new, "
            f"{r.missing} missing, {r.out_of_coverage} out of coverage, "
            f"{self.heights.mismatched}/{self.heights.compared} height mismatches; {drift}"
        )


def write_report(report: CrosscheckReport, path: str | Path) -> Path:
    """Write the report as indented JSON, atomically (temp file + os.replace)."""
    path = Path(path)
    write_bytes_atomic(path, (report.model_dump_json(indent=2) + "\n").encode())
    return path
