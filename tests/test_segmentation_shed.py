"""Roof-form rule of the material re-merge: a shed (one tilted plane) is not a flat level."""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.instances import label_instances
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts
from pipeline.segmentation.roofs import roof_forms

GSD = 0.25
GREY = (120.0, 118.0, 112.0)  # one roof material for every part


def _layers(ndsm: np.ndarray) -> dict[str, np.ndarray]:
    rgb = np.full((3, *ndsm.shape), 90.0, np.float32)
    rgb[:, ndsm > 2.0] = np.array(GREY, np.float32)[:, None]
    return {"ndsm": ndsm, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}


def _pair(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two 10 m x 11 m parts wall to wall (rows 8:48, columns 8:52 | 52:96), 2 m of ground."""
    ndsm = np.zeros((56, 104), np.float32)
    ndsm[8:48, 8:52], ndsm[8:48, 52:96] = left, right
    return ndsm


def _n(labels: np.ndarray) -> int:
    return len(np.unique(labels[labels > 0]))


def _segment_labels(ndsm: np.ndarray) -> np.ndarray:
    mask = ndsm > 2.0
    step = SegmentParams().split_step_m
    lab, _ = label_instances(mask, GSD, interior=mask, ndsm=ndsm, step_m=step)
    assert _n(lab) == 2  # the nDSM step cut them
    return lab


def _segment(ndsm: np.ndarray, params: SegmentParams) -> np.ndarray:
    return merge_building_parts(_segment_labels(ndsm), _layers(ndsm), params, gsd_m=GSD)


ROWS = np.arange(40, dtype=np.float32)[:, None] * GSD  # metres down the parts
COLS = np.arange(88, dtype=np.float32)[None, :] * GSD


def test_a_shed_against_a_flat_level_of_its_material_stays_apart() -> None:
    # a 9 m flat block against a shed rising 0.15 m/m (8.5 degrees) from 4 m to 5.5 m
    shed = np.broadcast_to(4.0 + 0.15 * ROWS, (40, 44))
    ndsm = _pair(np.full((40, 44), 9.0), shed)
    form, tilt = roof_forms(_segment_labels(ndsm), ndsm, GSD, 0.25)
    assert form[1:].tolist() == [0, 0]  # both "flat" for the pitch rule: only the tilt differs
    assert np.allclose(sorted(np.hypot(*tilt[1:].T)), [0.0, 0.15], atol=0.01)
    out = _segment(ndsm, SegmentParams())
    assert _n(out) == 2 and out[28, 20] != out[28, 80]
    assert _n(_segment(ndsm, SegmentParams(merge_tilt_max=None))) == 1  # the old rule


def test_flat_levels_of_one_building_merge_on_sloping_terrain() -> None:
    # levels at 6 m and 12 m; the DTM falls 0.08 m/m eastwards under the building, so both
    # levels tilt alike in the nDSM (the difference of their tilts is ~0)
    ndsm = _pair(np.full((40, 44), 6.0), np.full((40, 44), 12.0))
    ndsm[8:48, 8:96] += 0.08 * COLS
    assert _n(_segment(ndsm, SegmentParams())) == 1


def test_a_gable_cut_in_two_remerges() -> None:
    # ridge along the rows (eaves 4 m, ridge 7 m, 0.6 m/m), cut in two across the ridge (a
    # colour-edge cut) and, separately, along it (two single planes tilted opposite ways)
    rows = np.arange(40, dtype=np.float32)[:, None]
    gable = np.broadcast_to(4.0 + 3.0 * (1.0 - np.abs(rows - 19.5) / 20.0), (40, 88))
    ndsm = np.zeros((56, 104), np.float32)
    ndsm[8:48, 8:96] = gable
    layers = _layers(ndsm)
    across = np.zeros(ndsm.shape, np.int32)
    across[8:48, 8:52], across[8:48, 52:96] = 1, 2
    along = np.zeros(ndsm.shape, np.int32)
    along[8:28, 8:96], along[28:48, 8:96] = 1, 2
    for lab in (across, along):
        assert roof_forms(lab, ndsm, GSD, 0.25)[0][1:].tolist() == [1, 1]
        assert _n(merge_building_parts(lab, layers, SegmentParams(), gsd_m=GSD)) == 1
