"""Stage ``validate-registrations``: report file, manifest role, summary line, skipping."""

from __future__ import annotations

import json
from pathlib import Path

import pyproj
import pytest
import yaml
from ar.ar_twin_factory import EGM96, build_twin, obj

from pipeline.config import parse_workflow
from pipeline.runner.stage import StageContext
from pipeline.runner.tasks import TaskResult, execute_task
from pipeline.stages import STAGES
from pipeline.stages.registrations import REPORT, ValidateRegistrationsStage

pytestmark = pytest.mark.skipif(not EGM96.is_file(), reason="apt-get install -y proj-data")


def _ctx(out: Path, tmp: Path, registrations: Path | None) -> StageContext:
    inputs = {"dsm": "dsm.tif", "dtm": "dtm.tif"}
    if registrations is not None:
        inputs["registrations"] = str(registrations)
    wf = parse_workflow({"inputs": inputs}, path=tmp / "workflow.yaml")
    return StageContext(
        workflow=wf,
        workflow_path=tmp / "workflow.yaml",
        out_dir=out,
        survey=None,
        artifacts={"twin_index": "twin/index.json", "dtm": "rasters/dtm.tif"},
        checksum=lambda p: "0" * 64,
    )


def _drive(stage, ctx):
    """Run a stage's plan in-process, the way the runner does (no cache, no dask)."""
    plan = stage.plan(ctx)
    results = None
    try:
        while True:
            specs = plan.send(results) if results is not None else next(plan)
            results = []
            for spec in specs:
                sums, payload = execute_task(spec.func, spec.kwargs, str(ctx.out_dir), spec.outputs)
                results.append(TaskResult(spec.name, sums, payload, cached=False))
    except StopIteration as stop:
        return stop.value


def test_registered_after_export():
    names = [s.name for s in STAGES]
    assert names.index("validate-registrations") > names.index("export")
    assert ValidateRegistrationsStage().depends_on == ("export",)


def test_stage_writes_report_and_role(tmp_path):
    out = build_twin(tmp_path)
    reg = tmp_path / "registrations.json"
    reg.write_text(
        json.dumps({"objects": [obj("ok", 30, 30), obj("wall", 60, 49, size=(2, 4, 2))]})
    )
    output = _drive(ValidateRegistrationsStage(), _ctx(out, tmp_path, reg))
    assert output.artifacts == {"registrations_report": REPORT}
    report = json.loads((out / REPORT).read_text())
    assert report["summary"] == {"pass": 1, "warn": 0, "fail": 1}
    assert [o["id"] for o in report["objects"]] == ["ok", "wall"]
    assert output.summary["line"] == "validate-registrations: 2 objects: 1 pass, 0 warn, 1 fail"
    assert not list((out / "reports").glob(".*tmp*"))  # written atomically, nothing left


def test_stage_without_registrations_plans_nothing(tmp_path):
    output = _drive(ValidateRegistrationsStage(), _ctx(tmp_path, tmp_path, None))
    assert output.artifacts == {} and "skipped" in output.summary["line"]
    assert not (tmp_path / REPORT).exists()


def test_bad_registrations_file_is_a_user_error(tmp_path):
    from pipeline.errors import UserInputError

    reg = tmp_path / "registrations.json"
    reg.write_text('{"objects": [{"id": 1}]}')
    with pytest.raises(UserInputError, match="registrations.json"):
        _drive(ValidateRegistrationsStage(), _ctx(tmp_path, tmp_path, reg))


@pytest.mark.parametrize(
    ("doc", "expected"),
    [
        ('{"objects": [{"id": 1}]}', "registrations.json: objects.0.id: "),
        ('{"objects": [], "geoid_grid": "nope.gtx"}', "nope.gtx: geoid grid not found"),
        (None, "inputs.registrations: registrations file not found"),
    ],
)
def test_bad_registrations_stop_the_run_before_any_stage(tmp_path, capfd, doc, expected):
    """Read by the stage's check before the first stage: a scheduled run does not ingest,
    segment and export first. A run of stages that do not read it is not stopped."""
    from survey_factory import make_survey

    from pipeline.cli import main

    reg = tmp_path / "registrations.json"
    if doc is not None:
        reg.write_text(doc)
    wf = make_survey(tmp_path / "s", width=40, height=40)
    spec = yaml.safe_load(wf.read_text())
    spec["inputs"]["registrations"] = str(reg)
    wf.write_text(yaml.safe_dump(spec))
    assert main(["run", str(wf), "--out", str(tmp_path / "out")]) == 2
    err = capfd.readouterr().err
    assert expected in err and "Traceback" not in err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["manifest.json"]
    ingest = ["run", str(wf), "--out", str(tmp_path / "o2"), "--stages", "ingest"]
    assert main(ingest) == 0
    assert (tmp_path / "o2" / "rasters" / "dtm.tif").is_file()


def test_registrations_on_a_twin_of_open_ground(tmp_path):
    """A survey without buildings still validates its objects against the terrain: the frame
    comes from the tileset's root region, as there is no tile origin (it once failed with
    "the twin has no tile bounds")."""
    import rasterio
    from survey_factory import make_survey

    from pipeline.runner import RunOptions, run_workflow

    wf = make_survey(tmp_path / "s", width=40, height=40)
    with rasterio.open(tmp_path / "s" / "dtm.tif") as dtm:
        x, y = (dtm.bounds.left + dtm.bounds.right) / 2, (dtm.bounds.bottom + dtm.bounds.top) / 2
        lon, lat = pyproj.Transformer.from_crs(dtm.crs, "EPSG:4326", always_xy=True).transform(x, y)

    def ground(oid: str, lon: float, lat: float, h: float) -> dict:
        pos = {"lon": lon, "lat": lat, "h": h, "height_ref": "ground"}
        return {"id": oid, "kind": "ground", "size_m": [1, 1, 1], "position": pos}

    reg = tmp_path / "registrations.json"
    objects = [
        ground("bench", lon, lat, 0),
        ground("kite", lon, lat + 2e-5, 5),
        ground("far", lon + 0.1, lat, 0),
    ]
    reg.write_text(json.dumps({"objects": objects}))
    spec = yaml.safe_load(wf.read_text())
    spec["inputs"]["registrations"] = str(reg)
    wf.write_text(yaml.safe_dump(spec))
    res = run_workflow(wf, RunOptions(out=tmp_path / "out", workers=1))
    assert res.manifest.status == "succeeded"
    report = json.loads((res.out_dir / REPORT).read_text())
    checks = {o["id"]: {c["check"]: c["status"] for c in o["checks"]} for o in report["objects"]}
    assert checks["bench"]["coverage"] == checks["bench"]["base"] == "pass"
    assert checks["bench"]["buildings"] == "pass"
    assert checks["kite"]["base"] == "fail"  # 5 m above the ground: floating
    assert checks["far"]["coverage"] == "fail"


@pytest.mark.slow
def test_full_run_with_registrations(tmp_path):
    """Sample survey, true footprints, every stage through validate-registrations."""
    import geopandas as gpd
    from stage_doubles import TruthFootprints

    from pipeline.runner import RunOptions, run_workflow
    from pipeline.sample import generate_sample
    from pipeline.stages import (
        CrosscheckStage,
        ExportStage,
        HeightsStage,
        IngestStage,
        TileStage,
    )

    paths = generate_sample(tmp_path / "s", seed=7, extent_m=160.0, gsd_m=0.5)
    truth = gpd.read_file(paths.truth_buildings).to_crs("EPSG:4326")
    inside = truth.geometry.iloc[0].representative_point()
    west, south, east, north = truth.total_bounds
    objects = [
        {
            "id": "in-building",
            "kind": "ground",
            "size_m": [1, 1, 1],
            "position": {"lat": inside.y, "lon": inside.x, "h": 0.0, "height_ref": "ground"},
        },
        {
            "id": "far-away",
            "kind": "ground",
            "size_m": [1, 1, 1],
            "position": {"lat": north + 0.01, "lon": east, "h": 0.0, "height_ref": "ground"},
        },
    ]
    reg = tmp_path / "s" / "registrations.json"
    reg.write_text(json.dumps({"objects": objects}))
    wf = yaml.safe_load(Path(paths.workflow).read_text())
    wf["inputs"]["registrations"] = "registrations.json"
    Path(paths.workflow).write_text(yaml.safe_dump(wf))
    stages = [
        IngestStage(),
        TileStage(),
        TruthFootprints(paths.truth_buildings),
        HeightsStage(),
        CrosscheckStage(),
        ExportStage(),
        ValidateRegistrationsStage(),
    ]
    res = run_workflow(paths.workflow, RunOptions(out=tmp_path / "out", workers=1), stages=stages)
    m = res.manifest
    assert m.artifacts["registrations_report"] == REPORT
    report = json.loads((res.out_dir / REPORT).read_text())
    by_id = {o["id"]: {c["check"]: c for c in o["checks"]} for o in report["objects"]}
    assert by_id["in-building"]["buildings"]["status"] == "fail"
    assert by_id["far-away"]["coverage"]["status"] == "fail"
    rec = next(s for s in m.stages if s.name == "validate-registrations")
    assert rec.summary["fail"] == 2 and rec.tasks_total == 1
