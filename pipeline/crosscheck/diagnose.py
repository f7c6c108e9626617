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
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np

from pipeline.crosscheck.api import CrosscheckResult
from pipeline.crosscheck.evaluate import KIND_TO_CLASS, truth_links, unshifted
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
    shift = tuple(truth_doc.get("records_shift_m", [0.0, 0.0]))
    tb = (
        truth_buildings
        if isinstance(truth_buildings, gpd.GeoDataFrame)
        else gpd.read_file(truth_buildings)
    )
    tb = tb.assign(id=tb["id"].astype(str))
    views = _building_views(result.buildings, tb)
    rec_b = _record_buildings(result.records, tb, shift)
    for e in truth_doc["discrepancies"]:
        if e["record_id"]:
            rec_b[e["record_id"]] = [str(b) for b in e["building_ids"]]
    truth_kind = {}
    for e in truth_doc["discrepancies"]:
        truth_kind[e["record_id"] or f"b{e['building_ids'][0]}"] = e["kind"]
    recs = result.records.set_index(result.records["record_id"].astype(str))
    dets = result.buildings.set_index(result.buildings["id"].astype(str))
    link = truth_links(result.buildings, tb)
    b_to_det_class = {b: dets.at[d, "match"] for d, b in link.items()}
    rows: list[dict[str, Any]] = []
    for kind, v in scores["kinds"].items():
        side = KIND_TO_CLASS[kind][0]
        for err, idlist in (("FP", v["false_positives"]), ("FN", v["false_negatives"])):
            for i in idlist:
                row: dict[str, Any] = {"kind": kind, "error": err, "id": i}
                if side == "detections":
                    if i.startswith("det:"):
                        d = i[4:]
                        row["cause"] = "segmentation:false_detection"
                        row["detail"] = (
                            f"area {dets.at[d, 'geometry'].area:.0f} m2, "
                            f"height {dets.at[d, 'height']:.1f} m"
                        )
                        rows.append(row)
                        continue
                    bids = [i]
                    row["predicted"] = b_to_det_class.get(i, "-")
                    row["truth"] = truth_kind.get(f"b{i}", "correct")
                else:
                    bids = rec_b.get(i, [])
                    row["predicted"] = str(recs.at[i, "status"]) if i in recs.index else "-"
                    if kind == "wrong_height" and i in recs.index:
                        row["predicted"] += f" dh={recs.at[i, 'height_delta']:.1f}"
                    row["truth"] = truth_kind.get(i, "correct")
                bv = [views[b] for b in bids if b in views]
                causes = [x["cause"] for x in bv if x["cause"] != "ok"]
                row["cause"] = causes[0] if causes else "crosscheck"
                if not bids and side == "records" and i in recs.index:
                    det_id = recs.at[i, "detection_id"]
                    if isinstance(det_id, str) and det_id:
                        # a detection on a lot with no building: a tree, a car, a shadow
                        row["cause"] = "segmentation:false_detection"
                row["detail"] = (
                    "; ".join(f"b{b}: {views[b]}" for b in bids if b in views)
                    or "no truth building"
                )
                rows.append(row)
    return rows


def cause_counts(rows: list[dict[str, Any]]) -> dict[str, int]:
    """Number of errors per cause."""
    out: dict[str, int] = {}
    for r in rows:
        out[r["cause"]] = out.get(r["cause"], 0) + 1
    return dict(sorted(out.items()))
