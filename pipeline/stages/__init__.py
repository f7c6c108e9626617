"""The stages, in DAG order. Each is a small class: parameters that key its cache, and a plan."""

from pipeline.stages.crosscheck import CrosscheckStage
from pipeline.stages.export import ExportStage
from pipeline.stages.heights import HeightsStage
from pipeline.stages.ingest import IngestStage
from pipeline.stages.registrations import ValidateRegistrationsStage
from pipeline.stages.segment import SegmentStage
from pipeline.stages.tile import TileStage

#: Every implemented stage, in DAG order. ``validate-registrations`` plans no task without
#: ``inputs.registrations``.
STAGES = (
    IngestStage(),
    TileStage(),
    SegmentStage(),
    HeightsStage(),
    CrosscheckStage(),
    ExportStage(),
    ValidateRegistrationsStage(),
)

__all__ = [
    "STAGES",
    "CrosscheckStage",
    "ExportStage",
    "HeightsStage",
    "IngestStage",
    "SegmentStage",
    "TileStage",
    "ValidateRegistrationsStage",
]
