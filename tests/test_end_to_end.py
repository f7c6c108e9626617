"""`twin sample` then `twin run`, as the README's demo does (small extent to stay fast)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio

from pipeline.cli import main
from pipeline.manifest import Manifest


def test_sample_then_run_then_rerun_executes_nothing(tmp_path: Path) -> None:
    survey = tmp_path / "sample"
    assert main(["sample", str(survey), "--seed", "3", "--extent-m", "120", "--gsd", "0.25"]) == 0
    wf = survey / "workflow.yaml"
    assert main(["run", str(wf), "--workers", "2"]) == 0
    out = survey / "out"
    m = Manifest.read(out)
    assert m.status == "succeeded" and m.working_crs == "EPSG:5186"
    assert m.grid is not None and (m.grid.width, m.grid.height) == (480, 480)
    assert {i.role for i in m.inputs} == {"orthophoto", "dsm", "dtm", "records", "registrations"}
    with rasterio.open(out / m.artifacts["ndsm"]) as ndsm:
        heights = ndsm.read(1, masked=True)
    # Buildings and trees stand out of the terrain; open ground stays near zero.
    assert np.ma.median(heights) < 0.5 and heights.max() > 3.0
    # The whole chain ran: footprints, heights, records, twin tiles with valid properties.
    import json

    import jsonschema

    assert [s.name for s in m.stages] == [
        "ingest",
        "tile",
        "segment",
        "heights",
        "crosscheck",
        "export",
        "validate-registrations",
    ]
    schema = json.loads((Path(__file__).parents[1] / "schemas/building.schema.json").read_text())
    features = json.loads((out / m.artifacts["buildings_geojson"]).read_text())["features"]
    assert len(features) > 0
    for feature in features:
        jsonschema.validate(feature["properties"], schema)
    # The sample's AR registrations, checked against the twin built from the same survey: the
    # deliberately wrong ones fail on the intended check, the others do not fail.
    report = json.loads((out / m.artifacts["registrations_report"]).read_text())
    expected = json.loads((survey / "truth/registrations.json").read_text())
    verdicts = {o["id"]: o for o in report["objects"]}
    assert set(verdicts) == set(expected["expected_failing_check"]) and len(verdicts) >= 5
    for oid, failing in expected["expected_failing_check"].items():
        failed = {c["check"] for c in verdicts[oid]["checks"] if c["status"] == "fail"}
        assert failed == ({failing} if failing else set()), (oid, verdicts[oid]["checks"])
    assert main(["run", str(wf), "--workers", "2"]) == 0
    again = Manifest.read(out)
    assert all(s.tasks_executed == 0 and s.tasks_cached == s.tasks_total for s in again.stages)
