"""Segment-stage throughput at 0.1 m GSD: input Mpx/s, peak RSS, where the time goes.

    python bench/segment.py [--seed 1] [--extent-m 400] [--model building-rgbn-unet8]
                            [--fusion fused] [--tile-size-m 200] [--overlap-m 32] [--threads 2]

Runs the reference tile loop (:func:`pipeline.segmentation.tiles.segment_arrays`: padded tiles
-> segment_window -> footprints_from_mask) on a synthetic survey (generated into a cache
folder on first use) and reports input megapixels (survey pixels, i.e. tile cores) per
second, the padded pixels actually processed, the time per step and peak RSS. Reading the
COGs and writing the GeoPackage/COG are not included (the stage's I/O). The machine is shared:
say so with any number quoted.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

from pipeline.grid import WorkingGrid, make_tiles
from pipeline.sample import generate_sample
from pipeline.segmentation import SegmentParams, load_model
from pipeline.segmentation.tiles import segment_arrays
from pipeline.segmentation.train.data import read_survey


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--extent-m", type=float, default=400.0)
    ap.add_argument("--model", default="building-rgbn-unet8")
    ap.add_argument("--fusion", default="fused", choices=["fused", "model", "rule"])
    ap.add_argument("--tile-size-m", type=float, default=200.0)
    ap.add_argument("--overlap-m", type=float, default=32.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-bench-segment"))
    ap.add_argument("--repeat", type=int, default=2, help="best of N runs")
    a = ap.parse_args()

    folder = a.cache / f"seed{a.seed}_{a.extent_m:g}m"
    if not (folder / "dsm.tif").exists():
        generate_sample(folder, seed=a.seed, extent_m=a.extent_m, gsd_m=0.1)
    rasters, transform, crs = read_survey(folder)
    h, w = rasters["ndsm"].shape
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    card, session = load_model(a.model, threads=a.threads)
    params = SegmentParams(fusion=a.fusion)
    grid = WorkingGrid(crs=crs, transform=transform, width=w, height=h)
    tiles = make_tiles(grid, tile_size_m=a.tile_size_m, overlap_m=a.overlap_m)
    padded_px = sum(int(t.padded.width * t.padded.height) for t in tiles)
    best, best_profile, n = float("inf"), {}, 0
    for _ in range(a.repeat):
        profile: dict[str, float] = {}
        t0 = time.perf_counter()
        gdf, _ = segment_arrays(
            rasters,
            transform,
            crs,
            card=card,
            session=session,
            params=params,
            tile_size_m=a.tile_size_m,
            overlap_m=a.overlap_m,
            profile=profile,
        )
        dt = time.perf_counter() - t0
        if dt < best:
            best, best_profile, n = dt, profile, len(gdf)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    mpx = h * w / 1e6
    print(
        json.dumps(
            {
                "model": card.source,
                "fusion": a.fusion,
                "survey_mpx": round(mpx, 2),
                "padded_mpx": round(padded_px / 1e6, 2),
                "tiles": len(tiles),
                "tile_size_m": a.tile_size_m,
                "overlap_m": a.overlap_m,
                "seconds": round(best, 2),
                "input_mpx_per_s": round(mpx / best, 2),
                "padded_mpx_per_s": round(padded_px / 1e6 / best, 2),
                "buildings": n,
                "seconds_by_step": {k: round(v, 2) for k, v in best_profile.items()},
                "peak_rss_mb": round(rss),
                "rss_after_loading_inputs_mb": round(rss0),
                "ort_threads": a.threads,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
