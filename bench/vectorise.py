"""Vectorising and regularising footprints: what the second regularisation axis costs.

    python bench/vectorise.py [--seed 1] [--extent-m 400] [--repeat 7] [--notch 0.05]

The sample's truth footprints (``twin sample``, cached under ``--cache``) are burnt into an
instance raster at 0.1 m (working CRS), and a fraction ``--notch`` of their boundary pixels
is knocked out (the corner and edge pixels a segmentation misses). :func:`outlines` then
vectorises them, one variant at a time, in this process:

* ``simplify``: Douglas-Peucker only (``regularise_outline=False``);
* ``one-axis``: squared to the dominant orientation alone (the regularisation before
  2026-12-21);
* ``two-axes-overlay``: both axes, the closer outline picked by its symmetric-difference area
  with the pixel outline (a GEOS overlay per candidate: what one would write first);
* ``two-axes`` (the stage's): both axes, picked by :func:`outline_misfit`.

Reported per variant: CPU seconds of one call (median of ``--repeat``), peak RSS of the
process, and the outlines' fit to the truth: median symmetric difference (m2) and
median orientation error of the outline's minimum rotated rectangle (degrees).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import time
from contextlib import nullcontext
from pathlib import Path
from unittest import mock

import geopandas as gpd
import numpy as np
import rasterio.features
import shapely
from affine import Affine
from scipy import ndimage

from pipeline.sample import generate_sample
from pipeline.segmentation import SegmentParams, vectorise
from pipeline.segmentation.vectorise import outlines, rectangle_orientation

GSD_M = 0.1
STAGE = SegmentParams()  # the stage's outline settings (0.2 m, 0.5 m, 15 deg by default)


def notched_labels(
    footprints: np.ndarray, notch: float, seed: int = 0
) -> tuple[np.ndarray, Affine]:
    """Instance raster (int32, label i + 1 for footprint i) at ``GSD_M``, boundary notched."""
    x0, y0, x1, y1 = shapely.total_bounds(footprints)
    t = Affine(GSD_M, 0, math.floor(x0) - 2, 0, -GSD_M, math.ceil(y1) + 2)
    shape = (int((y1 - y0) / GSD_M) + 60, int((x1 - x0) / GSD_M) + 60)
    labels = rasterio.features.rasterize(
        ((g, i + 1) for i, g in enumerate(footprints)), out_shape=shape, transform=t, dtype="int32"
    )
    edge = (labels > 0) & ~ndimage.binary_erosion(labels > 0)
    ys, xs = np.nonzero(edge)
    pick = np.random.default_rng(seed).random(len(ys)) < notch
    labels[ys[pick], xs[pick]] = 0
    return labels, t


def _overlay_misfit(polys: list, reference: shapely.Polygon) -> np.ndarray:
    return shapely.area(shapely.symmetric_difference(np.array(polys, dtype=object), reference))


def _one_axis(reference: shapely.Polygon) -> float:
    return math.nan  # regularise skips an axis that does not differ from the dominant one


VARIANTS = {
    "simplify": (False, None),
    "one-axis": (True, ("rectangle_orientation", _one_axis)),
    "two-axes-overlay": (True, ("outline_misfit", _overlay_misfit)),
    "two-axes": (True, None),
}


def run_variant(name: str, labels: np.ndarray, t: Affine, truth: np.ndarray, repeat: int) -> dict:
    regularise_outline, patch = VARIANTS[name]
    ctx = mock.patch.object(vectorise, patch[0], patch[1]) if patch else nullcontext()
    times = []
    with ctx:
        for _ in range(repeat):
            start = time.process_time()
            polys, keys = outlines(
                labels,
                t,
                simplify_m=STAGE.simplify_m,
                regularise_outline=regularise_outline,
                tolerance_m=STAGE.regularise_tolerance_m,
                right_angle_tolerance_deg=STAGE.right_angle_tolerance_deg,
            )
            times.append(time.process_time() - start)
    ref = truth[keys - 1]
    out = np.array(polys, dtype=object)
    sym = shapely.area(shapely.symmetric_difference(out, ref))
    angle = [
        abs((math.degrees(rectangle_orientation(p) - rectangle_orientation(r)) + 45) % 90 - 45)
        for p, r in zip(out, ref, strict=True)
    ]
    return {
        "variant": name,
        "footprints": len(polys),
        "cpu_s_median": round(statistics.median(times), 3),
        "cpu_s_all": [round(x, 3) for x in times],
        "sym_diff_to_truth_m2_median": round(float(np.median(sym)), 3),
        "orientation_error_deg_median": round(float(np.median(angle)), 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--extent-m", type=float, default=400.0)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--notch", type=float, default=0.05, help="share of boundary pixels lost")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-bench-segment"))
    a = ap.parse_args()
    folder = a.cache / f"seed{a.seed}_{a.extent_m:g}m"
    if not (folder / "truth" / "buildings.geojson").exists():
        generate_sample(folder, seed=a.seed, extent_m=a.extent_m, gsd_m=GSD_M)
    truth = gpd.read_file(folder / "truth" / "buildings.geojson").geometry.to_numpy()
    labels, t = notched_labels(truth, a.notch)
    for name in a.variants.split(","):
        print(json.dumps(run_variant(name, labels, t, truth, a.repeat)), flush=True)


if __name__ == "__main__":
    main()
