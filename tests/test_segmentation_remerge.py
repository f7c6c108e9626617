"""Re-merge of split roof parts: rooftop units, wrapped parts, the two planes of a gable."""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.colour import sunlit_chroma
from pipeline.segmentation.labels import boundary_edges, touching_pairs
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts, merge_same_material, merge_wrapped
from pipeline.segmentation.roofs import ridge_pairs, roof_forms

GSD = 0.25
GREEN = np.array([95.0, 140.0, 100.0], np.float32)
GREY = np.array([140.0, 138.0, 135.0], np.float32)
WHITE = np.array([235.0, 235.0, 235.0], np.float32)


def _layers(rgb: np.ndarray, ndsm: np.ndarray, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    # roof texture: 8 per channel, the spread of the samples' flat roofs on the model grid
    rgb = rgb + rng.normal(0.0, 8.0, rgb.shape).astype(np.float32)
    return {"ndsm": ndsm, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}


def _two_levels(unit: bool, low_roof: np.ndarray = GREEN):
    """A higher level (label 1, 9 m) wall to wall with a lower one (label 2, 6 m), whose
    western quarter lies in the higher level's cast shadow; the lower level optionally
    carries a white rooftop unit, 1.5 m tall, on 12 % of its area (the samples' parts with a
    unit: 9-16 % of the sunlit pixels white, 35-54 % of all pixels below the mean brightness)."""
    h, w = 80, 140
    labels = np.zeros((h, w), np.int32)
    ndsm = np.zeros((h, w), np.float32)
    rgb = np.full((3, h, w), 90.0, np.float32)
    labels[10:70, 10:70], ndsm[10:70, 10:70] = 1, 9.0
    labels[10:70, 70:130], ndsm[10:70, 70:130] = 2, 6.0
    rgb[:, 10:70, 10:70] = GREEN[:, None, None]
    rgb[:, 10:70, 70:130] = np.asarray(low_roof)[:, None, None]
    sky = np.array([0.90, 0.97, 1.10], np.float32)[:, None, None]
    rgb[:, 10:70, 70:85] *= 0.38 * sky
    if unit:  # 21 x 21 of 60 x 60 px
        rgb[:, 30:51, 95:116] = WHITE[:, None, None]
        ndsm[30:51, 95:116] = 7.5
    return labels, _layers(rgb, ndsm)


def _rgb(layers: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([layers[c] for c in ("red", "green", "blue")])


def test_a_rooftop_unit_does_not_change_the_roof_material() -> None:
    labels, layers = _two_levels(unit=True)
    f = sunlit_chroma(labels, _rgb(layers))
    assert np.abs(f[1] - GREEN / GREEN.sum()).max() < 0.004
    # the unit's white is a minority of the part: the same material as the unit-free level
    assert np.linalg.norm(f[2] - f[1]) < SegmentParams().merge_chroma_max
    params = SegmentParams(merge_wrapped_share=None)  # the material test alone
    out = merge_building_parts(labels, layers, params, gsd_m=GSD)
    assert out[40, 40] == out[40, 80] > 0


def test_levels_of_two_materials_stay_apart_with_or_without_a_unit() -> None:
    for unit in (False, True):
        labels, layers = _two_levels(unit=unit, low_roof=GREY)
        out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
        assert out[40, 40] != out[40, 80]


def test_boundary_edges_count_pixel_edges_and_the_window_border() -> None:
    labels = np.zeros((4, 6), np.int32)
    labels[:, :3], labels[1:3, 3:5] = 1, 2
    a, b, count, _ = boundary_edges(labels)
    edges = {(int(i), int(j)): int(c) for i, j, c in zip(a, b, count, strict=True)}
    assert edges[(1, 2)] == edges[(2, 1)] == 2
    assert edges[(1, 0)] == 4 + 3 + 3 + 2  # window border on three sides, background east
    assert edges[(2, 0)] == 2 + 2 + 2  # north, south, east


def _wrapped_scene() -> np.ndarray:
    """Roof 1 wrapping part 2 on three sides (its north side on background), neighbour 3
    sharing roof 1's east wall, and part 4 at the window border wrapped on two sides."""
    labels = np.zeros((60, 100), np.int32)
    labels[10:50, 10:50] = 1
    labels[10:25, 20:35] = 2  # north edge on the roof's outline: background there
    labels[10:50, 50:80] = 3
    labels[0:10, 0:10] = 4
    labels[0:10, 10:20] = 1
    labels[10:20, 0:10] = 1
    return labels


def test_a_part_wrapped_on_three_sides_joins_its_roof() -> None:
    labels = _wrapped_scene()
    out = merge_wrapped(labels, 0.7)
    assert out[15, 25] == out[30, 30]  # part 2 is on roof 1
    assert out[30, 60] != out[30, 30]  # a wall shared with a neighbour is not a wrap
    assert out[5, 5] != out[30, 30]  # the window border counts as background
    assert (merge_wrapped(labels, 1.01) == labels).all()


def _gable(ridge_step_m: float = 0.0, valley: bool = False):
    """Two roof planes (labels 1 and 2, 40 x 24 px each, slope 0.6 m/m) meeting along a
    north-south line at col 34: a ridge, or a valley with ``valley``; the east plane is the
    shaded one (a bluish tint, 40 % of the light)."""
    h, w = 60, 80
    labels = np.zeros((h, w), np.int32)
    labels[10:50, 10:34], labels[10:50, 34:58] = 1, 2
    cols = np.arange(w, dtype=np.float32)
    dist = np.abs(cols - 33.5) * GSD  # metres from the ridge line
    z = (3.0 + 0.6 * dist) if valley else (10.0 - 0.6 * dist)
    ndsm = np.where(labels > 0, z[None, :], 0.0).astype(np.float32)
    ndsm[labels == 2] += ridge_step_m
    rgb = np.full((3, h, w), 90.0, np.float32)
    red_tile = np.array([190.0, 90.0, 70.0], np.float32)
    rgb[:, labels == 1] = red_tile[:, None]
    rgb[:, labels == 2] = (0.4 * red_tile * np.array([0.85, 1.0, 1.3], np.float32))[:, None]
    return labels, _layers(rgb, ndsm)


def _ridge(labels: np.ndarray, ndsm: np.ndarray) -> bool:
    pitched, tilt = roof_forms(labels, ndsm, GSD, 0.25)
    pairs = touching_pairs(labels)
    ridge = ridge_pairs(
        labels, pairs, ndsm, pitched, tilt, slope_min=0.25, cos_max=-0.7, step_m=0.5
    )
    return bool(ridge[0])


def test_the_sunlit_and_the_shaded_plane_of_a_gable_are_one_roof() -> None:
    labels, layers = _gable()
    assert _ridge(labels, layers["ndsm"])
    out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
    assert out[30, 20] == out[30, 45] > 0
    off = merge_building_parts(labels, layers, SegmentParams(merge_ridge_cos=None), gsd_m=GSD)
    assert off[30, 20] != off[30, 45]  # their colours alone keep them apart


def test_a_valley_or_a_step_between_two_pitched_roofs_is_two_buildings() -> None:
    for kw in ({"valley": True}, {"ridge_step_m": 1.2}):
        labels, layers = _gable(**kw)
        assert not _ridge(labels, layers["ndsm"]), kw
        out = merge_building_parts(labels, layers, SegmentParams(), gsd_m=GSD)
        assert out[30, 20] != out[30, 45], kw


def test_a_large_rooftop_unit_does_not_hide_the_roof_material() -> None:
    """703 b29 / 603 b2: a level whose brightest pixels are mostly a white rooftop unit has a
    white "sunlit" median; its own roof is the material of the level beside it. Pixels more
    than split_step_m above their part's median nDSM stand on the roof and are left out."""
    labels = np.zeros((48, 88), np.int32)
    labels[4:44, 4:44] = 1  # the upper level, 10 m x 10 m
    labels[4:44, 44:84] = 2  # its lower level, same membrane
    ndsm = np.where(labels == 1, 9.0, np.where(labels == 2, 5.0, 0.0)).astype(np.float32)
    rgb = np.full((3, 48, 88), 90.0, np.float32)
    rgb[:, labels > 0] = np.array([120.0, 140.0, 110.0])[:, None]
    rgb[:, 10:36, 10:30] = 232.0  # a white unit, 5 m x 6.5 m: a third of the level
    ndsm[10:36, 10:30] = 11.0
    assert len(np.unique(merge_same_material(labels, rgb, 0.02))) == 3  # 0, 1, 2: apart
    merged = merge_same_material(labels, rgb, 0.02, units=(ndsm, 0.5))
    assert len(np.unique(merged)) == 2 and merged[20, 20] == merged[20, 60]
