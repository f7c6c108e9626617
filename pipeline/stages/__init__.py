"""The stages, in DAG order. Each is a small class: parameters that key its cache, and a plan."""

from pipeline.stages.ingest import IngestStage
from pipeline.stages.tile import TileStage

#: Every implemented stage. Planned after these: segment, heights, crosscheck, export,
#: validate-registrations (see docs/architecture.md).
STAGES = (IngestStage(), TileStage())

__all__ = ["STAGES", "IngestStage", "TileStage"]
