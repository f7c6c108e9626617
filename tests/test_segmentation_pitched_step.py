"""Pitched-step rule of the material re-merge: two pitched roofs of one tile colour with a wall
between them are two buildings; the parts of one continuous pitched roof stay one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.config import load_workflow
from pipeline.errors import WorkflowError
from pipeline.segmentation.instances import label_instances
from pipeline.segmentation.labels import touching_pairs
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts, merge_same_material
from pipeline.segmentation.roofs import edge_steps

GSD = 0.25  # model grid, m
SHAPE = (56, 104)  # model pixels: 14 m x 26 m
TILE = (150.0, 80.0, 60.0)  # one roof colour for every part
WEST, EAST = (28, 30), (28, 74)  # model pixels inside each part


def _gables(west_eave: float, east_eave: float, pitch: float = 0.6) -> np.ndarray:
    """Two 11 m x 10 m gable roofs wall to wall (west: x 2-13 m, east: x 13-24 m, y 2-12 m),
    ridges running east-west along y = 7 m, ``pitch`` m/m; model-grid nDSM (m)."""
    rows, cols = (np.indices(SHAPE) + 0.5) * GSD
    ndsm = np.zeros(SHAPE, np.float32)
    inside = (rows >= 2) & (rows < 12)
    rise = pitch * (5.0 - np.abs(rows - 7.0))
    west, east = inside & (cols >= 2) & (cols < 13), inside & (cols >= 13) & (cols < 24)
    ndsm[west], ndsm[east] = (west_eave + rise)[west], (east_eave + rise)[east]
    return ndsm


def _layers(ndsm: np.ndarray) -> dict[str, np.ndarray]:
    rgb = np.full((3, *ndsm.shape), 90.0, np.float32)
    rgb[:, ndsm > 2.0] = np.array(TILE, np.float32)[:, None]
    return {"ndsm": ndsm, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}


def _merge(labels: np.ndarray, ndsm: np.ndarray, params: SegmentParams) -> np.ndarray:
    return merge_building_parts(labels, _layers(ndsm), params, GSD)


def test_two_gables_of_one_colour_with_a_wall_between_are_two_buildings() -> None:
    """904 b99 / b100: roofs of one tile colour, eaves 9.7 m and 12.4 m; the step split cut
    them and the material test merged them again."""
    ndsm = _gables(9.7, 12.4)
    mask = ndsm > 2.0
    lab, _ = label_instances(mask, GSD, interior=mask, ndsm=ndsm, step_m=0.5)
    assert lab[WEST] != lab[EAST] and len(np.unique(lab[lab > 0])) == 2
    step = edge_steps(lab, ndsm, touching_pairs(lab))
    assert np.allclose(step, 2.7, atol=0.05)  # the wall; the roofs' slopes cancel
    out = _merge(lab, ndsm, SegmentParams())
    assert out[WEST] != out[EAST]
    off = _merge(lab, ndsm, SegmentParams(merge_pitched_step_m=None))
    assert off[WEST] == off[EAST]  # the material re-merge as before


def test_one_gable_cut_along_its_slope_stays_one_building() -> None:
    """One gable cut into two parts across the slope (as a colour edge may cut it, parallel
    to the ridge and off it): the roof is continuous, so the parts differ across the cut only
    by the slope between the two bands (0.6 m/m x 0.75 m)."""
    ndsm = _gables(9.7, 9.7)
    rows, _ = (np.indices(SHAPE) + 0.5) * GSD
    lab = np.where(ndsm > 2.0, np.where(rows < 4.5, 1, 2), 0).astype(np.int32)
    step = edge_steps(lab, ndsm, touching_pairs(lab))
    assert np.allclose(step, 0.45, atol=0.05)
    out = _merge(lab, ndsm, SegmentParams())
    assert out[WEST] == out[3 * 4, 30] > 0


def test_a_lower_wall_merges_and_a_stricter_step_parts() -> None:
    """Eaves 1 m apart (below merge_pitched_step_m 2.5 m) merge; at 0.5 m they part."""
    ndsm = _gables(9.0, 10.0)
    mask = ndsm > 2.0
    lab, _ = label_instances(mask, GSD, interior=mask, ndsm=ndsm, step_m=0.5)
    assert _merge(lab, ndsm, SegmentParams())[WEST] == _merge(lab, ndsm, SegmentParams())[EAST]
    strict = SegmentParams(merge_pitched_step_m=0.5)
    assert _merge(lab, ndsm, strict)[WEST] != _merge(lab, ndsm, strict)[EAST]


def test_parts_without_a_band_merge_as_before() -> None:
    """Parts touching by a single pixel row have no pixels 2 px from each other on one side:
    no step is measured (NaN), and the pair is judged by material alone, even across a wall."""
    lab = np.zeros((20, 20), np.int32)
    lab[2:18, 2:10], lab[2:18, 10:11] = 1, 2
    ndsm = np.where(lab == 1, 5.0, np.where(lab == 2, 15.0, 0.0)).astype(np.float32)
    step = edge_steps(lab, ndsm, touching_pairs(lab))
    assert np.isnan(step).all()
    rgb = np.broadcast_to(np.array(TILE, np.float32)[:, None, None], (3, *lab.shape))
    pitched = np.array([-1, 1, 1])
    out = merge_same_material(lab, rgb, 0.02, pitched, pitched_step=(ndsm, 2.5))
    assert out[5, 5] == out[5, 10] > 0


def test_a_step_of_zero_or_less_is_refused_naming_the_key(tmp_path: Path) -> None:
    """A step of 0 would part every two touching pitched roofs (each step is >= 0): a
    workflow asking for it gets an error naming the file and the key, not a silent split."""
    wf = tmp_path / "wf.yaml"
    wf.write_text(
        "inputs: {dsm: d.tif, dtm: t.tif}\nstages:\n  segment: {merge_pitched_step_m: 0}\n"
    )
    with pytest.raises(WorkflowError) as err:
        load_workflow(wf)
    assert f"{wf}: stages.segment.merge_pitched_step_m: Input should be greater than 0" in str(
        err.value
    )
