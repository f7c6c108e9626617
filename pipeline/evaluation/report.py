"""The evaluation report (pydantic v2); ``twin eval`` writes it as JSON."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PixelMetrics(_M):
    """Pixel scores of building vs not building, on ``gsd_m`` pixels inside the valid area."""

    gsd_m: float
    iou: float
    precision: float
    recall: float
    n_pixels: int


class ObjectMetrics(_M):
    """One-to-one matches of footprints at IoU >= ``iou_threshold``."""

    iou_threshold: float
    n_truth: int
    n_predicted: int
    true_positives: int
    false_positives: int
    false_negatives: int
    precision: float
    recall: float
    f1: float
    mean_matched_iou: float | None


class BoundaryMetrics(_M):
    """Distances (metres) between matched outlines, sampled every ``spacing_m`` along both."""

    spacing_m: float
    n_samples: int
    median_m: float | None
    mean_m: float | None
    p90_m: float | None


class LargeBuildings(_M):
    """Truth buildings of at least ``min_area_m2``: matched at IoU >= 0.5, or detected (a
    prediction covers at least half of them)."""

    min_area_m2: float
    n: int
    matched: int
    detected: int
    missed_ids: list[str] = Field(default_factory=list)


class HeightMetrics(_M):
    """``height`` of matched buildings minus the truth's ``height``, metres."""

    n: int
    median_abs_m: float | None
    rmse_m: float | None
    bias_m: float | None


class EvalReport(_M):
    """Accuracy of predicted building footprints against a truth."""

    predicted: str
    truth: str
    crs: str | None
    pixel: PixelMetrics
    objects: ObjectMetrics
    boundary: BoundaryMetrics
    large: LargeBuildings
    heights: HeightMetrics | None = None
    notes: list[str] = Field(default_factory=list)
