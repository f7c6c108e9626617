"""Accuracy on real data (issue 3 targets): Montpellier vs IGN rasters, Delft vs BGT."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.pointcloud.accuracy import delft_accuracy, montpellier_accuracy

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


def test_montpellier_dsm_dtm_against_ign_reference(shared_data: Path) -> None:
    result = montpellier_accuracy(shared_data / "montpellier", baselines=False)
    dsm, dtm = result["dsm"], result["dtm"]
    assert dsm["cells"] > 9900 and dtm["cells"] > 9900
    assert dsm["median_m"] <= 0.10 and dsm["p90_m"] <= 1.5, dsm
    assert dtm["median_m"] <= 0.05 and dtm["p95_m"] <= 0.3, dtm


def test_delft_ndsm_and_ground_under_footprints(shared_data: Path) -> None:
    result = delft_accuracy(shared_data / "delft")
    ndsm, ground = result["ndsm"], result["ground"]
    assert ndsm["footprints_over_20m2"] > 100
    assert ndsm["fraction_ndsm_over_2m"] >= 0.95, ndsm
    assert ground["fraction_within_0.3m"] >= 0.90, ground
