"""Re-merging the split parts of one building (:func:`merge_building_parts`, needs imagery).

The step split (:mod:`pipeline.segmentation.instances`) cuts multi-level roofs at their level
changes, so touching parts of one roof material (same sunlit chromaticity,
:func:`merge_same_material`) merge again, unless one is pitched and the other flat, or both
flat but tilted differently (a shed against a flat level; ``roofs.roof_forms``: one roof,
one form). With imagery, instances are first cut along roof-colour edges
(``colour.split_on_colour_edges``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.segmentation.colour import shadow_tint, split_on_colour_edges, sunlit_chroma
from pipeline.segmentation.labels import (
    boundary_edges,
    mean_by_label,
    merge_pairs,
    part_interior,
    touching_pairs,
)
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.roofs import edge_steps, parapet_rims, ridge_pairs, roof_forms

_RGB = ("red", "green", "blue")  # the imagery layers the colour split and re-merges read


def _chroma_distance(
    f: np.ndarray,
    pairs: np.ndarray,
    pitched: np.ndarray | None,
    shadow: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None,
) -> np.ndarray:
    """Per touching pair, the distance of the parts' sunlit chromaticities ``f`` (n, 3); for
    a flat part in the cast shadow of its flat neighbour, the smaller of that and the
    distance once the shadow's tint is removed (see :func:`merge_same_material`)."""
    a, b = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(f[a] - f[b], axis=1)
    if shadow is None or pitched is None:
        return dist
    tint, bright, z, ratio_max = shadow
    a_dark = bright[a] < bright[b]
    lo, hi = np.where(a_dark, a, b), np.where(a_dark, b, a)
    cast = (pitched[lo] == 0) & (pitched[hi] == 0)
    cast &= (bright[lo] < ratio_max * bright[hi]) & (z[lo] < z[hi])
    if cast.any():
        lit = f[lo[cast]] * np.exp(-np.array([tint[0], 0.0, tint[1]]))
        lit /= np.maximum(lit.sum(1, keepdims=True), 1e-9)
        d_lit = np.linalg.norm(lit - f[hi[cast]], axis=1)
        dist[cast] = np.minimum(dist[cast], d_lit)
    return dist


def merge_same_material(
    labels: np.ndarray,
    rgb: np.ndarray,
    chroma_max: float,
    pitched: np.ndarray | None = None,
    tilt: np.ndarray | None = None,
    tilt_max: float | None = None,
    shadow: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None,
    ridge: tuple[np.ndarray, float, float, float] | None = None,
    units: tuple[np.ndarray, float] | None = None,
    rims: tuple[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], float, float] | None = None,
    pitched_step: tuple[np.ndarray, float] | None = None,
) -> np.ndarray:
    """Merge touching instances whose roofs have the same chromaticity.

    The level parts of one multi-level building share the roof material but differ in
    brightness (lower levels lie in the shadow of higher ones, and shading changes with
    slope); terraced neighbours are separate roofs, usually of another material. The mean
    chromaticity ``(r, g, b) / (r + g + b)`` is nearly invariant to shading, so parts whose
    chromaticities differ by less than ``chroma_max`` (Euclidean, 0..1 units; 0.02 chosen on
    validation seeds 1902-1903) are one building. ``rgb`` is (3, H, W), 0-255, NaN = nodata.

    ``pitched``: optional (n,) per label, the form from :func:`roof_forms`; a pitched part never
    merges with a flat one (one roof, one form: a flat block against a gable is another
    building), unknown (-1) merges with either.

    ``tilt``, ``tilt_max``: optional (n, 2) tilts from :func:`roof_forms` (needs ``pitched``)
    and a length, m/m; two flat (not pitched) parts merge only when their tilts differ by less
    than ``tilt_max``: a shed (one plane of 6-15 degrees) against a flat level is another
    building, the levels of one multi-level building are parallel. The terrain slope under
    both parts (in the nDSM) cancels in the difference.

    ``shadow``: optional ``(tint, bright, z, ratio_max)`` (needs ``pitched``): ``tint`` the
    (2,) log-chromaticity shift of deep shadow in this survey (:func:`shadow_tint`), ``bright``
    and ``z`` (n,) per label (90th percentile brightness, mean nDSM height, m). Of two flat
    parts, the darker one lies in the cast shadow of the other when its ``bright`` is less than
    ``ratio_max`` times the other's and it is lower: the lower level of a multi-level building
    behind a higher one, lit by the sky only. Its chromaticity is compared after removing the
    shadow's tint (the smaller of the two distances counts).

    ``ridge``: optional ``(ndsm, slope_min, cos_max, step_m)`` (needs ``pitched`` and
    ``tilt``): two planes of one gable or hip roof (:func:`ridge_pairs`) merge whatever their
    colours.

    ``units``: optional ``(ndsm, step_m)``: pixels more than ``step_m`` above their part's
    median nDSM stand on the roof (rooftop units, stair houses, often white) and are left out
    of its chromaticity.

    ``rims``: optional ``(measure, rim_min, step_m)`` (needs ``pitched``): ``measure(keep)``
    gives per label the parapet ring's height and the roof height (:func:`parapet_rims`, m),
    for the labels flagged in the bool (n,) ``keep`` (only flat parts about to merge are
    measured). Two flat parts at levels ``step_m`` or more apart, one of them ringed by a
    parapet of ``rim_min`` or more, are two buildings of one material: a parapet marks the
    edge of a whole roof, and the levels of one multi-level building have none.

    ``pitched_step``: optional ``(ndsm, step_m)`` (needs ``pitched``): two pitched parts whose
    roofs step by ``step_m`` (m) or more across their shared edge (:func:`edge_steps`) are two
    buildings of one material: one pitched roof (its planes, its wings) is continuous, with no
    wall inside it. Ridge pairs keep their own step test.
    """
    if int(labels.max()) < 2:
        return labels
    pairs = touching_pairs(labels)
    if not len(pairs):
        return labels
    f = sunlit_chroma(labels, rgb, units)
    same = _chroma_distance(f, pairs, pitched, shadow) < chroma_max
    if pitched is not None:
        same &= _one_form(pairs, pitched)
        if tilt is not None and tilt_max is not None:
            same &= ~_tilted_apart(pairs, pitched, tilt, tilt_max)
        if pitched_step is not None:
            same &= ~_stepped_apart(labels, pairs, pitched, same, pitched_step)
        if ridge is not None and tilt is not None:
            same |= _ridge_planes(labels, pairs, pitched, tilt, ridge)
        if rims is not None:
            same &= ~_parapet_apart(pairs, pitched, same, rims, len(f))
    return merge_pairs(labels, pairs[same])


def _one_form(pairs: np.ndarray, pitched: np.ndarray) -> np.ndarray:
    """bool per touching pair: both parts have one roof form (``pitched`` from
    :func:`roof_forms`), or either form is unknown (-1)."""
    a, b = pairs[:, 0], pairs[:, 1]
    return (pitched[a] == pitched[b]) | (pitched[a] < 0) | (pitched[b] < 0)


def _tilted_apart(
    pairs: np.ndarray, pitched: np.ndarray, tilt: np.ndarray, tilt_max: float
) -> np.ndarray:
    """bool per touching pair: two flat parts whose (n, 2) tilts (m/m) differ by ``tilt_max``
    or more: a shed against a flat level, not two parallel levels of one building."""
    a, b = pairs[:, 0], pairs[:, 1]
    flat = (pitched[a] == 0) & (pitched[b] == 0)
    # NaN tilt (no interior) compares False: never splits a pair
    return flat & (np.linalg.norm(tilt[a] - tilt[b], axis=1) >= tilt_max)


def _stepped_apart(
    labels: np.ndarray,
    pairs: np.ndarray,
    pitched: np.ndarray,
    same: np.ndarray,
    pitched_step: tuple[np.ndarray, float],
) -> np.ndarray:
    """bool per touching pair: two pitched parts about to merge (``same``) whose roofs step by
    ``step_m`` (m) or more across their shared edge (:func:`edge_steps` on ``ndsm``, m): a
    wall between two buildings, which one pitched roof does not have."""
    ndsm, step_m = pitched_step
    a, b = pairs[:, 0], pairs[:, 1]
    check = same & (pitched[a] == 1) & (pitched[b] == 1)
    if not check.any():
        return np.zeros(len(pairs), bool)
    step = np.zeros(len(pairs))  # edge_steps reads bands along the edges: only where needed
    step[check] = edge_steps(labels, ndsm, pairs[check])
    return check & (step >= step_m)  # NaN: no band to compare, merge as before


def _ridge_planes(
    labels: np.ndarray,
    pairs: np.ndarray,
    pitched: np.ndarray,
    tilt: np.ndarray,
    ridge: tuple[np.ndarray, float, float, float],
) -> np.ndarray:
    """bool per touching pair: the two planes of one gable or hip roof (:func:`ridge_pairs`
    with ``ridge = (ndsm, slope_min, cos_max, step_m)``), which merge whatever their colours."""
    ndsm, slope_min, cos_max, step_m = ridge
    return ridge_pairs(
        labels,
        pairs,
        ndsm,
        pitched,
        tilt,
        slope_min=slope_min,
        cos_max=cos_max,
        step_m=step_m,
    )


def _parapet_apart(
    pairs: np.ndarray,
    pitched: np.ndarray,
    same: np.ndarray,
    rims: tuple[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], float, float],
    n: int,
) -> np.ndarray:
    """bool per touching pair: two flat parts about to merge (``same``) whose roofs lie
    ``step_m`` (m) or more apart, either ringed by a parapet of ``rim_min`` (m) or more
    (``rims = (measure, rim_min, step_m)``, see :func:`merge_same_material`; ``n`` labels)."""
    measure, rim_min, step_m = rims
    a, b = pairs[:, 0], pairs[:, 1]
    check = same & (pitched[a] == 0) & (pitched[b] == 0)
    if not check.any():
        return np.zeros(len(pairs), bool)
    keep = np.zeros(n, bool)  # measuring rings is costly: only the parts of these pairs
    keep[a[check]] = keep[b[check]] = True
    rim, roof = measure(keep)
    ringed = (rim[a] >= rim_min) | (rim[b] >= rim_min)  # NaN: no ring, no parapet
    return check & (np.abs(roof[a] - roof[b]) >= step_m) & ringed


def merge_wrapped(labels: np.ndarray, share_min: float) -> np.ndarray:
    """Merge every part with the neighbour that holds at least ``share_min`` of its outline.

    A part wrapped on three sides or more by one other part lies on that building's roof (a
    stair house, lift room or penthouse level, whatever its material) or is an inner wing of
    it: a separate building shares at most a wall or two with a neighbour. Outline lengths
    count pixel edges; the window's border counts as background.
    """
    if int(labels.max()) < 2:
        return labels
    a, b, count, _ = boundary_edges(labels)
    outline = np.bincount(a, weights=count, minlength=int(labels.max()) + 1)
    wrapped = (a > 0) & (b > 0) & (count >= share_min * outline[a])
    if not wrapped.any():
        return labels
    return merge_pairs(labels, np.stack([a[wrapped], b[wrapped]], 1))


def merge_lone_levels(labels: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Merge every part made of ``levels`` pixels only that touches exactly one other part
    into it.

    ``levels`` (:func:`label_instances`): roof levels that no seed reached within
    them and that seeds growing across their walls gave to one seed. A level the
    material re-merge left on its own (in the shade of a tree or of its higher level, its
    colours say little) and that stands against one part only goes back to that part, as it
    did before levels became parts of their own."""
    n = int(labels.max()) + 1
    if n < 3:
        return labels
    total = np.bincount(labels.ravel(), minlength=n)
    inside = np.bincount(labels[levels], minlength=n)
    lone = (inside == total) & (total > 0)
    lone[0] = False
    if not lone.any():
        return labels
    a, b, _, _ = boundary_edges(labels)
    keep = lone[a] & (b > 0)
    a, b = a[keep], b[keep]
    one = np.bincount(a, minlength=n) == 1  # (a, b) pairs are unique: one neighbour
    pick = one[a]
    if not pick.any():
        return labels
    return merge_pairs(labels, np.stack([a[pick], b[pick]], 1))


def merge_similar_neighbours(
    labels: np.ndarray, colour: np.ndarray, max_distance: float
) -> np.ndarray:
    """Merge touching instances whose mean colours differ by less than ``max_distance``.

    ``colour`` is (C, H, W) (e.g. red, green, blue 0-255, NaN = nodata). Adjacency is
    4-neighbour; merging is transitive (union-find on the label pairs).
    """
    return _merge_close(labels, lambda lab: mean_by_label(lab, colour), max_distance)


def _merge_close(
    labels: np.ndarray, features: Callable[[np.ndarray], np.ndarray], max_distance: float
) -> np.ndarray:
    """Merge touching instances whose per-label feature vectors (``features(labels)``, one row
    per label) are closer than ``max_distance`` (Euclidean)."""
    if int(labels.max()) < 2:
        return labels
    pairs = touching_pairs(labels)
    if not len(pairs):
        return labels
    f = features(labels)
    d = np.linalg.norm(f[pairs[:, 0]] - f[pairs[:, 1]], axis=1)
    return merge_pairs(labels, pairs[d < max_distance])


def merge_building_parts(
    labels: np.ndarray,
    layers: dict[str, np.ndarray],
    params: SegmentParams,
    gsd_m: float | None = None,
    levels: np.ndarray | None = None,
    native_ndsm: np.ndarray | None = None,
) -> np.ndarray:
    """Cut instances on roof-colour edges, then re-merge split parts of one building by roof
    material (needs red, green, blue).

    ``split_chroma_step`` (:func:`split_on_colour_edges`, needs ``gsd_m``: metres per pixel of
    ``labels``) first, then ``merge_chroma_max`` with ``merge_pitch_slope``,
    ``merge_tilt_max``, ``merge_shadow_ratio`` and ``merge_pitched_step_m``
    (:func:`merge_same_material`, :func:`roof_forms`, :func:`shadow_tint`, :func:`edge_steps`;
    need ``layers["ndsm"]`` and ``gsd_m``), then
    ``merge_wrapped_share`` (:func:`merge_wrapped`), then ``merge_colour_max``
    (:func:`merge_similar_neighbours`), then, with ``levels`` (from
    :func:`label_instances`), :func:`merge_lone_levels`; without imagery the labels
    are returned unchanged. ``native_ndsm``: the nDSM on the (finer) grid ``labels`` were
    resampled from, for ``merge_parapet_m`` (:func:`parapet_rims`).
    """
    if not all(c in layers for c in _RGB):
        return labels
    rgb = np.stack([layers[c] for c in _RGB])
    if params.split_chroma_step is not None and gsd_m is not None:
        labels = split_on_colour_edges(
            labels, rgb, gsd_m, params.split_chroma_step, params.min_area_m2
        )
    if params.merge_chroma_max is not None:
        cues = _MaterialCues.of(labels, layers, rgb, params, gsd_m, native_ndsm)
        # looked up in the module at call time: bench/remerge_probe.py wraps it
        labels = merge_same_material(
            labels,
            rgb,
            params.merge_chroma_max,
            cues.pitched,
            cues.tilt,
            params.merge_tilt_max,
            cues.shadow,
            cues.ridge,
            cues.units,
            cues.rims,
            cues.pitched_step,
        )
    if params.merge_wrapped_share is not None:
        labels = merge_wrapped(labels, params.merge_wrapped_share)
    if params.merge_colour_max is not None:
        labels = merge_similar_neighbours(labels, rgb, params.merge_colour_max)
    if levels is not None:
        labels = merge_lone_levels(labels, levels)
    return labels


@dataclass(frozen=True)
class _RoofForms:
    """The parts' roof forms (:func:`roof_forms`), and the interiors they were read from."""

    pitched: np.ndarray  # (n,) per label: 1 pitched, 0 flat, -1 unknown
    tilt: np.ndarray | None  # (n, 2) per label, m/m; None without merge_tilt_max
    interior: np.ndarray  # bool (H, W), part_interior of the labels

    @classmethod
    def of(
        cls,
        labels: np.ndarray,
        layers: dict[str, np.ndarray],
        params: SegmentParams,
        gsd_m: float | None,
    ) -> _RoofForms | None:
        """The forms, or None without ``merge_pitch_slope``, ``gsd_m`` (m/px) or an nDSM."""
        if params.merge_pitch_slope is None or gsd_m is None or "ndsm" not in layers:
            return None
        interior = part_interior(labels)  # both tests read the parts' interiors
        pitched, tilt = roof_forms(
            labels,
            layers["ndsm"],
            gsd_m,
            params.merge_pitch_slope,
            tilt=params.merge_tilt_max is not None,
            interior=interior,
        )
        return cls(pitched, tilt, interior)


@dataclass(frozen=True)
class _ParapetMeasure:
    """``measure(keep)`` of :func:`merge_same_material`'s ``rims``: :func:`parapet_rims` of
    the parts on the native nDSM grid (m), for the labels flagged in ``keep``."""

    labels: np.ndarray
    native_ndsm: np.ndarray  # metres, the grid ``labels`` were resampled from
    interior: np.ndarray
    gsd_m: float  # metres per pixel of ``labels``
    tilt: np.ndarray | None

    def __call__(self, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return parapet_rims(
            self.labels, self.native_ndsm, self.interior, self.gsd_m, self.tilt, keep=keep
        )


@dataclass(frozen=True)
class _MaterialCues:
    """:func:`merge_same_material`'s optional arguments as :func:`merge_building_parts`
    derives them from ``params`` and the layers; None: that test is off."""

    pitched: np.ndarray | None = None
    tilt: np.ndarray | None = None
    shadow: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None
    ridge: tuple[np.ndarray, float, float, float] | None = None
    units: tuple[np.ndarray, float] | None = None
    rims: tuple[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], float, float] | None = None
    pitched_step: tuple[np.ndarray, float] | None = None

    @classmethod
    def of(
        cls,
        labels: np.ndarray,
        layers: dict[str, np.ndarray],
        rgb: np.ndarray,
        params: SegmentParams,
        gsd_m: float | None,
        native_ndsm: np.ndarray | None,
    ) -> _MaterialCues:
        units = _rooftop_units(layers, params)
        forms = _RoofForms.of(labels, layers, params, gsd_m)
        if forms is None:  # every other test compares the parts' forms
            return cls(units=units)
        return cls(
            pitched=forms.pitched,
            tilt=forms.tilt,
            shadow=_cast_shadow(labels, layers, rgb, params, forms),
            ridge=_ridge_test(layers, params),
            units=units,
            rims=_parapet_test(labels, layers, params, gsd_m, native_ndsm, forms),
            pitched_step=_pitched_step_test(layers, params),
        )


def _cast_shadow(
    labels: np.ndarray,
    layers: dict[str, np.ndarray],
    rgb: np.ndarray,
    params: SegmentParams,
    forms: _RoofForms,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """``shadow`` of :func:`merge_same_material`: the survey's shadow tint, per label the 90th
    percentile brightness and mean nDSM height (m), and ``merge_shadow_ratio``; None when off
    or when the flat parts give no tint (:func:`shadow_tint`)."""
    if params.merge_shadow_ratio is None:
        return None
    tint, b90 = shadow_tint(labels, rgb, forms.pitched, interior=forms.interior)
    if tint is None:
        return None
    z_mean = mean_by_label(labels, np.asarray(layers["ndsm"])[None])[:, 0]
    return (tint, b90, z_mean, params.merge_shadow_ratio)


def _rooftop_units(
    layers: dict[str, np.ndarray], params: SegmentParams
) -> tuple[np.ndarray, float] | None:
    """``units`` of :func:`merge_same_material`: the nDSM (m) and ``split_step_m``, so that
    rooftop structures are not taken for the roof's material; None without either."""
    if "ndsm" in layers and params.split_step_m is not None:
        return (layers["ndsm"], params.split_step_m)
    return None


def _ridge_test(
    layers: dict[str, np.ndarray], params: SegmentParams
) -> tuple[np.ndarray, float, float, float] | None:
    """``ridge`` of :func:`merge_same_material`: the nDSM (m), ``merge_pitch_slope``,
    ``merge_ridge_cos`` and ``split_step_m``; None without the latter two."""
    if None in (params.merge_ridge_cos, params.split_step_m):
        return None
    slope = params.merge_pitch_slope
    return (layers["ndsm"], slope, params.merge_ridge_cos, params.split_step_m)


def _parapet_test(
    labels: np.ndarray,
    layers: dict[str, np.ndarray],
    params: SegmentParams,
    gsd_m: float | None,
    native_ndsm: np.ndarray | None,
    forms: _RoofForms,
) -> tuple[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], float, float] | None:
    """``rims`` of :func:`merge_same_material`: the parapet measure on ``native_ndsm`` (the
    model grid's nDSM without it, m), ``merge_parapet_m`` and ``merge_parapet_step_m``; None
    without ``merge_parapet_m`` or ``gsd_m``."""
    if params.merge_parapet_m is None or gsd_m is None:
        return None
    z_native = layers["ndsm"] if native_ndsm is None else native_ndsm
    measure = _ParapetMeasure(labels, z_native, forms.interior, gsd_m, forms.tilt)
    return (measure, params.merge_parapet_m, params.merge_parapet_step_m)


def _pitched_step_test(
    layers: dict[str, np.ndarray], params: SegmentParams
) -> tuple[np.ndarray, float] | None:
    """``pitched_step`` of :func:`merge_same_material`: the nDSM (m) and
    ``merge_pitched_step_m``; None without the latter."""
    if params.merge_pitched_step_m is None:
        return None
    return (layers["ndsm"], params.merge_pitched_step_m)
