from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.config import Workflow, load_workflow
from pipeline.errors import WorkflowError


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "wf.yaml"
    p.write_text(text)
    return p


def test_relative_paths_resolve_against_the_workflow_folder(tmp_path: Path) -> None:
    sub = tmp_path / "survey"
    sub.mkdir()
    wf = load_workflow(_write(sub, "inputs: {dsm: a/dsm.tif, dtm: /abs/dtm.tif}\noutput: o\n"))
    assert wf.inputs.dsm == (sub / "a" / "dsm.tif").resolve()
    assert wf.inputs.dtm == Path("/abs/dtm.tif")
    assert wf.output == (sub / "o").resolve()
    assert wf.tiling.tile_size_m == 100.0


def test_unknown_keys_and_wrong_types_name_file_key_path_and_expectation(tmp_path: Path) -> None:
    p = _write(tmp_path, "inputs: {dsm: d.tif, dtm: t.tif, dsn: x}\ntiling: {tile_size_m: big}\n")
    with pytest.raises(WorkflowError) as err:
        load_workflow(p)
    msg = str(err.value)
    assert f"{p}: inputs.dsn: unknown key" in msg
    assert f"{p}: tiling.tile_size_m: Input should be a valid number" in msg
    assert "'big'" in msg


def test_missing_required_input_and_geographic_working_crs(tmp_path: Path) -> None:
    p = _write(tmp_path, "inputs: {dsm: d.tif}\ncrs: EPSG:4326\n")
    with pytest.raises(WorkflowError) as err:
        load_workflow(p)
    assert (
        f"{p}: inputs: Value error, give both `dsm` and `dtm` GeoTIFFs, or `point_clouds`"
        in str(err.value)
    )
    assert "crs: Value error, the working CRS must be projected" in str(err.value)


def test_yaml_syntax_error_gives_line(tmp_path: Path) -> None:
    with pytest.raises(WorkflowError, match=r"line 3, column 1: not valid YAML"):
        load_workflow(_write(tmp_path, "inputs:\n  dsm: [a\n"))


def test_missing_workflow_file(tmp_path: Path) -> None:
    with pytest.raises(WorkflowError, match="workflow file not found"):
        load_workflow(tmp_path / "nope.yaml")


def test_schema_is_generated_from_the_model() -> None:
    schema = Workflow.model_json_schema()
    assert schema["additionalProperties"] is False
    assert "inputs" in schema["required"]
