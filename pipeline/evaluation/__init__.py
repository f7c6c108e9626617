"""Evaluation of building footprints: ``twin eval OUT --truth FILE``."""

from pipeline.evaluation.breakdown import object_errors
from pipeline.evaluation.metrics import (
    boundary_distances,
    evaluate,
    evaluate_output,
    match_footprints,
    write_report,
)
from pipeline.evaluation.report import EvalReport
from pipeline.evaluation.truth import footprints_from_class_raster, read_footprints

__all__ = [
    "EvalReport",
    "boundary_distances",
    "evaluate",
    "evaluate_output",
    "footprints_from_class_raster",
    "match_footprints",
    "object_errors",
    "read_footprints",
    "write_report",
]
