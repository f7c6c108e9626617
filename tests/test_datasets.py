"""``twin workflow``: workflows that read the real datasets in place, and their bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.config import load_workflow
from pipeline.datasets import DATASETS, default_data_dir, write_dataset_workflow
from pipeline.errors import UserInputError


def _fake_data(root: Path) -> Path:
    """Empty files laid out like ../shared/data (globs get one match each)."""
    for d in DATASETS.values():
        for rel in d.files.values():
            for r in (rel,) if isinstance(rel, str) else rel:
                path = root / d.folder / r.replace("*", "77055_627760")
                path.parent.mkdir(parents=True, exist_ok=True)
                path.touch()
    return root


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_written_workflow_reads_the_data_in_place(name: str, tmp_path: Path) -> None:
    data = _fake_data(tmp_path / "shared")
    dest = tmp_path / "wf" / f"{name}.yaml"
    returned = write_dataset_workflow(name, data, dest)
    loaded = load_workflow(dest)
    assert loaded == returned and loaded.name == name
    i = loaded.inputs
    paths = [p for p in (i.orthophoto, i.nir, i.dsm, i.dtm, i.records) if p] + i.point_clouds
    assert paths and all(p.is_absolute() and p.is_relative_to(data.resolve()) for p in paths)
    assert loaded.output == dest.parent / "out" / name
    assert dest.read_text().startswith("# ")  # says where it came from and why


def test_delft_keeps_the_crs_its_files_lack(tmp_path: Path) -> None:
    wf = write_dataset_workflow("delft", _fake_data(tmp_path), tmp_path / "d.yaml")
    assert wf.crs == "EPSG:7415" and wf.grid.resolution_m == 0.5
    assert "the LAZ files state no CRS" in (tmp_path / "d.yaml").read_text()


def test_a_missing_file_is_named_and_nothing_is_written(tmp_path: Path) -> None:
    data = _fake_data(tmp_path / "shared")
    (data / "delft" / "bgt_pand.sqlite").unlink()
    dest = tmp_path / "delft.yaml"
    with pytest.raises(UserInputError, match=r"bgt_pand\.sqlite: file not found.*inputs\.records"):
        write_dataset_workflow("delft", data, dest)
    assert not dest.exists() and not list(tmp_path.glob(".*"))


def test_a_glob_matching_nothing_is_named(tmp_path: Path) -> None:
    data = _fake_data(tmp_path)
    for laz in (data / "montpellier").glob("*.laz"):
        laz.unlink()
    with pytest.raises(UserInputError, match=r"no file matches.*inputs\.point_clouds"):
        write_dataset_workflow("montpellier", data, tmp_path / "m.yaml")


def test_default_data_dir_beside_a_folder_or_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("TWIN_SHARED_DATA", raising=False)
    checkout = tmp_path / "main"
    assert default_data_dir(checkout) == tmp_path / "shared" / "data"  # tests and benches
    assert default_data_dir() == Path("..") / "shared" / "data"  # the CLI, from the cwd
    monkeypatch.setenv("TWIN_SHARED_DATA", str(tmp_path / "elsewhere"))
    assert default_data_dir(checkout) == default_data_dir() == tmp_path / "elsewhere"


def test_cli_writes_and_exits_2_on_bad_input(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _fake_data(tmp_path / "shared")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TWIN_SHARED_DATA", str(data))
    assert main(["workflow", "alexandria"]) == 0
    assert load_workflow(tmp_path / "alexandria.yaml").inputs.records is not None
    assert main(["workflow", "delft", "--data", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "nowhere/delft: dataset folder not found" in err
    assert not (tmp_path / "delft.yaml").exists()
    with pytest.raises(SystemExit) as exc:
        main(["workflow", "paris"])
    assert exc.value.code == 2


@pytest.mark.realdata
def test_the_real_data_has_every_file(shared_data: Path, tmp_path: Path) -> None:
    for name in DATASETS:
        write_dataset_workflow(name, shared_data, tmp_path / f"{name}.yaml")
