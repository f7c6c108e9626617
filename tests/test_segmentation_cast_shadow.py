"""Cast-shadow rule of the material re-merge: a lower level in the shadow of a higher one."""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.colour import shadow_tint, sunlit_chroma
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts
from pipeline.segmentation.roofs import roof_forms

GSD = 0.25
ROOF = np.array([150.0, 140.0, 120.0], np.float32)  # one material for every part
SKY = np.array([0.90, 0.97, 1.10], np.float32)  # the test's own sky: shade is bluish
SHADE = 0.38  # share of the light in shadow


def _scene(low_z: float = 6.0, high_z: float = 12.0, low_roof=ROOF):
    """A high level (cols 8:52) wall to wall with a level wholly in its shadow (cols 52:96),
    and three flat roofs elsewhere, each half in shadow (the survey's shadow samples)."""
    rng = np.random.default_rng(0)
    h, w = 120, 200
    ndsm = np.zeros((h, w), np.float32)
    labels = np.zeros((h, w), np.int32)
    rgb = np.full((3, h, w), 90.0, np.float32)
    shadow = np.zeros((h, w), bool)
    ndsm[8:48, 8:52], labels[8:48, 8:52] = high_z, 1
    ndsm[8:48, 52:96], labels[8:48, 52:96] = low_z, 2
    shadow[8:48, 52:96] = True
    rgb[:, 8:48, 8:52] = ROOF[:, None, None]
    rgb[:, 8:48, 52:96] = np.asarray(low_roof, np.float32)[:, None, None]
    for k, c0 in enumerate((8, 64, 120)):
        ndsm[64:104, c0 : c0 + 44], labels[64:104, c0 : c0 + 44] = 5.0, 3 + k
        rgb[:, 64:104, c0 : c0 + 44] = ROOF[:, None, None]
        shadow[64:104, c0 : c0 + 22] = True
    rgb[:, shadow] *= (SHADE * SKY)[:, None]
    rgb += rng.normal(0.0, 1.0, rgb.shape).astype(np.float32)
    layers = {"ndsm": ndsm, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}
    return labels, layers


def _n(labels: np.ndarray) -> int:
    return len(np.unique(labels[labels > 0]))


def _pair_merged(labels: np.ndarray) -> bool:
    return labels[28, 30] == labels[28, 70]


def test_the_tint_is_estimated_from_the_survey() -> None:
    labels, layers = _scene()
    rgb = np.stack([layers[c] for c in ("red", "green", "blue")])
    form, _ = roof_forms(labels, layers["ndsm"], GSD, 0.25, tilt=False)
    tint, b90 = shadow_tint(labels, rgb, form)
    assert tint is not None
    expect = [np.log(SKY[0] / SKY[1]), np.log(SKY[2] / SKY[1])]
    assert np.allclose(tint, expect, atol=0.01)
    assert b90[2] < 0.45 * b90[1]
    # without a correction the shadowed level is another "material"
    f = sunlit_chroma(labels, rgb)
    assert np.linalg.norm(f[1] - f[2]) > SegmentParams().merge_chroma_max


def test_a_level_in_the_shadow_of_a_higher_one_remerges() -> None:
    labels, layers = _scene()
    out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
    assert _pair_merged(out) and _n(out) == 4
    off = merge_building_parts(labels, layers, SegmentParams(merge_shadow_ratio=None), gsd_m=GSD)
    assert not _pair_merged(off)


def test_a_dark_part_higher_than_its_neighbour_is_not_in_its_shadow() -> None:
    labels, layers = _scene(low_z=14.0)  # the dark part is the higher one
    out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
    assert not _pair_merged(out)


def test_another_material_in_shadow_stays_apart() -> None:
    labels, layers = _scene(low_roof=(170.0, 125.0, 110.0))  # a redder roof
    out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
    assert not _pair_merged(out)


def test_too_few_flat_roofs_for_a_tint_leave_the_rule_off() -> None:
    labels, layers = _scene()
    keep = labels <= 2  # only the pair: no shadow samples elsewhere
    labels = np.where(keep, labels, 0)
    out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
    assert not _pair_merged(out)
