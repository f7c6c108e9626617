"""Instance separation: nDSM-step splits, re-merge by roof material, the fused gates."""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.cleanup import drop_nonplanar
from pipeline.segmentation.colour import chroma_edges, split_on_colour_edges
from pipeline.segmentation.fusion import model_grid_gates
from pipeline.segmentation.instances import label_instances
from pipeline.segmentation.labels import touching_pairs
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.remerge import merge_building_parts, merge_same_material
from pipeline.segmentation.roofs import roof_forms

GSD = 0.25


def _block(heights: tuple[float, float], colours: tuple[tuple, tuple]) -> dict[str, np.ndarray]:
    """Two 10 m x 12 m parts side by side (wall-to-wall), 2 m of ground around them."""
    h, w = 56, 104  # 14 m x 26 m
    ndsm = np.zeros((h, w), np.float32)
    rgb = np.full((3, h, w), 90.0, np.float32)
    for k, (z, c) in enumerate(zip(heights, colours, strict=True)):
        cs = slice(8 + 44 * k, 52 + 44 * k)
        ndsm[8:48, cs] = z
        rgb[:, 8:48, cs] = np.array(c, np.float32)[:, None, None]
    return {"ndsm": ndsm, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}


def _instances(layers: dict[str, np.ndarray], params: SegmentParams) -> np.ndarray:
    mask = layers["ndsm"] > 2.0
    step = params.split_step_m
    lab, levels = label_instances(mask, GSD, interior=mask, ndsm=layers["ndsm"], step_m=step)
    return merge_building_parts(lab, layers, params, levels=levels)


def _n(labels: np.ndarray) -> int:
    return len(np.unique(labels[labels > 0]))


def test_terraced_pair_with_a_step_and_other_roof_is_split() -> None:
    layers = _block((6.0, 9.0), ((150, 60, 50), (70, 80, 120)))  # red tiles | blue slate
    lab = _instances(layers, SegmentParams())
    assert _n(lab) == 2
    # the split runs along the wall: every pixel of each part has one label
    assert len(np.unique(lab[8:48, 10:50])) == 1 and len(np.unique(lab[8:48, 54:94])) == 1


def test_multi_level_roof_of_one_material_stays_one_building() -> None:
    # lower level in shadow: darker, same chromaticity (grey-green membrane)
    layers = _block((6.0, 12.0), ((70, 80, 60), (140, 160, 120)))
    assert _n(_instances(layers, SegmentParams())) == 1


def test_without_step_split_the_pair_stays_merged() -> None:
    layers = _block((6.0, 9.0), ((150, 60, 50), (70, 80, 120)))
    assert _n(_instances(layers, SegmentParams(split_step_m=None))) == 1


def test_without_imagery_parts_are_not_remerged() -> None:
    layers = _block((6.0, 12.0), ((70, 80, 60), (140, 160, 120)))
    lidar = {"ndsm": layers["ndsm"]}
    assert _n(_instances(lidar, SegmentParams())) == 2


def test_merge_same_material_uses_sunlit_pixels() -> None:
    labels = np.zeros((10, 20), np.int32)
    labels[:, :10], labels[:, 10:] = 1, 2
    rgb = np.empty((3, 10, 20), np.float32)
    rgb[:, :, :10] = np.array([120, 100, 80])[:, None, None]
    rgb[:, :, 10:] = np.array([180, 150, 120])[:, None, None]  # same chroma, brighter
    rgb[:, :3, :10] = np.array([30, 30, 60])[:, None, None]  # bluish shadow on part 1
    assert _n(merge_same_material(labels, rgb, 0.02)) == 1
    rgb[:, :, 10:] = np.array([120, 150, 180])[:, None, None]  # another material
    assert _n(merge_same_material(labels, rgb, 0.02)) == 2


def test_touching_pairs() -> None:
    labels = np.array([[1, 1, 2], [3, 0, 2], [3, 3, 0]], np.int32)
    assert touching_pairs(labels).tolist() == [[1, 2], [1, 3]]


def test_fused_mode_keeps_green_roofs_rule_does_not() -> None:
    h = 40
    layers = {
        "ndsm": np.full((h, h), 20.0, np.float32),
        "red": np.full((h, h), 77.0, np.float32),
        "green": np.full((h, h), 132.0, np.float32),  # a green roof: excess green 0.35
        "blue": np.full((h, h), 84.0, np.float32),
    }
    params = SegmentParams(roughness_max_m=None)
    assert model_grid_gates(layers, params, rule=False) is None
    g = model_grid_gates(layers, params, rule=True)
    assert g is not None and float(g.max()) < 0.5
    g = model_grid_gates(layers, params.model_copy(update={"exg_in_fused": True}), rule=False)
    assert g is not None and float(g.max()) < 0.5


COLOUR_SPLIT = SegmentParams(split_chroma_step=0.08)


def test_terraced_pair_of_one_height_is_cut_on_the_colour_edge() -> None:
    # no step: only the roof colour tells the neighbours apart
    layers = _block((6.0, 6.0), ((150, 60, 50), (70, 80, 120)))
    assert _n(_instances(layers, SegmentParams())) == 1
    mask = layers["ndsm"] > 2.0
    lab, _ = label_instances(mask, GSD, interior=mask)
    lab = merge_building_parts(lab, layers, COLOUR_SPLIT, gsd_m=GSD)
    assert _n(lab) == 2
    assert len(np.unique(lab[8:48, 10:50])) == 1 and len(np.unique(lab[8:48, 54:94])) == 1
    assert lab[20, 20] != lab[20, 80]


def test_colour_split_ignores_shadows_and_rooftop_units() -> None:
    layers = _block((6.0, 6.0), ((150, 60, 50), (150, 60, 50)))
    rgb = np.stack([layers[c] for c in ("red", "green", "blue")])
    # a cast shadow (38 % light, bluish sky tint) over a third of the roof, and a grey unit
    rgb[:, 8:48, 8:40] *= 0.38 * np.array([0.92, 0.97, 1.08], np.float32)[:, None, None]
    rgb[:, 20:28, 60:68] = 190.0
    layers.update(red=rgb[0], green=rgb[1], blue=rgb[2])
    assert chroma_edges(rgb, 0.08)[20:28, 58:70].any()  # the unit's outline is an edge
    assert not chroma_edges(rgb, 0.08)[12:44, 36:44].any()  # the shadow's is not
    mask = layers["ndsm"] > 2.0
    lab = split_on_colour_edges(mask.astype(np.int32), rgb, GSD, 0.08, 15.0)
    assert _n(lab) == 1


def test_colour_split_never_joins_two_labels() -> None:
    labels = np.zeros((40, 80), np.int32)
    labels[5:35, 5:40], labels[5:35, 40:75] = 1, 2
    rgb = np.full((3, 40, 80), 120.0, np.float32)
    rgb[:, 5:35, 25:60] = np.array([60, 90, 160], np.float32)[:, None, None]
    out = split_on_colour_edges(labels, rgb, GSD, 0.08, 15.0)
    for lab in (1, 2):
        assert len(np.unique(out[labels == lab])) == 2  # each cut at its colour edge
    assert not np.intersect1d(out[labels == 1], out[labels == 2]).size


def test_a_gable_never_remerges_with_a_flat_block_of_its_colour() -> None:
    # a 9 m flat block against a gable (eaves 4 m, ridge 7 m along the row): one material
    layers = _block((9.0, 4.0), ((120, 118, 112), (120, 118, 112)))
    nd = layers["ndsm"]
    rows = np.arange(nd.shape[0], dtype=np.float32)
    ridge = 4.0 + 3.0 * (1.0 - np.abs(rows - 27.5) / 20.0)  # 40 px deep: 0.6 m/m slopes
    nd[8:48, 52:96] = ridge[8:48, None]
    mask = nd > 2.0
    lab, _ = label_instances(mask, GSD, interior=mask, ndsm=nd, step_m=0.5)
    assert _n(lab) >= 2
    assert roof_forms(lab, nd, GSD, 0.25)[0][[lab[28, 20], lab[20, 70]]].tolist() == [0, 1]
    assert _n(merge_building_parts(lab, layers, SegmentParams(merge_pitch_slope=None))) == 1
    out = merge_building_parts(lab, layers, SegmentParams(), gsd_m=GSD)
    assert out[28, 20] != out[20, 70]
    # the level parts of a multi-level block (both flat) still merge
    flat = _block((9.0, 4.0), ((120, 118, 112), (120, 118, 112)))
    m2 = flat["ndsm"] > 2.0
    lab2, _ = label_instances(m2, GSD, interior=m2, ndsm=flat["ndsm"], step_m=0.5)
    assert _n(merge_building_parts(lab2, flat, SegmentParams(), gsd_m=GSD)) == 1


def test_planar_roof_test_drops_a_crown_and_keeps_roofs() -> None:
    # three instances: a flat roof, a 40-degree pitched roof (its ridge and edges rough) and a
    # crown whose first returns scatter by 0.3-0.8 m everywhere
    rng = np.random.default_rng(0)
    labels = np.zeros((40, 120), np.int32)
    labels[5:35, 5:35], labels[5:35, 45:75], labels[5:35, 85:115] = 1, 2, 3
    residual = np.full(labels.shape, np.nan, np.float32)
    residual[labels == 1] = rng.uniform(0.01, 0.04, (labels == 1).sum())
    pitched = rng.uniform(0.01, 0.04, (30, 30)).astype(np.float32)
    pitched[:, 14:16] = 0.4  # the ridge
    pitched[:3], pitched[-3:], pitched[:, :3], pitched[:, -3:] = 1.0, 1.0, 1.0, 1.0  # edges
    residual[5:35, 45:75] = pitched
    residual[labels == 3] = rng.uniform(0.3, 0.8, (labels == 3).sum())
    out = drop_nonplanar(labels, residual, 0.05, 0.02)
    assert sorted(np.unique(out)) == [0, 1, 2]
    assert (out[labels == 2] == 2).all()  # kept whole, edges included
    # a few planar cells in the crown (a branch-free gap) are not enough: 1 % < 2 %
    residual[8, 90:99] = 0.02
    assert 3 not in drop_nonplanar(labels, residual, 0.05, 0.02)
    # without residuals (no lidar there) nothing is judged
    assert (drop_nonplanar(labels, np.full(labels.shape, np.nan), 0.05, 0.02) == labels).all()


def test_a_tower_without_its_own_seed_is_not_shared_out_between_its_neighbours() -> None:
    """704 b8 of the cross-check seeds: a 15 m tower between a 3.5 m level of its building
    and a 4 m neighbour. The model's interior class holds only a rooftop box on the tower
    (too small to seed), so the seeds on either side grew over the wall into the tower and
    cut it where their fronts met; its height then went to the wrong building."""
    h, w = 40, 120  # 10 m x 30 m at 0.25 m
    ndsm = np.zeros((h, w), np.float32)
    ndsm[8:32, 4:48] = 3.5  # the building's low level, 11 m
    ndsm[8:32, 48:66] = 15.0  # its tower, 4.5 m x 6 m = 27 m2
    ndsm[8:32, 66:116] = 4.0  # the neighbour, wall to wall
    mask = ndsm > 2.0
    interior = np.zeros_like(mask)
    interior[10:30, 6:46] = True
    interior[10:30, 68:114] = True
    interior[18:22, 55:59] = True  # the rooftop box: 1 m2, below the 3.75 m2 seed minimum
    lab, levels = label_instances(mask, GSD, interior=interior, ndsm=ndsm, step_m=0.5)
    tower = lab[8:32, 49:65]  # inside its walls
    assert len(np.unique(tower)) == 1 and tower[0, 0] > 0
    parts = {int(lab[20, 20]), int(lab[20, 56]), int(lab[20, 90])}
    assert len(parts) == 3  # low level, tower, neighbour: the re-merge decides on the tower
    assert levels is None or not levels.any()  # divided before: no way back to one side
    grey = np.full((3, h, w), 120.0, np.float32)
    for (c0, c1), colour in zip(
        ((4, 48), (48, 66), (66, 116)),
        ((140, 160, 120), (150, 90, 80), (90, 100, 160)),
        strict=True,
    ):
        grey[:, 8:32, c0:c1] = np.array(colour, np.float32)[:, None, None]
    layers = {"ndsm": ndsm, "red": grey[0], "green": grey[1], "blue": grey[2]}
    assert _n(merge_building_parts(lab, layers, SegmentParams(), GSD, levels)) == 3
    # without the step split the seeds still cut the tower in two, as before
    lab_plain, _ = label_instances(mask, GSD, interior=interior)
    assert len(np.unique(lab_plain[8:32, 49:65])) == 2


def test_a_low_level_against_its_building_only_goes_back_to_it() -> None:
    """702 b31: the low level of a multi-level building, without a seed, under a tree crown
    (its colour is not its building's). It touches no other building: the seeds grown across
    its wall gave it whole to its building, and so does the re-merge when the material test
    leaves it alone."""
    h, w = 56, 72
    ndsm = np.zeros((h, w), np.float32)
    ndsm[8:48, 8:48] = 15.0  # the building, 10 m x 10 m
    ndsm[8:48, 48:60] = 3.5  # its low level, 3 m x 10 m, along one wall
    rgb = np.full((3, h, w), 90.0, np.float32)
    rgb[:, 8:48, 8:48] = np.array([140.0, 160.0, 120.0])[:, None, None]
    rgb[:, 8:48, 48:60] = np.array([60.0, 50.0, 70.0])[:, None, None]
    layers = {"ndsm": ndsm, "red": rgb[0], "green": rgb[1], "blue": rgb[2]}
    mask = ndsm > 2.0
    interior = np.zeros_like(mask)
    interior[10:46, 10:46] = True
    lab, levels = label_instances(mask, GSD, interior=interior, ndsm=ndsm, step_m=0.5)
    assert levels is not None and levels[20, 54] and not levels[20, 20]
    assert lab[20, 54] != lab[20, 20]  # a part of its own first
    params = SegmentParams()
    assert _n(merge_building_parts(lab, layers, params, GSD, levels)) == 1
    assert _n(merge_building_parts(lab, layers, params, GSD)) == 2  # the colours differ
