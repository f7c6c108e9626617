"""Stage ``crosscheck``: buildings against public building records.

One task for the whole survey (matching is vectorised with an STRtree: 100,000 x 100,000 in
10-20 s). It reads the ``buildings`` layer (with heights), the records (``inputs.records``
with ``inputs.records_mapping``), the DSM's valid area as coverage and the nDSM (merged
records are also measured in their own part), and writes the final ``buildings.gpkg``
(layers ``buildings`` with match columns, ``records`` with each record's status and
``unrecorded``: what no record covers) and ``reports/crosscheck.json``. Without records the
buildings are published unchanged and no report is written.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pipeline.config import Workflow
from pipeline.crosscheck import (
    CrosscheckParams,
    RecordsMapping,
    check_records_overlap,
    crosscheck,
    read_records,
)
from pipeline.crosscheck.records import inspect_records
from pipeline.crosscheck.report import write_report
from pipeline.io.vector import decode_nested, read_layer, write_gpkg
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec

BUILDINGS = "buildings.gpkg"
REPORT = "reports/crosscheck.json"


def crosscheck_task(
    *,
    buildings: str,
    records: str | None,
    mapping: Mapping[str, Any],
    params: Mapping[str, Any],
    coverage: str,
    working_crs: str,
    ndsm: str | None = None,
    out_path: str,
    report_path: str,
) -> dict[str, Any]:
    """Task: classify every building and record; write the layers and the report."""
    detections = decode_nested(read_layer(buildings, "buildings"))
    if records is None:
        write_gpkg({"buildings": detections}, out_path)
        return {}
    recs = read_records(
        records, mapping=RecordsMapping.model_validate(dict(mapping)), working_crs=working_crs
    )
    result = crosscheck(
        detections,
        recs,
        coverage=coverage,
        params=CrosscheckParams.model_validate(dict(params)),
        mapping=RecordsMapping.model_validate(dict(mapping)),
        ndsm=ndsm,
    )
    write_gpkg(
        {"buildings": result.buildings, "records": result.records, "unrecorded": result.unrecorded},
        out_path,
    )
    write_report(result.report, report_path)
    report = result.report
    return {
        "summary": {
            "line": report.summary_line(),
            "detections": report.detection_counts.model_dump(),
            "records": report.record_counts.model_dump(),
        }
    }


class CrosscheckStage:
    """``buildings`` + records -> match columns, ``records`` layer, report."""

    name = "crosscheck"
    depends_on: tuple[str, ...] = ("heights",)

    def params(self, workflow: Workflow) -> dict[str, Any]:
        return {
            "crosscheck": workflow.stages.crosscheck.model_dump(mode="json"),
            "mapping": workflow.inputs.records_mapping.model_dump(mode="json"),
        }

    def check(self, ctx: StageContext) -> None:
        """Before any stage: the records open, hold geometries, have the mapped fields and a
        CRS, and (unless ``stages.crosscheck.fail_if_no_overlap`` is false) their layer extent
        meets the survey's bounds (a wrong file or CRS otherwise)."""
        records = ctx.workflow.inputs.records
        if records is None:
            return
        mapping = ctx.workflow.inputs.records_mapping
        if ctx.workflow.stages.crosscheck.fail_if_no_overlap:
            grid = ctx.survey.grid
            check_records_overlap(records, mapping, grid.bounds, grid.crs)
        else:
            inspect_records(records, mapping)

    def plan(self, ctx: StageContext) -> StagePlan:
        records = ctx.workflow.inputs.records
        buildings = ctx.path("buildings")
        # heights of merged/split records are measured inside their own part of the nDSM
        ndsm = ctx.path("ndsm") if "ndsm" in ctx.artifacts else None
        outputs = (BUILDINGS, REPORT) if records is not None else (BUILDINGS,)
        results = yield [
            TaskSpec(
                name="crosscheck",
                func=crosscheck_task,
                kwargs={
                    "buildings": str(buildings),
                    "records": str(records) if records is not None else None,
                    # Only the keys the workflow set: a default field the source lacks is
                    # tolerated, a field named explicitly must exist.
                    "mapping": ctx.workflow.inputs.records_mapping.model_dump(
                        mode="json", exclude_unset=True
                    ),
                    "params": ctx.workflow.stages.crosscheck.model_dump(mode="json"),
                    "coverage": str(ctx.path("dsm")),
                    "working_crs": ctx.survey.grid.crs,
                    "ndsm": str(ndsm) if ndsm is not None else None,
                    "out_path": str(ctx.out_dir / BUILDINGS),
                    "report_path": str(ctx.out_dir / REPORT),
                },
                outputs=outputs,
                inputs=(
                    buildings,
                    ctx.path("dsm"),
                    *((ndsm,) if ndsm is not None else ()),
                    *((records,) if records else ()),
                ),
            )
        ]
        artifacts = {"buildings": BUILDINGS}
        if records is not None:
            artifacts["crosscheck_report"] = REPORT
        summary = results[0].payload.get("summary", {})
        return StageOutput(artifacts=artifacts, summary=summary)
