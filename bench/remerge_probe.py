"""Probe: which cues tell the parts of one building from two touching buildings at the
material re-merge of the fused model path?

Usage: python bench/remerge_probe.py [--seeds 1902,1903,2000,2001,2002,2003,2004]
                                     [--cache /tmp/twin-bench-segment/test] [--json OUT]

Runs the segmentation (bundled RGB + nDSM model, ``fusion="fused"``, the reference tile loop
``segment_arrays``) on 400 m samples of the segmentation's validation seeds (never test seeds)
and wraps ``remerge.merge_same_material``: for every touching pair of parts it is given, the
pair's truth (the majority truth building under each part, rasterised on the model grid), whether
the re-merge joined it, both parts' roof form (``roof_forms``: 1 pitched, 0 flat), the distance
of their sunlit chromaticities (``sunlit_chroma``, what the re-merge thresholds at
``merge_chroma_max``) and the sunlit brightness ratio ``|ln(b90_a / b90_b)|`` (90th percentile of
r + g + b per part). Tiles overlap, so a pair seen by two windows counts twice.

Prints, for the joined pairs: how many are one building and how many two; the two groups'
brightness and chromaticity ranges; how many correct flat-flat joins fall in the wrong joins'
brightness range; and how many correct joins lie above the wrong joins' smallest chromaticity
distance. docs/crosscheck.md ("Merged and split buildings") quotes its output.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
from affine import Affine
from rasterio.features import rasterize

import pipeline.segmentation.remerge as remerge
import pipeline.segmentation.tiles as tiles
from pipeline.sample import generate_sample
from pipeline.segmentation import SegmentParams, load_model
from pipeline.segmentation.colour import sunlit_chroma
from pipeline.segmentation.labels import label_quantile, touching_pairs
from pipeline.segmentation.train.data import read_survey

_WINDOW: dict[str, Any] = {}  # the window being segmented: transform, shape, truth, seed
_PAIRS: list[dict[str, Any]] = []


def _segment_window(rasters: Any, transform: Affine, **kw: Any) -> Any:
    _WINDOW.update(transform=transform, shape=rasters["ndsm"].shape)
    return _SEGMENT_WINDOW(rasters, transform, **kw)


def _majority(labels: np.ndarray, truth_id: np.ndarray, n: int) -> np.ndarray:
    """Per label, the truth id covering most of its pixels (0: mostly no building)."""
    idx = np.flatnonzero(labels)
    key = labels.ravel()[idx].astype(np.int64) * (int(truth_id.max()) + 1) + truth_id.ravel()[idx]
    keys, counts = np.unique(key, return_counts=True)
    lab, tid = np.divmod(keys, int(truth_id.max()) + 1)
    best = np.zeros(n, np.int64)
    most = np.zeros(n, np.int64)
    for k, t, c in zip(lab, tid, counts, strict=True):
        if c > most[k]:
            most[k], best[k] = c, t
    return best


def _merge_same_material(
    labels: np.ndarray, rgb: np.ndarray, chroma_max: float, *args: Any
) -> np.ndarray:
    # positional as merge_building_parts passes them: pitched, tilt, tilt_max, shadow, ridge, units
    pitched, units = args[0] if args else None, args[5] if len(args) > 5 else None
    joined: list[np.ndarray] = []

    def merge_pairs(lab: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        joined.append(pairs)
        return _MERGE_PAIRS(lab, pairs)

    remerge.merge_pairs = merge_pairs
    try:
        out = _MERGE_SAME_MATERIAL(labels, rgb, chroma_max, *args)
    finally:
        remerge.merge_pairs = _MERGE_PAIRS
    if not joined:
        return out
    pairs = touching_pairs(labels)
    rows, cols = _WINDOW["shape"]
    model_t = _WINDOW["transform"] * Affine.scale(cols / labels.shape[1], rows / labels.shape[0])
    truth = _WINDOW["truth"]
    truth_id = rasterize(
        zip(truth.geometry, truth["id"], strict=True),
        out_shape=labels.shape,
        transform=model_t,
        dtype="int32",
    )
    n = int(labels.max()) + 1
    owner = _majority(labels, truth_id, n)
    bright = np.nan_to_num(np.asarray(rgb, np.float32), nan=0.0).sum(0)
    b90 = label_quantile(labels, bright, 0.9, fill=0.0, n=n)
    chroma = sunlit_chroma(labels, rgb, units)
    merged = {tuple(sorted(p)) for p in np.asarray(joined[0]).tolist()}
    for a, b in pairs.tolist():
        _PAIRS.append(
            {
                "seed": _WINDOW["seed"],
                "truth": [int(owner[a]), int(owner[b])],
                "joined": (min(a, b), max(a, b)) in merged,
                "flat": bool(pitched is not None and pitched[a] == 0 and pitched[b] == 0),
                "chroma": float(np.linalg.norm(chroma[a] - chroma[b])),
                "brightness": float(abs(np.log(max(b90[a], 1.0) / max(b90[b], 1.0)))),
            }
        )
    return out


_SEGMENT_WINDOW = tiles.segment_window
_MERGE_SAME_MATERIAL = remerge.merge_same_material
_MERGE_PAIRS = remerge.merge_pairs


def summarise(pairs: list[dict[str, Any]]) -> dict[str, Any]:
    joined = [p for p in pairs if p["joined"] and min(p["truth"]) > 0]
    one = [p for p in joined if p["truth"][0] == p["truth"][1]]
    two = [p for p in joined if p["truth"][0] != p["truth"][1]]
    if not one or not two:
        return {"joined_one_building": len(one), "joined_two_buildings": len(two)}
    b_two = [p["brightness"] for p in two]
    c_two = [p["chroma"] for p in two]
    b_one_flat = np.array([p["brightness"] for p in one if p["flat"]])
    c_one = np.array([p["chroma"] for p in one])
    lo, hi = min(b_two), max(b_two)
    return {
        "joined_one_building": len(one),
        "joined_one_building_flat": int(b_one_flat.size),
        "joined_two_buildings": len(two),
        "two_building_events": len({(p["seed"], *sorted(p["truth"])) for p in two}),
        "brightness_two": [round(lo, 3), round(hi, 3)],
        "brightness_one_flat_in_that_range": int(((b_one_flat >= lo) & (b_one_flat <= hi)).sum()),
        "brightness_one_flat_above_its_low_end": int((b_one_flat >= lo).sum()),
        "brightness_one_flat_max": round(float(b_one_flat.max()), 3),
        "chroma_two": [round(min(c_two), 4), round(max(c_two), 4)],
        "chroma_one_median": round(float(np.median(c_one)), 4),
        "chroma_one_above_two_min": int((c_one >= min(c_two)).sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1902,1903,2000,2001,2002,2003,2004")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-bench-segment/test"))
    ap.add_argument("--json", type=Path, default=None, help="write every pair here")
    a = ap.parse_args()
    tiles.segment_window = _segment_window
    remerge.merge_same_material = _merge_same_material
    card, session = load_model("building-rgbn-unet8")
    params = SegmentParams(fusion="fused")
    for seed in (int(s) for s in a.seeds.split(",")):
        folder = a.cache / f"s{seed}"
        if not (folder / "dsm.tif").exists():
            generate_sample(folder, seed=seed, extent_m=400.0, gsd_m=0.1)
        rasters, transform, crs = read_survey(folder)
        _WINDOW.update(seed=seed, truth=gpd.read_file(folder / "truth" / "buildings.geojson"))
        tiles.segment_arrays(rasters, transform, crs, card=card, session=session, params=params)
    if a.json:
        a.json.write_text(json.dumps(_PAIRS))
    print(json.dumps(summarise(_PAIRS), indent=1))


if __name__ == "__main__":
    main()
