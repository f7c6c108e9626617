"""Classify every detection and every record from their overlaps (vectorised).

Classes (see docs/crosscheck.md):

- ``merged``: a detection with >= 2 records each lying mostly (``contain_ratio``) inside it,
  or one such record and others that lie partly (``min_overlap_ratio``) inside it and overlap
  no other detection; those records are ``merged`` too (several records covered by one
  detection).
- ``split``: a record with >= 2 detections each lying mostly inside it and each covering at
  least ``fragment_ratio`` of it; those detections (and any smaller ones inside it) are
  ``split`` too (one record covered by several detections).
- 1:1 pairs (mutual best IoU among what is left, over significant overlaps):
  ``matched`` (IoU >= threshold, own displacement < ``offset_min_m``), ``offset`` (own
  displacement >= ``offset_min_m``, the outlines agree once shifted by it, and the shift
  removes at least ``offset_explained_ratio`` of the disagreement 1 - IoU; a detection that
  overlaps other records passes this without its parts inside them too), or
  ``changed`` (overlapping but the outlines disagree even once shifted).
- ``extended``: a 1:1 detection (``matched`` or ``changed``) with at least
  ``extended_ratio`` of its area (and ``extended_min_m2``) outside its record: it holds a
  building or an extension the register lacks, joined to the recorded building (by the
  segmentation or in reality); its record is ``matched`` when it lies mostly inside it.
- ``part``: a detection left over that lies mostly inside a record of a 1:1 pair or of a
  merged group (a piece of that building: an annex, a rooftop structure or a segmentation
  fragment, not a building the register lacks).
- a record left over that lies mostly inside a detection of another record's group (e.g.
  a piece of a split record) is ``merged`` with it: covered by one detection together
  with another record.
- ``new``: a detection left without a record; ``missing``: a record left without a
  detection and inside coverage; ``out_of_coverage``: such a record mostly outside coverage.

Inputs are in the working CRS (metres), records with the drift already removed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.crosscheck.drift import centroids, significant
from pipeline.crosscheck.matching import Overlaps, mutual_best, pair_iou, translate_each
from pipeline.crosscheck.params import CrosscheckParams


@dataclass(frozen=True)
class Classification:
    """Per detection and per record: class, primary partner, IoU and own offset.

    ``*_partner`` is the index of the partner with the largest intersection (-1: none);
    ``pairs`` are the (det, rec, inter_m2) links that define the classes (all groups).
    Offsets are record minus detection centroid, metres, NaN outside 1:1 pairs.
    ``det_unrecorded``: an ``extended`` detection's part outside every record, else None.
    """

    det_class: np.ndarray
    det_partner: np.ndarray
    det_iou: np.ndarray
    rec_class: np.ndarray
    rec_partner: np.ndarray
    rec_iou: np.ndarray
    det_offset_e: np.ndarray
    det_offset_n: np.ndarray
    rec_offset_e: np.ndarray
    rec_offset_n: np.ndarray
    link_det: np.ndarray
    link_rec: np.ndarray
    link_inter_m2: np.ndarray
    det_unrecorded: np.ndarray


def outside_records(
    detections: np.ndarray, records: np.ndarray, ov: Overlaps, buffer_m: float
) -> np.ndarray:
    """Per detection, its part outside every record it overlaps (``ov``), each record grown
    by ``buffer_m`` (working CRS, metres; records with the drift removed)."""
    out = np.asarray(detections, dtype=object).copy()
    if not len(ov):
        return out
    order = np.argsort(ov.det, kind="stable")
    d, r = ov.det[order], ov.rec[order]
    start = np.searchsorted(d, d)
    rank = np.arange(len(d)) - start
    grown = shapely.buffer(records[r], buffer_m)
    # loop over the position within a detection's overlaps (a handful), not over detections
    for k in range(int(rank.max()) + 1):
        at = rank == k
        out[d[at]] = shapely.difference(out[d[at]], grown[at])
    return out


def _offset_test(
    detections: np.ndarray,
    records: np.ndarray,
    params: CrosscheckParams,
    iou: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per 1:1 pair (element-wise), whether the record is displaced against its detection,
    and the record's own displacement (record minus detection centroid, (k, 2) metres).

    The displacement must be at least ``offset_min_m`` long, the outlines must agree once the
    record is shifted back by it, and the shift must explain the disagreement, not just nudge
    it: a detection missing a corner moves its centroid too, but shifting the record removes
    little of 1 - IoU. ``iou``: the pairs' IoU when already known.
    """
    own = centroids(records) - centroids(detections)
    dist = np.hypot(own[:, 0], own[:, 1])
    back = translate_each(records, -own[:, 0], -own[:, 1])
    iou_shifted = pair_iou(detections, back)
    if iou is None:
        iou = pair_iou(detections, records)
    explained = (1.0 - iou_shifted) <= (1.0 - params.offset_explained_ratio) * (1.0 - iou)
    shifted = (dist >= params.offset_min_m) & (iou_shifted >= params.iou_threshold) & explained
    return shifted, own


def _bleeding(ov: Overlaps, one: Overlaps, pairs: np.ndarray, n_det: int) -> Overlaps:
    """The overlaps of the detections of 1:1 ``pairs`` (indices into ``one``) with records
    other than their own partner."""
    partner = np.full(n_det, -1, np.int64)
    partner[one.det[pairs]] = one.rec[pairs]
    return ov.subset((partner[ov.det] >= 0) & (ov.rec != partner[ov.det]))


def _partner_by_largest(
    own: np.ndarray, other: np.ndarray, inter: np.ndarray, n: int
) -> np.ndarray:
    out = np.full(n, -1, np.int64)
    if len(own):
        order = np.lexsort((-inter, own))
        first = np.ones(len(order), bool)
        first[1:] = own[order][1:] != own[order][:-1]
        out[own[order][first]] = other[order][first]
    return out


def _group_iou(
    own: np.ndarray, inter: np.ndarray, other_area: np.ndarray, own_area: np.ndarray, n: int
) -> np.ndarray:
    """IoU of a footprint with the union of its partners (partners assumed disjoint)."""
    s_inter = np.bincount(own, weights=inter, minlength=n)
    s_other = np.bincount(own, weights=other_area, minlength=n)
    union = own_area + s_other - s_inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, s_inter / union, np.nan)


@dataclass
class _Classes:
    """The classes as they are assigned, step by step, and what each step has taken."""

    det: np.ndarray
    rec: np.ndarray
    taken_d: np.ndarray
    taken_r: np.ndarray

    @classmethod
    def empty(cls, n_det: int, n_rec: int) -> _Classes:
        return cls(
            np.full(n_det, "new", dtype=object),
            np.full(n_rec, "missing", dtype=object),
            np.zeros(n_det, bool),
            np.zeros(n_rec, bool),
        )

    def group(self, name: str, det: np.ndarray, rec: np.ndarray) -> None:
        """Give detections ``det`` and records ``rec`` (indices or masks) the class ``name``
        and take them out of the later steps."""
        self.det[det] = name
        self.rec[rec] = name
        self.taken_d[det] = True
        self.taken_r[rec] = True


def _merged(sig: Overlaps, classes: _Classes, params: CrosscheckParams) -> np.ndarray:
    """Detections holding >= 2 records: ``merged`` on both sides. Returns the group edges
    (mask over ``sig``)."""
    n_det, n_rec = len(classes.det), len(classes.rec)
    # records mostly inside one detection, >= 2 of them
    rec_inside = sig.rec_ratio >= params.contain_ratio
    # ... and a record that no other detection overlaps, partly inside a detection that
    # holds another record: the segmentation missed part of the building (or joined part of
    # it to a neighbour); it is no demolition candidate
    anchored = np.bincount(sig.det[rec_inside], minlength=n_det) >= 1
    lone = np.bincount(sig.rec, minlength=n_rec) == 1
    rec_partly = (sig.rec_ratio >= params.min_overlap_ratio) & lone[sig.rec] & anchored[sig.det]
    member = rec_inside | rec_partly
    merged_det = np.bincount(sig.det[member], minlength=n_det) >= 2
    e_merged = member & merged_det[sig.det]
    classes.group("merged", merged_det, sig.rec[e_merged])
    return e_merged


def _split(
    sig: Overlaps, a_rec: np.ndarray, classes: _Classes, params: CrosscheckParams
) -> np.ndarray:
    """Records holding >= 2 detections (among what is left): ``split`` on both sides.
    Returns the group edges (mask over ``sig``)."""
    # a sliver of a roof cut off by the segmentation is no second building: the pieces that
    # count must each cover ``fragment_ratio`` of the record
    det_inside = (
        (sig.det_ratio >= params.contain_ratio)
        & ~classes.taken_d[sig.det]
        & ~classes.taken_r[sig.rec]
    )
    piece = det_inside & (sig.inter_m2 >= params.fragment_ratio * a_rec[sig.rec])
    split_rec = np.bincount(sig.rec[piece], minlength=len(classes.rec)) >= 2
    e_split = det_inside & split_rec[sig.rec]
    classes.group("split", sig.det[e_split], split_rec)
    return e_split


def _pair_classes(
    detections: np.ndarray,
    records: np.ndarray,
    ov: Overlaps,
    one: Overlaps,
    params: CrosscheckParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Per 1:1 pair: ``offset``, ``matched`` or ``changed``, and the record's own
    displacement ((k, 2) metres, record minus detection centroid)."""
    is_offset, own = _offset_test(detections[one.det], records[one.rec], params, one.iou)
    # a detection that bled into a touching neighbour's record moved its centroid towards it
    # and looks shifted: the shift must hold for the detection without that bleed too
    cand = np.flatnonzero(is_offset)
    others = _bleeding(ov, one, cand, len(detections))
    bled = cand[np.isin(one.det[cand], others.det)]
    if len(bled):
        own_part = outside_records(detections, records, others, 0.0)[one.det[bled]]
        is_offset[bled] = _offset_test(own_part, records[one.rec[bled]], params)[0]
    is_matched = ~is_offset & (one.iou >= params.iou_threshold)
    cls = np.where(is_offset, "offset", np.where(is_matched, "matched", "changed"))
    return cls, own


def _extended(
    detections: np.ndarray,
    records: np.ndarray,
    ov: Overlaps,
    one: Overlaps,
    cls: np.ndarray,
    a_det: np.ndarray,
    params: CrosscheckParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Per 1:1 pair, whether its detection is ``extended``, and per detection the part
    outside every record of the extended ones (None elsewhere)."""
    ext = np.zeros(len(one), bool)
    det_unrecorded = np.full(len(detections), None, dtype=object)
    if params.extended_ratio is None:
        return ext, det_unrecorded
    # the part outside its own record bounds the part outside every record: only pairs
    # where it is large enough need the geometry
    rough = a_det[one.det] - one.inter_m2
    cand = np.flatnonzero(
        (cls != "offset")
        & (rough >= params.extended_ratio * a_det[one.det])
        & (rough >= params.extended_min_m2)
    )
    det_c = one.det[cand]
    # the part no record covers: the rest may lie in another record (a register merge)
    near = ov.subset(np.isin(ov.det, det_c))
    parts = outside_records(detections, records, near, params.extended_buffer_m)[det_c]
    outside = shapely.area(parts)
    keep = (outside >= params.extended_ratio * a_det[det_c]) & (outside >= params.extended_min_m2)
    ext[cand] = keep
    det_unrecorded[det_c[keep]] = parts[keep]
    return ext, det_unrecorded


def _leftovers(
    sig: Overlaps, covered: np.ndarray, classes: _Classes, params: CrosscheckParams
) -> tuple[np.ndarray, np.ndarray]:
    """``part`` detections, held records (``merged``) and ``out_of_coverage`` records among
    what the groups and pairs left. Returns the part and held edges (masks over ``sig``)."""
    # parts: detections left over that lie mostly inside a record another detection already
    # accounts for (1:1 or merged): pieces of that building, not unrecorded buildings
    found = np.isin(classes.rec, ("matched", "offset", "changed", "merged"))
    e_part = (
        (sig.det_ratio >= params.contain_ratio) & (classes.det[sig.det] == "new") & found[sig.rec]
    )
    classes.det[sig.det[e_part]] = "part"
    # a record left over that lies mostly inside a detection of another record's group (a
    # piece of a split record, say) is covered by that detection with the other record:
    # merged, not a demolition candidate
    e_held = (
        (classes.rec[sig.rec] == "missing")
        & (sig.rec_ratio >= params.contain_ratio)
        & (classes.det[sig.det] != "new")
    )
    classes.rec[sig.rec[e_held]] = "merged"
    # records left alone: judged only when mostly inside coverage
    alone = classes.rec == "missing"
    classes.rec[alone & (covered < params.min_coverage_ratio)] = "out_of_coverage"
    return e_part, e_held


def _per_footprint(values: np.ndarray, at: np.ndarray, n: int) -> np.ndarray:
    out = np.full(n, np.nan)
    out[at] = values
    return out


def classify(
    detections: np.ndarray,
    records: np.ndarray,
    ov: Overlaps,
    covered: np.ndarray,
    params: CrosscheckParams,
) -> Classification:
    """Classes of detections and records from their overlaps.

    Parameters
    ----------
    detections, records:
        Footprints in the working CRS (metres); records with the drift removed.
    ov:
        Their overlaps (:func:`pipeline.crosscheck.matching.overlaps`).
    covered:
        Share of each record inside the survey coverage, [0, 1].
    params:
        Thresholds.
    """
    n_det, n_rec = len(detections), len(records)
    a_det = shapely.area(detections)
    a_rec = shapely.area(records)
    classes = _Classes.empty(n_det, n_rec)
    sig = ov.subset(significant(ov, params.min_overlap_ratio))
    e_merged = _merged(sig, classes, params)
    e_split = _split(sig, a_rec, classes, params)

    # 1:1: mutual best IoU among the rest
    rest = sig.subset(~classes.taken_d[sig.det] & ~classes.taken_r[sig.rec])
    one = rest.subset(mutual_best(rest.det, rest.rec, rest.iou, n_det, n_rec))
    cls, own = _pair_classes(detections, records, ov, one, params)
    ext, det_unrecorded = _extended(detections, records, ov, one, cls, a_det, params)
    classes.det[one.det] = np.where(ext, "extended", cls)
    # the record's building is found when the record lies mostly inside the detection
    rec_found = ext & (one.rec_ratio >= params.contain_ratio)
    classes.rec[one.rec] = np.where(rec_found, "matched", cls)

    e_part, e_held = _leftovers(sig, covered, classes, params)

    # links that define the classes: group edges plus the 1:1 pairs
    link = np.concatenate(
        [np.flatnonzero(e_merged), np.flatnonzero(e_split), np.flatnonzero(e_held)]
    )
    link_det = np.concatenate([sig.det[link], one.det])
    link_rec = np.concatenate([sig.rec[link], one.rec])
    link_inter = np.concatenate([sig.inter_m2[link], one.inter_m2])

    det_partner = _partner_by_largest(link_det, link_rec, link_inter, n_det)
    rec_partner = _partner_by_largest(link_rec, link_det, link_inter, n_rec)
    det_iou = _group_iou(link_det, link_inter, a_rec[link_rec], a_det, n_det)
    rec_iou = _group_iou(link_rec, link_inter, a_det[link_det], a_rec, n_rec)
    # a part names its building's record and its own IoU with it; the record keeps its 1:1
    # partner, IoU and class (the part is not one of the links that define the classes)
    det_partner[sig.det[e_part]] = sig.rec[e_part]
    det_iou[sig.det[e_part]] = sig.iou[e_part]
    det_iou[det_partner < 0] = np.nan
    rec_iou[rec_partner < 0] = np.nan

    # an extended detection's centroid moved with the unrecorded part: no own offset
    own[ext] = np.nan
    return Classification(
        det_class=classes.det,
        det_partner=det_partner,
        det_iou=det_iou,
        rec_class=classes.rec,
        rec_partner=rec_partner,
        rec_iou=rec_iou,
        det_offset_e=_per_footprint(own[:, 0], one.det, n_det),
        det_offset_n=_per_footprint(own[:, 1], one.det, n_det),
        rec_offset_e=_per_footprint(own[:, 0], one.rec, n_rec),
        rec_offset_n=_per_footprint(own[:, 1], one.rec, n_rec),
        link_det=link_det,
        link_rec=link_rec,
        link_inter_m2=link_inter,
        det_unrecorded=det_unrecorded,
    )
