"""Parapet rule of the material re-merge: a flat roof ringed by a parapet is a whole building,
not a level of the taller block of the same material beside it."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.segmentation.instances import label_instances
from pipeline.segmentation.labels import part_interior
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts
from pipeline.segmentation.roofs import parapet_rims, roof_forms

NATIVE = 0.1  # working grid, m
GSD = 0.25  # model grid, m
SHAPE = (56, 104)  # model pixels: 14 m x 26 m
GREY = (120.0, 118.0, 112.0)  # one roof material for every part


def _scene(left_z, right_z, parapet_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Two 10 m x 11 m parts wall to wall on the working grid (west: x 2-13 m, east: x 13-24
    m, y 2-12 m), heights as functions of x (m east of the window's edge); ``parapet_m``: the
    west part is ringed by a 0.35 m wide parapet that tall. Returns the working-grid and
    the model-grid nDSM (the model grid averages, as the stage's resampling does)."""
    h, w = round(SHAPE[0] * GSD / NATIVE), round(SHAPE[1] * GSD / NATIVE)
    x = (np.arange(w, dtype=np.float32) + 0.5) * NATIVE
    y = (np.arange(h, dtype=np.float32) + 0.5) * NATIVE
    xx, yy = np.meshgrid(x, y)
    west = (xx >= 2) & (xx < 13) & (yy >= 2) & (yy < 12)
    east = (xx >= 13) & (xx < 24) & (yy >= 2) & (yy < 12)
    ndsm = np.zeros((h, w), np.float32)
    ndsm[west], ndsm[east] = left_z(xx[west]), right_z(xx[east])
    if parapet_m:
        inner = (xx >= 2.35) & (xx < 12.65) & (yy >= 2.35) & (yy < 11.65)
        ndsm[west & ~inner] += parapet_m
    model = cv2.resize(ndsm, SHAPE[::-1], interpolation=cv2.INTER_AREA)
    return ndsm, model


def _layers(model: np.ndarray) -> dict[str, np.ndarray]:
    rgb = np.full((3, *model.shape), 90.0, np.float32)
    rgb[:, model > 2.0] = np.array(GREY, np.float32)[:, None]
    return {"ndsm": model, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}


def _parts(model: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    mask = model > 2.0 if mask is None else mask
    lab, _ = label_instances(mask, GSD, interior=mask, ndsm=model, step_m=0.5)
    assert len(np.unique(lab[lab > 0])) == 2  # the nDSM step cut them
    return lab


def _merge(
    native: np.ndarray, model: np.ndarray, params: SegmentParams, mask: np.ndarray | None = None
) -> np.ndarray:
    lab = _parts(model, mask)
    return merge_building_parts(lab, _layers(model), params, GSD, native_ndsm=native)


WEST, EAST = (28, 30), (28, 74)  # model pixels inside each part


def test_a_parapeted_flat_roof_beside_a_taller_block_is_its_own_building() -> None:
    """904 b95 / b96: a 9 m flat roof with a 0.6 m parapet against a 15 m block of the same
    grey membrane; their colours alone merge them."""
    native, model = _scene(lambda x: 9.0 + 0 * x, lambda x: 15.0 + 0 * x, parapet_m=0.6)
    lab = _parts(model)
    interior = part_interior(lab)
    rim, roof = parapet_rims(lab, native, interior, GSD)
    w, e = lab[WEST], lab[EAST]
    assert rim[w] >= 0.5 and abs(rim[e]) < 0.05  # the parapet is read from the working grid
    assert np.allclose([roof[w], roof[e]], [9.0, 15.0], atol=0.05)
    out = _merge(native, model, SegmentParams())
    assert out[WEST] != out[EAST]
    off = _merge(native, model, SegmentParams(merge_parapet_m=None))
    assert off[WEST] == off[EAST]  # the material re-merge as before


def test_levels_without_parapets_on_sloping_ground_stay_one_building() -> None:
    """902 b76: the levels of one multi-level building over ground falling 0.15 m/m
    eastwards (the nDSM rises 0.15 m/m westwards on both). The lower level's ring lies on
    three sides only (its fourth is the shared wall); its uphill side must not read as a
    parapet, so each part's plane is taken out first."""
    native, model = _scene(lambda x: 6.0 + 0.15 * (13.0 - x), lambda x: 12.0 + 0.15 * (24.0 - x))
    lab = _parts(model)
    interior = part_interior(lab)
    flat_rim, _ = parapet_rims(lab, native, interior, GSD)
    _, tilt = roof_forms(lab, model, GSD, 0.25, interior=interior)
    rim, _ = parapet_rims(lab, native, interior, GSD, tilt)
    w = lab[WEST]
    assert flat_rim[w] >= 0.25  # without the plane: a false parapet
    assert abs(rim[w]) < 0.1
    out = _merge(native, model, SegmentParams())
    assert out[WEST] == out[EAST] > 0


def test_a_small_step_within_one_parapeted_roof_merges() -> None:
    """A parapeted flat roof cut in two at a 1 m step (below merge_parapet_step_m 1.5 m)."""
    native, model = _scene(lambda x: 9.0 + 0 * x, lambda x: 10.0 + 0 * x, parapet_m=0.6)
    assert (
        _merge(native, model, SegmentParams())[WEST] == _merge(native, model, SegmentParams())[EAST]
    )
    apart = SegmentParams(merge_parapet_step_m=0.5)
    assert _merge(native, model, apart)[WEST] != _merge(native, model, apart)[EAST]


def test_a_tree_crown_beside_a_level_is_not_its_parapet() -> None:
    """1304 b76: a 7 m crown over the west and north edges of a 4 m level. The gates took
    the crown out of the building mask, but its fringe overhangs the level's outline by
    0.6 m; the ring reads the crown there. Only the outline against open ground counts, so
    the level still joins its 12 m block."""
    native, model = _scene(lambda x: 4.0 + 0 * x, lambda x: 12.0 + 0 * x)
    mask = model > 2.0
    x = (np.arange(native.shape[1]) + 0.5) * NATIVE
    y = (np.arange(native.shape[0]) + 0.5) * NATIVE
    xx, yy = np.meshgrid(x, y)
    native[((xx < 3.6) & (yy < 13)) | ((yy < 3.6) & (xx < 13))] = 7.0
    rows, cols = (np.indices(SHAPE) + 0.5) * GSD
    mask &= ~(((cols < 3.0) & (rows < 13)) | ((rows < 3.0) & (cols < 13)))
    model = cv2.resize(native, SHAPE[::-1], interpolation=cv2.INTER_AREA)
    lab = _parts(model, mask)
    rim, _ = parapet_rims(lab, native, part_interior(lab), GSD)
    assert abs(rim[lab[WEST]]) < 0.1
    out = _merge(native, model, SegmentParams(), mask)
    assert out[WEST] == out[EAST] > 0
