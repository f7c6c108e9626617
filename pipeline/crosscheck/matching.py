"""Many-to-many footprint overlaps between detections and records (STRtree, vectorised).

All geometries are in the same projected CRS (metres); areas are m2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely


@dataclass(frozen=True)
class Overlaps:
    """Every overlapping (detection, record) pair with a positive intersection area.

    Attributes
    ----------
    det, rec:
        Indices (int64) into the detection and record arrays, sorted by (det, rec).
    inter_m2:
        Intersection area, m2.
    iou:
        Intersection over union.
    det_ratio:
        Share of the detection inside the record (inter / detection area).
    rec_ratio:
        Share of the record inside the detection (inter / record area).
    """

    det: np.ndarray
    rec: np.ndarray
    inter_m2: np.ndarray
    iou: np.ndarray
    det_ratio: np.ndarray
    rec_ratio: np.ndarray

    def __len__(self) -> int:
        return len(self.det)

    def subset(self, keep: np.ndarray) -> Overlaps:
        """The pairs where ``keep`` (bool mask) is True."""
        return Overlaps(
            self.det[keep],
            self.rec[keep],
            self.inter_m2[keep],
            self.iou[keep],
            self.det_ratio[keep],
            self.rec_ratio[keep],
        )


def overlaps(detections: np.ndarray, records: np.ndarray) -> Overlaps:
    """Intersections of every detection with every record it overlaps.

    Parameters
    ----------
    detections, records:
        Arrays of (multi)polygons in one projected CRS (metres). None entries are skipped.

    Returns
    -------
    Overlaps
        Pairs with intersection area > 0 (touching along an edge is not an overlap).
    """
    empty = np.zeros(0, np.int64)
    if len(detections) == 0 or len(records) == 0:
        z = np.zeros(0)
        return Overlaps(empty, empty, z, z, z, z)
    tree = shapely.STRtree(records)
    det, rec = tree.query(detections, predicate="intersects")
    order = np.lexsort((rec, det))
    det, rec = det[order].astype(np.int64), rec[order].astype(np.int64)
    d_geom, r_geom = detections[det], records[rec]
    # prepared geometries speed up repeated intersections of the same footprint
    shapely.prepare(d_geom)
    inter = shapely.area(shapely.intersection(d_geom, r_geom))
    a_det = shapely.area(d_geom)
    a_rec = shapely.area(r_geom)
    keep = inter > 0
    det, rec, inter, a_det, a_rec = det[keep], rec[keep], inter[keep], a_det[keep], a_rec[keep]
    union = a_det + a_rec - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
        det_ratio = np.where(a_det > 0, inter / a_det, 0.0)
        rec_ratio = np.where(a_rec > 0, inter / a_rec, 0.0)
    return Overlaps(det, rec, inter, iou, det_ratio, rec_ratio)


def translate_each(geoms: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Translate each geometry by its own (dx, dy), metres, in one vectorised pass."""
    geoms = np.asarray(geoms, dtype=object)
    if len(geoms) == 0:
        return geoms
    counts = shapely.get_num_coordinates(geoms)
    sx = np.repeat(np.asarray(dx, float), counts)
    sy = np.repeat(np.asarray(dy, float), counts)
    # shapely.transform hands over all coordinates in geometry order, so offsets line up
    return shapely.transform(geoms, lambda xy: xy + np.column_stack((sx, sy)))


def pair_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise IoU of two equally long geometry arrays."""
    inter = shapely.area(shapely.intersection(a, b))
    union = shapely.area(a) + shapely.area(b) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def mutual_best(
    det: np.ndarray, rec: np.ndarray, score: np.ndarray, n_det: int, n_rec: int
) -> np.ndarray:
    """Mask of pairs that are each other's best (highest ``score``) on both sides.

    Ties are broken by the lower index, so the result is deterministic.
    """
    if len(det) == 0:
        return np.zeros(0, bool)
    best_for_det = _argmax_by_group(det, score, n_det)
    best_for_rec = _argmax_by_group(rec, score, n_rec)
    idx = np.arange(len(det))
    return (best_for_det[det] == idx) & (best_for_rec[rec] == idx)


def _argmax_by_group(group: np.ndarray, score: np.ndarray, n_groups: int) -> np.ndarray:
    """Per group id, the position (into the pair arrays) of its highest score (-1: none)."""
    # sort by group, then by descending score; the first of each group is its best
    order = np.lexsort((-score, group))
    first = np.ones(len(order), bool)
    first[1:] = group[order][1:] != group[order][:-1]
    best = np.full(n_groups, -1, np.int64)
    best[group[order][first]] = order[first]
    return best
