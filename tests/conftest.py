"""Shared fixtures: where the real datasets live, and skipping cleanly when they are absent."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from pipeline.datasets import default_data_dir

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real test data folder; skips the test with a clear message when it is absent."""
    path = default_data_dir(REPO_ROOT)
    if not path.is_dir():
        pytest.skip(f"real data not found at {path} (set TWIN_SHARED_DATA to its folder)")
    return path


@pytest.fixture(scope="session")
def shared_workflow(
    shared_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> Callable[[str], Path]:
    """Writes ``twin workflow NAME`` for the real data into a temporary folder; returns its path."""
    from pipeline.datasets import write_dataset_workflow

    folder = tmp_path_factory.mktemp("workflows")

    def write(name: str) -> Path:
        dest = folder / f"{name}.yaml"
        if not dest.exists():
            write_dataset_workflow(name, shared_data, dest)
        return dest

    return write
