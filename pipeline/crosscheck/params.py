"""Parameters of the records cross-check (pydantic v2, strict: unknown keys are errors).

Lengths are metres in the working CRS (projected, metres); ratios are unitless in [0, 1].
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class RecordsMapping(BaseModel):
    """Which fields of a records source hold the id, the height and the storey count.

    A field left at its default that the source lacks is tolerated (noted in the report); a
    field named explicitly that the source lacks is an error naming the file and the field.
    Field names match case-insensitively when the match is unique.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    layer: str | None = Field(
        None,
        description=(
            "Layer to read. None: the only layer; for OSM sources the 'multipolygons' layer "
            "(closed building ways and building multipolygon relations)."
        ),
    )
    id_field: str | None = Field(
        None,
        description=(
            "Record id field. None: 'way/<id>' or 'relation/<id>' for OSM, else the feature "
            "FID (or row number) as a string."
        ),
    )
    height_field: str | None = Field(
        "height", description="Building height above ground, metres (numbers or text '12 m')."
    )
    levels_field: str | None = Field(
        "building:levels", description="Number of storeys above ground (used without height)."
    )
    storey_height_m: float = Field(
        3.0, gt=0, le=20, description="Metres per storey when only the storey count is known."
    )
    source_crs: str | None = Field(
        None,
        description="CRS of the source when it declares none (e.g. 'EPSG:4326'). Never overrides.",
    )
    max_height_m: float = Field(
        1000.0, gt=0, description="Heights above this (m) are implausible: nulled and counted."
    )


class CrosscheckParams(BaseModel):
    """How detections are matched to records, classified and compared in height."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    iou_threshold: float = Field(
        0.5, gt=0, le=1, description="IoU for 'matched' (and for 'offset' once shifted)."
    )
    min_overlap_ratio: float = Field(
        0.3,
        gt=0,
        le=1,
        description=(
            "A detection-record overlap counts when it covers at least this share of either "
            "footprint (smaller overlaps, e.g. slivers along shared walls, are ignored)."
        ),
    )
    contain_ratio: float = Field(
        0.5,
        gt=0,
        le=1,
        description=(
            "Share of a part that must lie inside the whole for split/merged: a record is "
            "'split' when >= 2 detections each lie this much inside it; a detection is "
            "'merged' when >= 2 records each lie this much inside it (or one does, and "
            "others that no other detection overlaps lie min_overlap_ratio inside it)."
        ),
    )
    fragment_ratio: float = Field(
        0.15,
        ge=0,
        lt=1,
        description=(
            "A detection inside a record covering less than this share of the record's area "
            "does not make the record 'split' (a register merging buildings gives each a "
            ">= 22 % share on the validation seeds; segmentation fragments <= 9 %); inside a "
            "record matched to another detection it is a 'part' of that building. 0 counts "
            "every detection."
        ),
    )
    extended_ratio: float | None = Field(
        0.3,
        gt=0,
        lt=1,
        description=(
            "A 1:1 detection (matched or changed) with at least this share of its area "
            "outside every record (each grown by extended_buffer_m) is 'extended': it holds a "
            "building or an extension the register lacks, joined to the recorded one; its "
            "record is 'matched' when it lies at least contain_ratio inside it. None: off."
        ),
    )
    extended_min_m2: float = Field(
        20.0,
        ge=0,
        description="... and that outside part covers at least this many m2.",
    )
    extended_buffer_m: float = Field(
        0.5,
        ge=0,
        description=(
            "The record is grown by this much (m) before measuring the part outside it, so "
            "outline noise along its edges does not count."
        ),
    )
    offset_min_m: float = Field(
        0.8,
        ge=0,
        description=(
            "A 1:1 pair whose own displacement (after removing the drift) is at least this "
            "long, and whose outlines agree once shifted, is 'offset', m."
        ),
    )
    offset_explained_ratio: float = Field(
        0.3,
        gt=0,
        le=1,
        description=(
            "Shifting the record by its own displacement must remove at least this share of "
            "the outline disagreement (1 - IoU) for 'offset': a detection that lacks a "
            "corner also moves its centroid, but shifting explains little of its IoU loss "
            "(~10 %; true 1-3 m offsets under +-0.4 m outline noise: >= 45 %)."
        ),
    )
    height_tolerance_m: float = Field(
        1.5, ge=0, description="Heights agree within max(this, ratio x record height), m."
    )
    height_tolerance_ratio: float = Field(
        0.10, ge=0, le=1, description="Relative height tolerance (of the record height)."
    )
    levels_tolerance_storeys: float = Field(
        1.0,
        ge=0,
        description=(
            "For heights derived from storeys only, the tolerance is at least this many "
            "storeys (x storey_height_m): a storey count says nothing about the roof."
        ),
    )
    part_height_percentile: float = Field(
        70.0,
        ge=0,
        le=100,
        description=(
            "With an nDSM: percentile (like the heights stage's LoD1.2 default) of the nDSM "
            "inside a merged record's own part of the detection: its measured height."
        ),
    )
    apply_drift: bool = Field(
        True, description="Remove the estimated global drift before classifying."
    )
    drift_min_iou: float = Field(
        0.3, gt=0, le=1, description="Clean 1:1 pairs with at least this IoU estimate the drift."
    )
    drift_iterations: int = Field(
        2, ge=1, le=10, description="Re-match with the drift removed this many times."
    )
    drift_confidence: float = Field(
        0.95, gt=0, lt=1, description="Confidence level of the drift interval."
    )
    min_drift_pairs: int = Field(
        5, ge=1, description="Fewer clean pairs than this: no drift is estimated (reported)."
    )
    min_coverage_ratio: float = Field(
        0.5,
        ge=0,
        le=1,
        description=(
            "A record without any detection is judged ('missing') only if at least this "
            "share of its footprint lies in the survey coverage; else 'out_of_coverage'."
        ),
    )
    coverage_simplify_m: float = Field(
        1.0, ge=0, description="Simplification of a coverage polygon traced from a raster, m."
    )
    fail_if_no_overlap: bool = Field(
        True,
        description=(
            "Raise when no record touches the survey coverage (usually a wrong file or CRS); "
            "False: report every record as out_of_coverage."
        ),
    )
