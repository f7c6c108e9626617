"""Score a cross-check against a synthetic sample's ``truth/discrepancies.json``.

The sample names errors from the register's side, the cross-check from the survey's side:

============== ============================================ ==============================
sample kind    meaning (sample)                             predicted as
============== ============================================ ==============================
missing        building without a record                    detection ``new`` (or the
                                                            unrecorded part of an
                                                            ``extended`` one: the
                                                            ``unrecorded`` layer)
demolished     record over empty ground                     record ``missing``
offset         record moved 1-3 m                           record ``offset``
wrong_height   record height off by > 3.5 m                 record ``height_mismatch``
split          one building, two records                    record ``merged``
merged         two buildings, one record                    record ``split``
============== ============================================ ==============================

(The issue defines ``split`` as one record covered by several detections and ``merged`` as
several records covered by one detection, hence the crossing of the last two rows.)

Detections may be the truth footprints themselves (``id`` = truth building id) or any
detections (the pipeline's own): the detection-side kind (``missing``) is then scored through
a detection -> truth building link by largest overlap (see :func:`truth_links`), and every
error can be attributed to the segmentation, the height measurement or the cross-check
(:func:`pipeline.crosscheck.diagnose.diagnose`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import shapely

from pipeline.crosscheck.api import CrosscheckResult
from pipeline.crosscheck.matching import overlaps
from pipeline.crosscheck.report import CrosscheckReport, DriftEstimate

KIND_TO_CLASS = {
    "missing": ("detections", "new"),
    "demolished": ("records", "missing"),
    "offset": ("records", "offset"),
    "wrong_height": ("records", "height_mismatch"),
    "split": ("records", "merged"),
    "merged": ("records", "split"),
}

#: A detection stands for a truth building when more than this share of it lies on it.
LINK_RATIO = 0.5


def _pr(pred: set[str], true: set[str]) -> dict[str, Any]:
    tp = len(pred & true)
    return {
        "true": len(true),
        "predicted": len(pred),
        "tp": tp,
        "precision": tp / len(pred) if pred else (1.0 if not true else 0.0),
        "recall": tp / len(true) if true else 1.0,
        "false_positives": sorted(pred - true),
        "false_negatives": sorted(true - pred),
    }


def truth_links(detections: gpd.GeoDataFrame, truth: gpd.GeoDataFrame) -> dict[str, str]:
    """Detection id -> truth building id (str) of its largest overlap, for detections lying
    more than ``LINK_RATIO`` on that building (others, e.g. trees, link to nothing).

    Both frames in the working CRS (metres); ``truth`` with an ``id`` column.
    """
    d_geoms = np.asarray(detections.geometry.to_numpy(), dtype=object)
    t_geoms = np.asarray(truth.geometry.to_numpy(), dtype=object)
    ov = overlaps(d_geoms, t_geoms)
    ok = ov.det_ratio > LINK_RATIO
    det, rec = ov.det[ok], ov.rec[ok]
    d_ids = detections["id"].astype(str).to_numpy()
    t_ids = truth["id"].astype(str).to_numpy()
    # det_ratio > 0.5 leaves at most one truth building per detection
    return dict(zip(d_ids[det].tolist(), t_ids[rec].tolist(), strict=True))


def load_result(out_dir: str | Path) -> CrosscheckResult:
    """The cross-check of a pipeline run: ``buildings.gpkg`` layers and the report."""
    out_dir = Path(out_dir)
    report = CrosscheckReport.model_validate_json(
        (out_dir / "reports" / "crosscheck.json").read_text()
    )
    gpkg = out_dir / "buildings.gpkg"
    buildings = gpd.read_file(gpkg, layer="buildings")
    records = gpd.read_file(gpkg, layer="records")
    unrecorded = gpd.read_file(gpkg, layer="unrecorded")
    return CrosscheckResult(
        buildings=buildings, records=records, report=report, unrecorded=unrecorded
    )


def score(
    result: CrosscheckResult,
    discrepancies_path: str | Path,
    truth_buildings: str | Path | gpd.GeoDataFrame | None = None,
) -> dict[str, Any]:
    """Precision/recall per injected kind, drift error (m) and offset-vector errors (m).

    Parameters
    ----------
    result:
        The cross-check (its ``buildings`` must carry the detections' ``id``).
    discrepancies_path:
        The sample's ``truth/discrepancies.json``.
    truth_buildings:
        The sample's ``truth/buildings.geojson`` (or frame). None: the detections ARE the
        truth footprints (``id`` = truth building id). Given: each ``new`` detection is
        linked to the truth building it mostly lies on; the kind ``missing`` is then scored
        over truth building ids (a ``new`` detection on no building, e.g. a tree, is a false
        positive under its own id, prefixed ``det:``).
    """
    truth = json.loads(Path(discrepancies_path).read_text())
    entries = truth["discrepancies"]
    tb = None if truth_buildings is None else truth_frame(truth_buildings)
    link = None if tb is None else truth_links(result.buildings, tb)
    out: dict[str, Any] = {"kinds": {}}
    for kind, (side, cls) in KIND_TO_CLASS.items():
        true = _injected(entries, kind)
        out["kinds"][kind] = _pr(_predicted(result, side, cls, link, tb), true)
    shift = truth.get("records_shift_m", [0.0, 0.0])
    out.update(_drift_scores(result.report.drift, shift))
    out["records_shift_m"] = shift
    errs = _offset_vector_errors(result.records, entries)
    out["offset_vector_error_m_max"] = max(errs) if errs else None
    return out


def truth_frame(truth_buildings: str | Path | gpd.GeoDataFrame) -> gpd.GeoDataFrame:
    """The sample's truth footprints (``truth/buildings.geojson``, survey CRS): the frame as
    given, or read from its file."""
    if isinstance(truth_buildings, gpd.GeoDataFrame):
        return truth_buildings
    return gpd.read_file(truth_buildings)


def _injected(entries: list[dict[str, Any]], kind: str) -> set[str]:
    """Ids the sample injected ``kind`` on: truth building ids for ``missing`` (no record to
    name), record ids otherwise."""
    if kind == "missing":
        return {str(b) for e in entries if e["kind"] == kind for b in e["building_ids"]}
    return {e["record_id"] for e in entries if e["kind"] == kind}


def _predicted(
    result: CrosscheckResult,
    side: str,
    cls: str,
    link: dict[str, str] | None,
    tb: gpd.GeoDataFrame | None,
) -> set[str]:
    """Ids the cross-check put in class ``cls`` of ``side``, in the ids the sample uses."""
    ids = result.report.ids
    if cls == "height_mismatch":
        return set(ids.height_mismatch_records)
    if side == "records":
        return set(ids.records[cls])
    pred = set(ids.detections[cls])
    if link is None:
        return pred
    pred = {link.get(d, f"det:{d}") for d in pred}
    # an extended detection claims the building its unrecorded part lies on
    u = result.unrecorded
    parts = u[u["match"] == "extended"].rename(columns={"detection_id": "id"})
    pred |= set(truth_links(parts, tb).values())
    return pred


def _drift_scores(drift: DriftEstimate, shift: list[float]) -> dict[str, Any]:
    """Estimated drift (m), its distance to the injected ``shift`` (m) and whether the
    confidence intervals hold the shift; nothing when the drift was not estimated."""
    if not drift.estimated:
        return {}
    east_ci, north_ci = drift.east_ci_m, drift.north_ci_m
    return {
        "drift_m": [drift.east_m, drift.north_m],
        "drift_error_m": float(np.hypot(drift.east_m - shift[0], drift.north_m - shift[1])),
        "drift_ci_contains_shift": bool(
            (east_ci[0] <= shift[0] <= east_ci[1]) and (north_ci[0] <= shift[1] <= north_ci[1])
        ),
    }


def _offset_vector_errors(records: gpd.GeoDataFrame, entries: list[dict[str, Any]]) -> list[float]:
    """Distance (m) between the measured and the injected offset vector of every injected
    ``offset`` record the cross-check found as ``offset``."""
    by_id = records.set_index("record_id")
    return [
        float(
            np.hypot(
                by_id.at[e["record_id"], "offset_e"] - e["offset_m"][0],
                by_id.at[e["record_id"], "offset_n"] - e["offset_m"][1],
            )
        )
        for e in entries
        if e["kind"] == "offset" and by_id.at[e["record_id"], "status"] == "offset"
    ]


def unshifted(geoms: np.ndarray, shift: tuple[float, float]) -> np.ndarray:
    """Record footprints moved back by the sample's global ``records_shift_m`` (m)."""
    return shapely.transform(geoms, lambda xy: xy - np.asarray(shift, float))
