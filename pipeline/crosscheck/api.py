"""The cross-check: drift, matching, classes and heights of detections against records."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely
from pyproj import CRS

from pipeline.crosscheck.classify import Classification, classify
from pipeline.crosscheck.coverage import coverage_from_raster, covered_ratio
from pipeline.crosscheck.drift import estimate_drift
from pipeline.crosscheck.heights import (
    closest_supported,
    closest_supported_mean,
    compare_heights,
    height_tolerance,
    level_range,
    separate_records,
    weighted_mean_by,
)
from pipeline.crosscheck.matching import overlaps
from pipeline.crosscheck.params import CrosscheckParams, RecordsMapping
from pipeline.crosscheck.records import (
    RecordSet,
    RecordsOutsideSurveyError,
    outside_survey_message,
)
from pipeline.crosscheck.report import (
    DETECTION_CLASSES,
    RECORD_CLASSES,
    ClassIds,
    CrosscheckReport,
    DetectionCounts,
    DriftEstimate,
    HeightSummary,
    RecordCounts,
    RecordsInputSummary,
)
from pipeline.crosscheck.zonal import part_heights
from pipeline.errors import CRSError, InputDataError

Coverage = shapely.Geometry | str | Path | None


@dataclass
class CrosscheckResult:
    """Output of :func:`crosscheck`.

    Attributes
    ----------
    buildings:
        The detections with ``match``, ``record_id``, ``record_ids``, ``iou``,
        ``record_height``, ``height_delta``, ``height_mismatch``, ``offset_e``, ``offset_n``.
    records:
        The records (working CRS, as read: drift not removed) with ``status``,
        ``detection_id``, ``iou``, ``measured_height``, ``height_delta``, ``height_mismatch``,
        ``offset_e``, ``offset_n``, ``covered_ratio``.
    report:
        The ``reports/crosscheck.json`` model.
    unrecorded:
        What the survey shows and no record covers (working CRS): every ``new`` detection
        whole, and the part of every ``extended`` detection outside every record; columns
        ``detection_id``, ``match`` and ``area_m2``.
    """

    buildings: gpd.GeoDataFrame
    records: gpd.GeoDataFrame
    report: CrosscheckReport
    unrecorded: gpd.GeoDataFrame


def _detection_arrays(detections: gpd.GeoDataFrame, warnings: list[str]) -> tuple:
    crs = detections.crs
    if crs is None:
        raise CRSError("detections have no CRS", field="detections.crs")
    crs = CRS.from_user_input(crs)
    if not crs.is_projected or crs.axis_info[0].unit_name not in ("metre", "meter"):
        raise CRSError(
            f"detections must be in a projected metric CRS, got {crs.to_string()}",
            field="detections.crs",
        )
    if "id" in detections.columns:
        ids = detections["id"].astype(str).to_numpy()
    else:
        warnings.append("detections have no 'id' column: using the row number")
        ids = np.arange(len(detections)).astype(str)
    if len(set(ids)) != len(ids):
        raise InputDataError("detection ids are not unique", field="detections.id")
    geoms = np.asarray(detections.geometry.to_numpy(), dtype=object)
    geoms = np.where(shapely.is_missing(geoms), shapely.Polygon(), geoms)
    invalid = ~shapely.is_valid(geoms)
    if invalid.any():
        geoms[invalid] = shapely.make_valid(
            geoms[invalid], method="structure", keep_collapsed=False
        )
        warnings.append(f"{int(invalid.sum())} invalid detection footprints repaired")
    if "height" in detections.columns:
        height = pd.to_numeric(detections["height"], errors="coerce").to_numpy(float)
    else:
        warnings.append("detections have no 'height' column: heights not compared")
        height = np.full(len(detections), np.nan)
    parts = detections["roof_parts"] if "roof_parts" in detections.columns else ()
    return crs, ids, geoms, height, level_range(height, list(parts))


def _coverage_polygon(
    coverage: Coverage, crs: CRS, params: CrosscheckParams
) -> tuple[shapely.Geometry | None, str]:
    if coverage is None:
        return None, "none"
    if isinstance(coverage, str | Path):
        poly = coverage_from_raster(coverage, crs.to_wkt(), simplify_m=params.coverage_simplify_m)
        return poly, str(coverage)
    return coverage, "polygon"


def crosscheck(
    detections: gpd.GeoDataFrame,
    records: RecordSet | gpd.GeoDataFrame,
    *,
    coverage: Coverage = None,
    params: CrosscheckParams | None = None,
    mapping: RecordsMapping | None = None,
    ndsm: str | Path | None = None,
) -> CrosscheckResult:
    """Cross-check detected buildings against public records.

    Parameters
    ----------
    detections:
        Footprints in the working CRS (projected, metres), string ``id`` and optional float
        ``height`` (m above ground, may be null).
    records:
        From :func:`pipeline.crosscheck.read_records` (or a GeoDataFrame with ``record_id``
        and optional ``record_height``, ``height_source``, ``levels``); reprojected to the
        detections' CRS if needed.
    coverage:
        Valid DSM area: a polygon in the working CRS, a raster path (its valid-pixel mask),
        or None (every record is judged).
    params:
        Thresholds (defaults: :class:`CrosscheckParams`).
    mapping:
        The records mapping, only echoed in the report.
    ndsm:
        Optional nDSM raster (m above ground, working CRS). Given, a ``merged``, ``split``
        or 1:1 record is also measured inside its own share of its detection(s)
        (``part_height_percentile`` of the nDSM), and the reading closer to its record
        height is kept: the whole detection's height mixes every building under it when the
        segmentation merged neighbours, the part's misses the whole when the register split
        a building. A merged record whose height differs from every other record's in its
        group is ``matched`` (the register's own building) and judged on its part alone.

    Raises
    ------
    RecordsOutsideSurveyError
        Records exist but none touches the coverage (unless ``fail_if_no_overlap=False``).
    CRSError, InputDataError
        Detections without a metric CRS or with repeated ids.
    """
    params = params or CrosscheckParams()
    warnings: list[str] = []
    crs, det_ids, det_geoms, det_height, det_levels = _detection_arrays(detections, warnings)
    summary = records.summary if isinstance(records, RecordSet) else None
    if isinstance(records, RecordSet):
        warnings.extend(records.notes)
    rec = _Records.of(records.frame if isinstance(records, RecordSet) else records, crs)

    cov_poly, cov_label = _coverage_polygon(coverage, crs, params)
    _check_overlap(rec.geoms, det_geoms, cov_poly, params, warnings, summary)

    drift = estimate_drift(det_geoms, rec.geoms, params)
    shift = np.array(drift.shift_m) if (params.apply_drift and drift.estimate.estimated) else 0.0
    rec_work = shapely.transform(rec.geoms, lambda xy: xy - shift)
    ov = overlaps(det_geoms, rec_work)
    covered = covered_ratio(rec_work, cov_poly)
    cls = classify(det_geoms, rec_work, ov, covered, params)
    cls, h = _height_agreement(cls, det_geoms, det_height, det_levels, rec, rec_work, ndsm, params)

    n_det, n_rec = len(det_geoms), len(rec.geoms)
    dp, rp = cls.det_partner, cls.rec_partner
    buildings = detections.assign(
        match=cls.det_class.astype(str),
        record_id=pd.array(_take(rec.ids, dp, None), dtype="string"),
        record_ids=_joined(cls.link_det, rec.ids[cls.link_rec], n_det),
        iou=cls.det_iou,
        record_height=h.det_record_height,
        height_delta=h.det_delta,
        height_mismatch=h.det_mismatch,
        offset_e=cls.det_offset_e,
        offset_n=cls.det_offset_n,
    )
    out_records = rec.frame.assign(
        status=cls.rec_class.astype(str),
        detection_id=pd.array(_take(det_ids, rp, None), dtype="string"),
        detection_ids=_joined(cls.link_rec, det_ids[cls.link_det], n_rec),
        iou=cls.rec_iou,
        measured_height=h.measured,
        height_delta=h.rec_delta,
        height_mismatch=h.rec_mismatch,
        offset_e=cls.rec_offset_e,
        offset_n=cls.rec_offset_n,
        covered_ratio=covered,
    )

    report = _report(
        crs, cls, h, rec, det_ids, drift.estimate, summary, cov_label, params, mapping, warnings
    )
    return CrosscheckResult(
        buildings=buildings,
        records=out_records,
        report=report,
        unrecorded=_unrecorded(cls, det_ids, det_geoms, crs),
    )


def _report(
    crs: CRS,
    cls: Classification,
    h: _Heights,
    rec: _Records,
    det_ids: np.ndarray,
    drift: DriftEstimate,
    summary: RecordsInputSummary | None,
    cov_label: str,
    params: CrosscheckParams,
    mapping: RecordsMapping | None,
    warnings: list[str],
) -> CrosscheckReport:
    """``reports/crosscheck.json``: counts and ids per class, drift, height agreement and the
    parameters used."""
    paired = cls.rec_partner >= 0
    known = np.isfinite(h.rec_delta)
    heights = HeightSummary(
        compared=int(known.sum()),
        mismatched=int(h.rec_mismatch.sum()),
        median_delta_m=_median(h.rec_delta[known]),
        median_abs_delta_m=_median(np.abs(h.rec_delta[known])),
        no_record_height=int((paired & ~np.isfinite(rec.height)).sum()),
        no_measured_height=int((paired & ~np.isfinite(h.measured)).sum()),
    )
    det_lists = {c: sorted(det_ids[cls.det_class == c].tolist()) for c in DETECTION_CLASSES}
    rec_lists = {c: sorted(rec.ids[cls.rec_class == c].tolist()) for c in RECORD_CLASSES}
    return CrosscheckReport(
        working_crs=crs.to_string(),
        detections=len(det_ids),
        records_total=len(rec.ids),
        detection_counts=DetectionCounts(**{c: len(v) for c, v in det_lists.items()}),
        record_counts=RecordCounts(**{c: len(v) for c, v in rec_lists.items()}),
        drift=drift,
        heights=heights,
        ids=ClassIds(
            detections=det_lists,
            records=rec_lists,
            height_mismatch_detections=sorted(det_ids[h.det_mismatch].tolist()),
            height_mismatch_records=sorted(rec.ids[h.rec_mismatch].tolist()),
        ),
        records_input=summary,
        coverage=cov_label,
        params=params,
        mapping=mapping,
        warnings=warnings,
    )


@dataclass(frozen=True)
class _Records:
    """The records in the working CRS, as arrays (index = row of ``frame``)."""

    frame: gpd.GeoDataFrame
    ids: np.ndarray  # str
    geoms: np.ndarray  # shapely
    height: np.ndarray  # m, NaN = none
    levels: np.ndarray  # storeys, NaN = none
    from_levels: np.ndarray  # bool: the height is storeys x storey height

    @classmethod
    def of(cls, frame: gpd.GeoDataFrame, crs: CRS) -> _Records:
        if frame.crs is None:
            raise CRSError("records have no CRS", field="records.crs")
        if CRS.from_user_input(frame.crs) != crs:
            frame = frame.to_crs(crs)
        frame = frame.reset_index(drop=True)
        if "height_source" in frame.columns:
            from_levels = (frame["height_source"].astype("string") == "levels").fillna(False)
            from_levels = from_levels.to_numpy(bool)
        else:
            from_levels = np.zeros(len(frame), bool)
        return cls(
            frame,
            frame["record_id"].astype(str).to_numpy(),
            np.asarray(frame.geometry.to_numpy(), dtype=object),
            _column(frame, "record_height"),
            _column(frame, "levels"),
            from_levels,
        )


@dataclass(frozen=True)
class _Heights:
    """Height agreement on both sides (m; NaN = not compared)."""

    det_record_height: np.ndarray  # the record height a detection is compared with
    det_delta: np.ndarray
    det_mismatch: np.ndarray
    measured: np.ndarray  # per record, the survey's reading
    rec_delta: np.ndarray
    rec_mismatch: np.ndarray


def _height_agreement(
    cls: Classification,
    det_geoms: np.ndarray,
    det_height: np.ndarray,
    det_levels: tuple[np.ndarray, np.ndarray],
    rec: _Records,
    rec_work: np.ndarray,
    ndsm: str | Path | None,
    params: CrosscheckParams,
) -> tuple[Classification, _Heights]:
    """Each detection against its record(s) and each record against its detection(s).

    ``det_levels``: per detection the roof levels below and above its LoD1.2 height that
    :func:`level_range` supports (m). With ``ndsm``, records are also read in their own
    share of their detections; merged records that the register keeps apart become
    ``matched`` in the returned classification."""
    det_low, det_high = det_levels
    n_det, n_rec = len(det_geoms), len(rec.geoms)
    rec_height = rec.height
    rec_tol = height_tolerance(rec_height, rec.levels, rec.from_levels, params)
    part_h = confirmed = None
    if ndsm is not None:
        part_h = _record_part_heights(cls, det_geoms, rec_work, ndsm, params)
        group = cls.rec_class[cls.link_rec] == "merged"
        storeys = np.where(rec.from_levels, rec.levels, np.nan)
        confirmed = separate_records(
            cls.link_det[group], cls.link_rec[group], rec_height, rec_tol, storeys
        )
        # the register's separate buildings, merged by the segmentation: matched, each
        # judged in its own part
        cls = replace(cls, rec_class=np.where(confirmed, "matched", cls.rec_class))
    dp, rp = cls.det_partner, cls.rec_partner
    det_rec_h = _take(rec_height, dp, np.nan)
    merged = cls.det_class == "merged"
    if merged.any():
        # a merged detection is compared with the records' area-weighted height
        w_h = weighted_mean_by(cls.link_det, rec_height[cls.link_rec], cls.link_inter_m2, n_det)
        det_rec_h = np.where(merged, w_h, det_rec_h)
    det_tol = _take(rec_tol, dp, np.inf)
    det_tol = np.where(
        merged,
        np.maximum(params.height_tolerance_m, params.height_tolerance_ratio * det_rec_h),
        det_tol,
    )
    # a part of a building (an annex, a rooftop structure) need not reach its record height,
    # an extended detection's height includes what its record lacks
    det_tol[np.isin(cls.det_class, ("part", "extended"))] = np.inf
    # a multi-level roof whose LoD1.2 height lies between two levels supports either level
    # (level_range), whichever records it covers; the reading closest to the record counts
    det_measured = closest_supported(det_height, det_low, det_high, det_rec_h)
    det_delta, det_mismatch = compare_heights(det_measured, det_rec_h, det_tol)

    measured = _take(det_height, rp, np.nan)
    # 1:1 and merged records (their detection's reading; split records: the mean below)
    one_det = (rp >= 0) & (cls.rec_class != "split")
    if one_det.any():
        pick = rp[one_det]
        measured[one_det] = closest_supported(
            det_height[pick], det_low[pick], det_high[pick], rec_height[one_det]
        )
    split = cls.rec_class == "split"
    if split.any():
        # a split record is compared with its detections' area-weighted height, each
        # multi-level detection read at either level around its LoD1.2 height if closer
        ld = cls.link_det
        w_m = closest_supported_mean(
            cls.link_rec, det_height[ld], det_low[ld], det_high[ld], cls.link_inter_m2,
            rec_height, n_rec,
        )  # fmt: skip
        measured = np.where(split, w_m, measured)
    if part_h is not None:
        # the record of an extended detection is measured in its own part alone, like the
        # register's separate buildings in a merged detection
        own_part = confirmed.copy()
        own_part[dp[cls.det_class == "extended"]] = True
        measured = _part_measured(measured, rec_height, cls.rec_class, part_h, own_part=own_part)
    rec_delta, rec_mismatch = compare_heights(measured, rec_height, rec_tol)

    return cls, _Heights(det_rec_h, det_delta, det_mismatch, measured, rec_delta, rec_mismatch)


def _unrecorded(
    cls: Classification, det_ids: np.ndarray, det_geoms: np.ndarray, crs: CRS
) -> gpd.GeoDataFrame:
    """``new`` detections whole and the parts of ``extended`` ones outside every record."""
    new = np.flatnonzero(cls.det_class == "new")
    ext = np.flatnonzero(cls.det_class == "extended")
    idx = np.concatenate([new, ext])
    geoms = np.concatenate([det_geoms[new], cls.det_unrecorded[ext]])
    return gpd.GeoDataFrame(
        {
            "detection_id": pd.array(det_ids[idx].astype(str), dtype="string"),
            "match": cls.det_class[idx].astype(str),
            "area_m2": shapely.area(geoms),
        },
        geometry=geoms,
        crs=crs,
    )


#: Record classes whose records are also measured in their own part of their detection.
PART_MEASURED = ("merged", "split", "matched", "offset", "changed")


def _record_part_heights(
    cls: Classification,
    det_geoms: np.ndarray,
    rec_work: np.ndarray,
    ndsm: str | Path,
    params: CrosscheckParams,
) -> np.ndarray:
    """Per record, its height inside its own share of its detection(s) (the nDSM's
    ``part_height_percentile``, metres) for merged, split and 1:1 records; NaN for the
    others."""
    out = np.full(len(rec_work), np.nan)
    link = np.isin(cls.rec_class[cls.link_rec], PART_MEASURED)
    if not link.any():
        return out
    ld, lr = cls.link_det[link], cls.link_rec[link]
    order = np.argsort(lr, kind="stable")  # collections need their members grouped
    ld, lr = ld[order], lr[order]
    pieces = shapely.intersection(rec_work[lr], det_geoms[ld])
    recs, inv = np.unique(lr, return_inverse=True)
    parts = shapely.geometrycollections(pieces, indices=inv)
    out[recs] = part_heights(parts, ndsm, params.part_height_percentile)
    return out


def _part_measured(
    measured: np.ndarray,
    rec_height: np.ndarray,
    rec_class: np.ndarray,
    part_h: np.ndarray,
    own_part: np.ndarray,
) -> np.ndarray:
    """Measured heights of merged, split and 1:1 records, read two ways: the closer wins.

    A detection covering several records is either one building the register splits (the
    record should then carry the whole building's height: the detection's) or neighbours
    the segmentation merged (then only the record's own part of the detection measures it:
    ``part_h``, see :func:`_record_part_heights`). Where the survey cannot tell which
    (:func:`pipeline.crosscheck.heights.separate_records` did not confirm the records), a
    merged record's measured height is whichever reading is closer to its record height
    (its part when the record has none); a mismatch means that neither reading supports
    the record. A 1:1 record is read the same way: its detection may have swallowed an
    unrecorded neighbour of another height, which only the part under the record excludes
    (without a record height it keeps the detection's height).

    A split record is read both ways too: the area-weighted height of its detections (a
    register that merges buildings of different heights into one record is best described
    by it, the LoD1 convention) and its part, the percentile over all of its detections
    inside it (one multi-level building that the segmentation cut at a level change: its
    record carries the whole roof's LoD1.2 height, which the area-weighted mean of the
    levels misses). Without a record height it keeps the area-weighted height.

    Records in ``own_part`` (the register's separate buildings inside a merged detection,
    :func:`pipeline.crosscheck.heights.separate_records`) are judged on their part alone.
    """
    # part_h is NaN outside PART_MEASURED, so those records keep ``measured``
    part_closer = np.abs(part_h - rec_height) < np.abs(measured - rec_height)  # NaN: False
    unknown = (rec_class == "merged") & (~np.isfinite(rec_height) | ~np.isfinite(measured))
    use = np.isfinite(part_h) & (part_closer | unknown)
    out = np.where(use, part_h, measured)
    out[own_part] = part_h[own_part]
    return out


def _take(values: np.ndarray, idx: np.ndarray, fill: object) -> np.ndarray:
    """``values[idx]`` where ``idx >= 0``, else ``fill`` (also when ``values`` is empty)."""
    out = np.full(len(idx), fill, dtype=values.dtype if fill is not None else object)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def _column(frame: pd.DataFrame, name: str) -> np.ndarray:
    if name not in frame.columns:
        return np.full(len(frame), np.nan)
    return pd.to_numeric(frame[name], errors="coerce").to_numpy(float)


def _median(values: np.ndarray) -> float | None:
    return float(np.median(values)) if len(values) else None


def _joined(own: np.ndarray, labels: np.ndarray, n: int) -> pd.Series:
    """Per footprint, its linked partners' ids sorted and joined by ';' (None: no link)."""
    out = pd.Series(pd.array([None] * n, dtype="string"))
    if len(own) == 0:
        return out
    labels = labels.astype(str)
    order = np.lexsort((labels, own))
    own, labels = own[order], labels[order]
    start = np.ones(len(own), bool)
    start[1:] = own[1:] != own[:-1]
    rank = np.arange(len(own)) - np.maximum.accumulate(np.where(start, np.arange(len(own)), 0))
    # loop over the position within a group (a handful), not over groups
    for k in range(int(rank.max()) + 1):
        at = rank == k
        add = pd.array(labels[at], dtype="string")
        if k == 0:
            out.iloc[own[at]] = add
        else:
            out.iloc[own[at]] = out.iloc[own[at]].to_numpy() + ";" + add
    return out


def _check_overlap(
    rec_geoms: np.ndarray,
    det_geoms: np.ndarray,
    coverage: shapely.Geometry | None,
    params: CrosscheckParams,
    warnings: list[str],
    summary: object | None,
) -> None:
    """Refuse (or warn) when records exist but none touches the survey."""
    if len(rec_geoms) == 0:
        warnings.append("no records: every detection is 'new'")
        return
    survey = coverage
    if survey is None:
        survey = shapely.box(*shapely.total_bounds(det_geoms)) if len(det_geoms) else None
    if survey is None or survey.is_empty:
        return
    if shapely.intersects(survey, rec_geoms).any():
        return
    path = getattr(summary, "path", None)
    msg = outside_survey_message(
        len(rec_geoms), shapely.total_bounds(rec_geoms), shapely.bounds(survey)
    )
    if params.fail_if_no_overlap:
        raise RecordsOutsideSurveyError(msg, path=path, field="records")
    warnings.append(msg)
