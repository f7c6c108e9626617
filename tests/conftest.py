"""Shared fixtures: where the real datasets live, and skipping cleanly when they are absent."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$TWIN_SHARED_DATA`` or ``../shared/data`` beside the checkout."""
    env = os.environ.get("TWIN_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real test data folder; skips the test with a clear message when it is absent."""
    path = shared_data_dir()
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
