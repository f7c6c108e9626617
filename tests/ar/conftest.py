"""Fixtures shared by the AR tests: the hand-made twin of ``ar_twin_factory``, built once.

Tests read it only; a test that damages files copies the twin into its own ``tmp_path`` first.
"""

from __future__ import annotations

import pytest
from ar.ar_twin_factory import build_twin

from pipeline.ar.twin import Twin


@pytest.fixture(scope="session")
def out(tmp_path_factory):
    """OUT folder (twin/, rasters/dtm.tif, manifest.json) of the hand-made twin."""
    return build_twin(tmp_path_factory.mktemp("artwin"))


@pytest.fixture(scope="session")
def twin(out):
    return Twin.open(out)
