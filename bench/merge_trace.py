"""Trace the cross-check's segmentation-merge errors to the truth buildings of their detection,
and say what in the sample scene could have told those buildings apart.

Usage: python bench/merge_trace.py LOG [LOG ...] --work DIR [--work DIR ...]

``LOG``: the output of ``bench/crosscheck.py pipeline ... -v`` (its error rows); ``DIR``: that
run's ``--work`` folder, which keeps each seed's sample and run (``s{seed}_*/``). For every
detection blamed for a ``segmentation:merged`` error, the truth buildings it covers (at least
half of each) are read from the sample's ``truth/buildings.geojson``, and their roofs from the
sample's scene (``make_scene`` again, on the sample's DSM bounds). The closest pair of them is
put in the first class that fits:

* ``gap``: more than 0.3 m between them (not terraced);
* ``forms``: different roof forms (pitched = gable/hip, shed, flat; a multi-level roof is flat);
* ``colours``: roof chromaticities (r, g, b) / (r + g + b) of their base colours at least 0.05
  apart (Euclidean, as the re-merge measures it; the colour-edge cut's step), or ``colours
  (slight)`` 0.02-0.05 (between the re-merge's limit and that step);
* ``none``: one material and one form: what the generator also draws as one multi-level
  building.

Prints each event and the counts per class (events and errors). docs/crosscheck.md quotes it.
"""

from __future__ import annotations

import argparse
import ast
import functools
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import geopandas as gpd
import numpy as np
import rasterio
import shapely

from pipeline.sample.scene import make_scene

FORM = {"gable": "pitched", "hip": "pitched", "shed": "shed", "flat": "flat", "multi-level": "flat"}
GAP_M = 0.3  # farther apart than this: not a terraced pair
CHROMA_EDGE = 0.05  # the colour-edge cut's step (split_chroma_step)
CHROMA_MERGE = 0.02  # the material re-merge's limit (merge_chroma_max)


@dataclass(frozen=True)
class MergeError:
    seed: int
    detection: str  # id of the detection covering the truth building
    kind: str  # the injected kind the error is counted under
    error: str  # FP or FN
    record: str


def merge_errors(lines: Iterable[str]) -> list[MergeError]:
    """The ``segmentation:merged`` error rows of a ``crosscheck.py pipeline -v`` log."""
    out = []
    for line in lines:
        if not line.startswith("   {") or "segmentation:merged" not in line:
            continue
        row = ast.literal_eval(line.strip())
        if row["cause"] != "segmentation:merged":
            continue
        views = [
            ast.literal_eval(m.group(1)) for m in re.finditer(r"b\d+: (\{[^}]*\})", row["detail"])
        ]
        view = next(v for v in views if v["cause"] == "segmentation:merged")
        out.append(MergeError(row["seed"], view["main"], row["kind"], row["error"], row["id"]))
    return out


def _chromaticity(rgb: tuple[float, float, float]) -> np.ndarray:
    c = np.asarray(rgb, float)
    return c / c.sum()


@functools.cache
def _sample(
    sample: Path, seed: int
) -> tuple[gpd.GeoDataFrame, gpd.GeoDataFrame, dict[int, tuple[float, float, float]]]:
    """A sample's detections, truth footprints and roof base colours per truth building id
    (read and drawn once per seed: a seed can hold several merge events)."""
    dets = gpd.read_file(sample / "out" / "buildings.gpkg", layer="buildings")
    truth = gpd.read_file(sample / "truth" / "buildings.geojson")
    with rasterio.open(sample / "dsm.tif") as src:
        b = src.bounds
    scene = make_scene(seed, b.left, b.bottom, b.right - b.left)
    return dets, truth, {x.id: x.colour for x in scene.buildings}


def classify_event(sample: Path, seed: int, detection: str) -> tuple[str, str]:
    """Class of one merge event and a description of its closest truth pair."""
    dets, truth, colour = _sample(sample, seed)
    geom = dets.loc[dets["id"] == detection, "geometry"]
    if geom.empty:
        return "detection not found", ""
    t = truth.geometry.to_numpy()
    cover = shapely.area(shapely.intersection(t, geom.iloc[0])) / shapely.area(t)
    under = truth[cover >= 0.5].reset_index(drop=True)
    if len(under) < 2:
        return "fewer than two truth buildings under it", ""
    gaps = [
        (under.geometry[i].distance(under.geometry[j]), i, j)
        for i in range(len(under))
        for j in range(i + 1, len(under))
    ]
    gap, i, j = min(gaps)
    a, c = under.iloc[i], under.iloc[j]
    forms = (FORM[a.roof_type], FORM[c.roof_type])
    chroma = float(np.linalg.norm(_chromaticity(colour[a.id]) - _chromaticity(colour[c.id])))
    desc = (
        f"{len(under)} truth buildings; closest b{a.id} / b{c.id}: gap {gap:.2f} m, "
        f"{a.roof_type} / {c.roof_type}, chroma {chroma:.3f}, heights "
        f"{a.height:.1f} / {c.height:.1f} m"
    )
    if gap > GAP_M:
        return "gap", desc
    if forms[0] != forms[1]:
        return "forms", desc
    if chroma >= CHROMA_EDGE:
        return "colours", desc
    if chroma >= CHROMA_MERGE:
        return "colours (slight)", desc
    return "none", desc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--work", action="append", type=Path, required=True)
    args = ap.parse_args()
    errors = [e for log in args.logs for e in merge_errors(log.read_text().splitlines())]
    events: dict[tuple[int, str], list[MergeError]] = {}
    for e in errors:
        events.setdefault((e.seed, e.detection), []).append(e)
    counts: dict[str, list[int]] = {}
    for (seed, det), errs in sorted(events.items()):
        sample = next(p for w in args.work for p in w.glob(f"s{seed}_*") if p.is_dir())
        cls, desc = classify_event(sample, seed, det)
        n = counts.setdefault(cls, [0, 0])
        n[0] += 1
        n[1] += len(errs)
        kinds = ", ".join(f"{e.kind} {e.error} {e.record}" for e in errs)
        print(f"{seed} {det}: {cls}; {desc}; errors: {kinds}")
    print(f"\n{len(errors)} merge errors in {len(events)} events, by what tells them apart:")
    for cls, (n_events, n_errors) in sorted(counts.items(), key=lambda kv: -kv[1][1]):
        print(f"  {cls}: {n_events} events ({n_errors} errors)")


if __name__ == "__main__":
    main()
