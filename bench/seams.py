"""Shared walls at survey scale: :func:`share_walls` against GEOS's coverage cleaner alone.

    python bench/seams.py [--n 100000] [--repeat 3] [--variants share_walls,coverage_clean]

Builds ``--n`` footprints in terraced rows of 10 houses (8-12 m wide, 10 m deep, rows 20 m
apart, working CRS metres), with each house's walls moved as a one-by-one regularisation
moves them: the two houses' walls of a party wall meet at one end, and at the other each
moves on its own by up to +-0.25 m, so neighbours overlap in strips or leave wedge-shaped gaps
between them. Each variant runs in
a forked process; reported: wall seconds (median of ``--repeat`` after the first run), peak
RSS above the fork, and what is left of the defects: overlapping area (m2), footprints with
gaps narrower than 0.5 m to a neighbour (``shapely.coverage_invalid_edges``), and whether the
result is a valid coverage (no overlaps, shared edges vertex for vertex).

Variants: ``share_walls`` (the segment stage's merge step 5), ``coverage_clean``
(``shapely.coverage_clean(merge_strategy="max_area", gap_width=0.5)``: what a user would
reach for; it removes overlaps and closed gaps, not gaps open to the outside).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import time

import numpy as np
import shapely

from pipeline.segmentation.seams import share_walls

ROW = 10


def terraced_rows(n: int, seed: int = 0) -> np.ndarray:
    """``n`` footprints in rows of ``ROW`` terraced houses whose party walls disagree."""
    rng = np.random.default_rng(seed)
    rows = -(-n // ROW)
    width = rng.uniform(8.0, 12.0, (rows, ROW))
    x = np.concatenate([np.zeros((rows, 1)), np.cumsum(width, axis=1)], axis=1)
    # every party wall: the two houses' walls meet at one end (bottom or top, at random) and
    # the other end of each moves on its own: a wedge-shaped gap or a strip both claim
    jitter = rng.uniform(-0.25, 0.25, (rows, ROW + 1, 2, 2))  # wall, side (left/right), end
    fixed_end = rng.integers(0, 2, (rows, ROW + 1))
    r_idx, w_idx = np.indices(fixed_end.shape)
    jitter[r_idx, w_idx, :, fixed_end] = 0.0
    jitter[:, [0, -1]] = 0.0  # the row's outer walls stay put
    x0 = x[:, :-1, None] + jitter[:, :-1, 1]  # a house's left wall: right side of wall k
    x1 = x[:, 1:, None] + jitter[:, 1:, 0]  # its right wall: left side of wall k + 1
    y0 = (np.arange(rows) * 20.0)[:, None].repeat(ROW, axis=1)
    y1 = y0 + 10.0
    ring = np.stack(
        [
            np.stack([x0[..., 0], y0], -1),
            np.stack([x1[..., 0], y0], -1),
            np.stack([x1[..., 1], y1], -1),
            np.stack([x0[..., 1], y1], -1),
            np.stack([x0[..., 0], y0], -1),
        ],
        axis=2,
    ).reshape(-1, 5, 2)[:n]
    return shapely.polygons(ring)


def _defects(geoms: np.ndarray) -> dict[str, float | int | bool]:
    i, j = shapely.STRtree(geoms).query(geoms, predicate="overlaps")
    k = i < j
    gaps = ~shapely.is_empty(shapely.coverage_invalid_edges(geoms, gap_width=0.5))
    return {
        "overlap_m2": round(
            float(shapely.area(shapely.intersection(geoms[i[k]], geoms[j[k]])).sum()), 3
        ),
        "footprints_with_gaps_below_0.5m": int(gaps.sum()),
        "valid_coverage": bool(shapely.coverage_is_valid(geoms)),
    }


def _run(variant: str, geoms: np.ndarray, q: mp.Queue) -> None:
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    if variant == "share_walls":
        out = share_walls(geoms, 0.5)
    else:
        out = shapely.coverage_clean(geoms, gap_width=0.5, merge_strategy="max_area")
    seconds = time.perf_counter() - t0
    rss = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    q.put({"seconds": seconds, "peak_rss_above_fork_mb": round(rss, 1), **_defects(out)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--variants", default="share_walls,coverage_clean")
    a = ap.parse_args()
    geoms = terraced_rows(a.n)
    report: dict = {"footprints": len(geoms), "input": _defects(geoms), "variants": []}
    ctx = mp.get_context("fork")
    for variant in a.variants.split(","):
        runs = []
        for _ in range(a.repeat + 1):
            q = ctx.Queue()
            p = ctx.Process(target=_run, args=(variant, geoms, q))
            p.start()
            runs.append(q.get())
            p.join()
        timed = runs[1:] or runs
        report["variants"].append(
            {
                "variant": variant,
                "seconds_median": round(statistics.median(r["seconds"] for r in timed), 2),
                "seconds_all": [round(r["seconds"], 2) for r in timed],
                **{k: v for k, v in runs[-1].items() if k != "seconds"},
            }
        )
        print(json.dumps(report["variants"][-1]), flush=True)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
