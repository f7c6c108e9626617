"""Score a cross-check against a synthetic sample's ``truth/discrepancies.json``.

The sample names errors from the register's side, the cross-check from the survey's side:

============== ============================================ ==============================
sample kind    meaning (sample)                             predicted as
============== ============================================ ==============================
missing        building without a record                    detection ``new``
demolished     record over empty ground                     record ``missing``
offset         record moved 1-3 m                           record ``offset``
wrong_height   record height off by > 3.5 m                 record ``height_mismatch``
split          one building, two records                    record ``merged``
merged         two buildings, one record                    record ``split``
============== ============================================ ==============================

(The issue defines ``split`` as one record covered by several detections and ``merged`` as
several records covered by one detection, hence the crossing of the last two rows.)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.crosscheck.api import CrosscheckResult

KIND_TO_CLASS = {
    "missing": ("detections", "new"),
    "demolished": ("records", "missing"),
    "offset": ("records", "offset"),
    "wrong_height": ("records", "height_mismatch"),
    "split": ("records", "merged"),
    "merged": ("records", "split"),
}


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


def score(result: CrosscheckResult, discrepancies_path: str | Path) -> dict[str, Any]:
    """Precision/recall per injected kind, drift error (m) and offset-vector errors (m).

    Detections must be the truth footprints with ``id`` = the truth building id (as str).
    """
    truth = json.loads(Path(discrepancies_path).read_text())
    entries = truth["discrepancies"]
    recs = result.records
    ids = result.report.ids
    out: dict[str, Any] = {"kinds": {}}
    for kind, (side, cls) in KIND_TO_CLASS.items():
        if kind == "missing":
            true = {str(b) for e in entries if e["kind"] == kind for b in e["building_ids"]}
        else:
            true = {e["record_id"] for e in entries if e["kind"] == kind}
        if cls == "height_mismatch":
            pred = set(ids.height_mismatch_records)
        elif side == "detections":
            pred = set(ids.detections[cls])
        else:
            pred = set(ids.records[cls])
        out["kinds"][kind] = _pr(pred, true)
    shift = truth.get("records_shift_m", [0.0, 0.0])
    d = result.report.drift
    if d.estimated:
        out["drift_m"] = [d.east_m, d.north_m]
        out["drift_error_m"] = float(np.hypot(d.east_m - shift[0], d.north_m - shift[1]))
    out["records_shift_m"] = shift
    # offset vectors of correctly found offset records against the injected ones
    by_id = recs.set_index("record_id")
    errs = [
        float(
            np.hypot(
                by_id.at[e["record_id"], "offset_e"] - e["offset_m"][0],
                by_id.at[e["record_id"], "offset_n"] - e["offset_m"][1],
            )
        )
        for e in entries
        if e["kind"] == "offset" and by_id.at[e["record_id"], "status"] == "offset"
    ]
    out["offset_vector_error_m_max"] = max(errs) if errs else None
    return out
