"""Attribute each cross-check error on a synthetic sample to its cause.

For every false positive / false negative of :func:`pipeline.crosscheck.evaluate.score`, the
truth buildings involved are looked up and the detections' view of them is classified:

- ``segmentation:missed``: no detection covers half of a building;
- ``segmentation:merged``: the building's main detection covers half of >= 2 buildings;
- ``segmentation:split``: >= 2 detections lie mostly on the building;
- ``segmentation:outline``: one detection, but IoU with the building below ``OUTLINE_IOU``;
- ``segmentation:false_detection``: a detection on no building (a tree, a car);
- ``heights``: detection fine, measured height off the truth by more than max(1.5 m, 10 %);
- ``crosscheck``: the detections are right, the cross-check's logic got it wrong.

All geometry in the working CRS (metres). The first applicable cause is reported.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd

from pipeline.crosscheck.api import CrosscheckResult
from pipeline.crosscheck.evaluate import KIND_TO_CLASS, truth_frame, truth_links, unshifted
from pipeline.crosscheck.matching import overlaps

#: Below this IoU a 1:1 detection is called a poor outline.
OUTLINE_IOU = 0.7


def _building_views(
    buildings: gpd.GeoDataFrame, truth: gpd.GeoDataFrame
) -> dict[str, dict[str, Any]]:
    """Per truth building id: the segmentation's view of it (see module docstring)."""
    d_geoms = np.asarray(buildings.geometry.to_numpy(), dtype=object)
    t_geoms = np.asarray(truth.geometry.to_numpy(), dtype=object)
    d_ids = buildings["id"].astype(str).to_numpy()
    t_ids = truth["id"].astype(str).to_numpy()
    d_h = (
        buildings["height"].to_numpy(float)
        if "height" in buildings
        else np.full(len(d_ids), np.nan)
    )
    t_h = truth["height"].to_numpy(float)
    ov = overlaps(d_geoms, t_geoms)
    # truth buildings each detection covers at least half of
    covers = np.bincount(ov.det[ov.rec_ratio >= 0.5], minlength=len(d_ids))
    views: dict[str, dict[str, Any]] = {}
    for t in range(len(t_ids)):
        m = ov.rec == t
        cov = float(ov.rec_ratio[m].sum())
        on = m & (ov.det_ratio >= 0.5)
        v: dict[str, Any] = {"coverage": round(cov, 2), "detections": d_ids[ov.det[on]].tolist()}
        if cov < 0.5 or not m.any():
            v["cause"] = "segmentation:missed"
        else:
            k = np.flatnonzero(m)[np.argmax(ov.inter_m2[m])]
            det = ov.det[k]
            v["main"] = d_ids[det]
            v["iou"] = round(float(ov.iou[k]), 2)
            v["height_error_m"] = round(float(d_h[det] - t_h[t]), 2)
            tol = max(1.5, 0.1 * t_h[t])
            if covers[det] >= 2:
                v["cause"] = "segmentation:merged"
            elif on.sum() >= 2:
                v["cause"] = "segmentation:split"
            elif ov.iou[k] < OUTLINE_IOU:
                v["cause"] = "segmentation:outline"
            elif not abs(d_h[det] - t_h[t]) <= tol:
                v["cause"] = "heights"
            else:
                v["cause"] = "ok"
        views[t_ids[t]] = v
    return views


def _record_buildings(
    records: gpd.GeoDataFrame, truth: gpd.GeoDataFrame, shift: tuple[float, float]
) -> dict[str, list[str]]:
    """Record id -> truth building ids it stands for (half of the building inside it)."""
    r_geoms = unshifted(np.asarray(records.geometry.to_numpy(), dtype=object), shift)
    t_geoms = np.asarray(truth.geometry.to_numpy(), dtype=object)
    ov = overlaps(r_geoms, t_geoms)
    ok = (ov.rec_ratio >= 0.5) | (ov.det_ratio >= 0.5)
    r_ids = records["record_id"].astype(str).to_numpy()
    t_ids = truth["id"].astype(str).to_numpy()
    out: dict[str, list[str]] = {}
    for r, t in zip(ov.det[ok], ov.rec[ok], strict=True):
        out.setdefault(r_ids[r], []).append(t_ids[t])
    return out


@dataclass(frozen=True, slots=True)
class _Evidence:
    """What an error is judged from, every table keyed by string id."""

    #: truth building id -> the segmentation's view of it (see :func:`_building_views`)
    views: dict[str, dict[str, Any]]
    #: record id -> truth building ids it stands for
    record_buildings: dict[str, list[str]]
    #: injected kind per record id, or per ``b<building id>`` for a building without record
    truth_kind: dict[str, str]
    #: the cross-check's records and detections, indexed by their id
    records: pd.DataFrame
    detections: pd.DataFrame
    #: truth building id -> class (``match``) of the detection linked to it
    detection_class: dict[str, str]


def diagnose(
    result: CrosscheckResult,
    scores: dict[str, Any],
    discrepancies_path: str | Path,
    truth_buildings: str | Path | gpd.GeoDataFrame,
) -> list[dict[str, Any]]:
    """One row per error: kind, ``FP``/``FN``, id, predicted class, cause, details.

    ``scores`` is :func:`pipeline.crosscheck.evaluate.score` run with ``truth_buildings``.
    """
    truth_doc = json.loads(Path(discrepancies_path).read_text())
    tb = truth_frame(truth_buildings)
    ev = _evidence(result, truth_doc, tb.assign(id=tb["id"].astype(str)))
    return [_error_row(ev, *error) for error in _scored_errors(scores)]


def _evidence(
    result: CrosscheckResult, truth_doc: dict[str, Any], truth: gpd.GeoDataFrame
) -> _Evidence:
    """Gather the views, links and injected kinds of the sample ``truth_doc`` describes."""
    shift = tuple(truth_doc.get("records_shift_m", [0.0, 0.0]))
    views = _building_views(result.buildings, truth)
    rec_b = _record_buildings(result.records, truth, shift)
    # the sample's own word on which buildings an injected record stands for beats overlap
    for e in truth_doc["discrepancies"]:
        if e["record_id"]:
            rec_b[e["record_id"]] = [str(b) for b in e["building_ids"]]
    truth_kind = {}
    for e in truth_doc["discrepancies"]:
        truth_kind[e["record_id"] or f"b{e['building_ids'][0]}"] = e["kind"]
    recs = result.records.set_index(result.records["record_id"].astype(str))
    dets = result.buildings.set_index(result.buildings["id"].astype(str))
    link = truth_links(result.buildings, truth)
    b_to_det_class = {b: dets.at[d, "match"] for d, b in link.items()}
    return _Evidence(views, rec_b, truth_kind, recs, dets, b_to_det_class)


def _scored_errors(scores: dict[str, Any]) -> Iterator[tuple[str, str, str, str]]:
    """(kind, side, ``FP``/``FN``, id) of every error in ``scores``, in the scores' order."""
    for kind, v in scores["kinds"].items():
        side = KIND_TO_CLASS[kind][0]
        for err, idlist in (("FP", v["false_positives"]), ("FN", v["false_negatives"])):
            for i in idlist:
                yield kind, side, err, i


def _error_row(ev: _Evidence, kind: str, side: str, err: str, i: str) -> dict[str, Any]:
    """The diagnosis of error ``err`` on id ``i`` of ``kind`` (see module docstring)."""
    row: dict[str, Any] = {"kind": kind, "error": err, "id": i}
    if side == "detections" and i.startswith("det:"):
        # scored under its own id: a new detection linked to no truth building
        row["cause"] = "segmentation:false_detection"
        row["detail"] = _detection_detail(ev.detections, i[4:])
        return row
    if side == "detections":
        bids = [i]
        row["predicted"] = ev.detection_class.get(i, "-")
        row["truth"] = ev.truth_kind.get(f"b{i}", "correct")
    else:
        bids = ev.record_buildings.get(i, [])
        row["predicted"] = _record_prediction(ev.records, kind, i)
        row["truth"] = ev.truth_kind.get(i, "correct")
    row["cause"] = _cause(ev, side, i, bids)
    row["detail"] = (
        "; ".join(f"b{b}: {ev.views[b]}" for b in bids if b in ev.views) or "no truth building"
    )
    return row


def _detection_detail(detections: pd.DataFrame, det_id: str) -> str:
    """Footprint area (m2) and measured height (m) of detection ``det_id``."""
    return (
        f"area {detections.at[det_id, 'geometry'].area:.0f} m2, "
        f"height {detections.at[det_id, 'height']:.1f} m"
    )


def _record_prediction(records: pd.DataFrame, kind: str, record_id: str) -> str:
    """The record's class, with its height delta (m) for ``wrong_height``; ``-`` if unknown."""
    if record_id not in records.index:
        return "-"
    predicted = str(records.at[record_id, "status"])
    if kind == "wrong_height":
        predicted += f" dh={records.at[record_id, 'height_delta']:.1f}"
    return predicted


def _cause(ev: _Evidence, side: str, i: str, bids: list[str]) -> str:
    """The first non-``ok`` cause of the buildings ``bids``, else the cross-check's own."""
    causes = [ev.views[b]["cause"] for b in bids if b in ev.views]
    causes = [c for c in causes if c != "ok"]
    if not bids and side == "records" and i in ev.records.index:
        det_id = ev.records.at[i, "detection_id"]
        if isinstance(det_id, str) and det_id:
            # a detection on a lot with no building: a tree, a car, a shadow
            return "segmentation:false_detection"
    return causes[0] if causes else "crosscheck"


def cause_counts(rows: list[dict[str, Any]]) -> dict[str, int]:
    """Number of errors per cause."""
    out: dict[str, int] = {}
    for r in rows:
        out[r["cause"]] = out.get(r["cause"], 0) + 1
    return dict(sorted(out.items()))
