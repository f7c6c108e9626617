"""Stage ``validate-registrations``: AR object registrations checked against the twin.

Runs after ``export`` when the workflow gives ``inputs.registrations`` (a Registrations JSON,
docs/ar.md); without it the stage plans no task and says so in its summary. One task reads
the twin the export wrote (``OUT/twin/`` and the DTM, role ``dtm``), runs
:func:`pipeline.ar.validate.validate_registrations` and writes ``reports/registrations.json``
(atomically; role ``registrations_report``). Failing objects do not fail the run: the report
and the summary line (pass/warn/fail counts) say which they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.ar.frames import GeoidGrid
from pipeline.ar.models import Registrations, load_json_model
from pipeline.config import Workflow
from pipeline.errors import InputIOError
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec

REPORT = "reports/registrations.json"


def _geoid(reg: Registrations, registrations: Path) -> Path | None:
    if reg.geoid_grid is None:
        return None
    p = Path(reg.geoid_grid)
    return p if p.is_absolute() else (registrations.parent / p).resolve()


def read_registrations(path: Path) -> tuple[Registrations, Path | None]:
    """The registrations and their geoid grid (a relative path is beside the file).

    The stage's ``check`` calls this too, so a bad file stops the run before any stage.

    Raises
    ------
    UserInputError
        The file is unreadable, not JSON or not a Registrations document (the message names
        the field), or its geoid grid is missing or unusable by PROJ.
    """
    reg = load_json_model(path, Registrations)
    assert isinstance(reg, Registrations)
    geoid = _geoid(reg, path)
    if geoid is not None:
        GeoidGrid(geoid)
    return reg, geoid


def validate_task(*, registrations: str, out_dir: str, report_path: str) -> dict[str, Any]:
    """Task: validate the registrations against OUT's twin; write the JSON report."""
    from pipeline.ar.twin import Twin
    from pipeline.ar.validate import finite, validate_registrations
    from pipeline.io.atomic import write_json_atomic

    path = Path(registrations)
    reg, geoid = read_registrations(path)
    report = validate_registrations(reg, Twin.open(out_dir), geoid_grid=geoid)
    report = {"registrations": str(path), **report}
    write_json_atomic(report_path, finite(report))
    counts = report["summary"]
    n = len(report["objects"])
    line = (
        f"validate-registrations: {n} objects: {counts['pass']} pass, {counts['warn']} warn, "
        f"{counts['fail']} fail"
    )
    return {"summary": {"line": line, **counts, "objects": n}}


class ValidateRegistrationsStage:
    """Registrations JSON + twin -> ``reports/registrations.json``."""

    name = "validate-registrations"
    depends_on: tuple[str, ...] = ("export",)

    def params(self, workflow: Workflow) -> dict[str, Any]:
        reg = workflow.inputs.registrations
        return {"registrations": str(reg) if reg is not None else None}

    def check(self, ctx: StageContext) -> None:
        """Before any stage: the registrations file parses and its geoid grid is usable, so
        a bad file is not found only after the export it is validated against."""
        registrations = ctx.workflow.inputs.registrations
        if registrations is None:
            return
        if not registrations.is_file():
            raise InputIOError(
                "registrations file not found", path=registrations, field="inputs.registrations"
            )
        read_registrations(registrations)

    def plan(self, ctx: StageContext) -> StagePlan:
        registrations = ctx.workflow.inputs.registrations
        if registrations is None:
            line = "validate-registrations: skipped (no inputs.registrations)"
            return StageOutput(summary={"line": line})
            yield []  # pragma: no cover - makes this a generator
        _, geoid = read_registrations(Path(registrations))
        inputs = [Path(registrations), ctx.path("twin_index")]
        if "dtm" in ctx.artifacts:
            inputs.append(ctx.path("dtm"))
        if geoid is not None:
            inputs.append(geoid)
        results = yield [
            TaskSpec(
                name="validate",
                func=validate_task,
                kwargs={
                    "registrations": str(registrations),
                    "out_dir": str(ctx.out_dir),
                    "report_path": str(ctx.out_dir / REPORT),
                },
                outputs=(REPORT,),
                inputs=tuple(inputs),
            )
        ]
        return StageOutput(
            artifacts={"registrations_report": REPORT},
            summary=results[0].payload.get("summary", {}),
        )
