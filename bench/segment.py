"""Segment-stage throughput at 0.1 m GSD: input Mpx/s, peak RSS, where the time goes.

    python bench/segment.py [--seed 1] [--extent-m 400] [--tile-size-m 200] [--overlap-m 16]
                            [--workers 2] [--repeat 3] [--variants fp32,int8,rule,legacy,stage-io]
                            [--inputs cog|sample] [--compression deflate|zstd|lzw]

Runs the segment stage's per-tile work (padded tile -> :func:`segment_window` ->
:func:`footprints_from_mask`, as :func:`pipeline.segmentation.tiles.segment_arrays` and the
stage's ``segment_tile`` do) on a synthetic survey (generated into a cache folder on first
use). Like the stage on its local dask cluster, tiles run in ``--workers`` forked
single-threaded processes (one onnxruntime session each, intra-op threads = cores / workers,
OpenCV likewise). Reported per variant: input megapixels (survey pixels = tile cores) per
second of wall time (median and best of ``--repeat`` runs after one warm-up), the time per
step summed over tiles (thread-CPU seconds in 1-thread workers, robust on a shared machine;
wall seconds otherwise), the workers' CPU seconds and the CPU-bound throughput they imply
(16 Mpx / (CPU s / cores)), peak RSS of the main process (holds the whole survey) and of the
largest worker (total, and above what it inherited at the fork), and ``os.getloadavg()``
before and after: the machine is shared, quote it.

Variants: ``fp32`` / ``int8`` (bundled U-Net, fused, large clipped windows), ``fp32-w384`` /
``int8-w384`` (384 px windows), ``rule`` (the nDSM rule, no model), ``window256`` (the card's
256 px windows batched 8, worker processes: isolates the window effect), ``legacy`` (card
windows, one process with 2 onnxruntime threads: the stage's old set-up), ``stage-io`` (the
stage's own ``segment_tile`` task: COG window reads, GeoJSON + uint8 probability GeoTIFF and
overview-pyramid writes, then its merge and probability-COG tasks, side by side on the two
workers after the tiles as the stage's scheduler runs them (until 2026-12-20 the bench ran them
one after the other in the main process: the shorter task's time more, 0.04-0.09 s);
``stage-io-int8`` / ``stage-io-35cm`` the same with the int8 model / the 0.35 m model). Only
the ``stage-io``
variants include I/O. They read the survey as working COGs written by the ingest stage's own
mosaic task (``--inputs cog``, codec ``--compression``, default the ingest stage's default;
cached beside the survey, keyed by codec, predictors and block size) or the sample's tiled
GeoTIFFs (``--inputs sample``, what this bench read before 2026-12-14); their per-step
profile adds the task's ``read`` and ``write_*`` steps.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from affine import Affine

from pipeline.grid import WorkingGrid, make_tiles
from pipeline.sample import generate_sample
from pipeline.segmentation import SegmentParams, footprints_from_mask, load_model, segment_window
from pipeline.segmentation.tiles import RECOMMENDED_OVERLAP_M
from pipeline.segmentation.train.data import read_survey

VARIANTS = {
    # name: (model, fusion, window: None = auto / "card", in worker processes)
    "fp32": ("building-rgbn-unet8", "fused", None, True),
    "int8": ("building-rgbn-unet8-int8", "fused", None, True),
    "rule": ("ndsm-rule", "rule", None, True),
    "window256": ("building-rgbn-unet8", "fused", "card", True),
    "int8-w384": ("building-rgbn-unet8-int8", "fused", 384, True),
    "fp32-w384": ("building-rgbn-unet8", "fused", 384, True),
    "legacy": ("building-rgbn-unet8", "fused", "card", False),
    # the stage's own tile task (COG window reads, GeoJSON + GeoTIFF writes) and its merge
    "stage-io": ("building-rgbn-unet8", "fused", None, True),
    "stage-io-int8": ("building-rgbn-unet8-int8", "fused", None, True),
    "stage-io-35cm": ("building-rgbn-unet8-35cm", "fused", None, True),
}

_SURVEY: dict[str, Any] = {}  # set before forking: workers inherit the arrays (copy-on-write)


def _init_worker(threads: int) -> None:
    import cv2

    from pipeline.segmentation import segment

    cv2.setNumThreads(threads)
    os.environ["TWIN_ORT_THREADS"] = str(threads)  # the stage's task resolves its threads so
    # steps in CPU seconds of the worker's thread (1-thread onnxruntime runs in it)
    segment.PROFILE_CLOCK = time.thread_time if threads == 1 else time.perf_counter
    _SURVEY["threads"] = threads
    # a forked worker starts with the parent's RSS (the survey's pages, shared copy-on-write)
    _SURVEY["rss0_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _tile(args: tuple[int, str]) -> dict[str, Any]:
    """One tile in a worker: returns timings, CPU time, RSS, footprint count."""
    i, variant = args
    if variant.startswith("stage-io"):
        return _stage_tile(i, VARIANTS[variant][0])
    model, fusion, window, _ = VARIANTS[variant]
    r, t, crs, tiles, grid = (_SURVEY[k] for k in ("rasters", "transform", "crs", "tiles", "grid"))
    tile = tiles[i]
    card, session = load_model(model, threads=_SURVEY.get("threads"))
    params = SegmentParams(fusion=fusion)
    prof: dict[str, float] = {}
    clock = time.thread_time if _SURVEY.get("threads") == 1 else time.perf_counter
    c0, k0 = time.process_time(), clock()
    pw = tile.padded
    rs = slice(int(pw.row_off), int(pw.row_off + pw.height))
    cs = slice(int(pw.col_off), int(pw.col_off + pw.width))
    keys = ("ndsm", "dsm") if fusion == "rule" else ("ortho", "ndsm", "dsm")
    # contiguous copies, as a window read from the COGs would be
    win = {k: np.ascontiguousarray(r[k][..., rs, cs]) for k in keys}
    prof["window_copy"] = clock() - k0
    wt = t * Affine.translation(pw.col_off, pw.row_off)
    p, labels = segment_window(
        win,
        wt,
        card=card,
        session=session,
        params=params,
        profile=prof,
        window_px=card.window_px if window == "card" else window,
    )
    k1 = clock()
    gdf = footprints_from_mask(
        labels,
        p,
        None,
        wt,
        params=params,
        core_bounds=tile.core_bounds(grid),
        source=card.source,
        crs=crs,
    )
    prof["vectorise"] = clock() - k1
    return {
        "profile": prof,
        "cpu_s": time.process_time() - c0,
        "buildings": len(gdf),
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss0_mb": _SURVEY.get("rss0_mb", 0.0),
    }


def _stage_tile(i: int, model: str) -> dict[str, Any]:
    """One tile through the stage's task function (reads the COGs, writes its outputs)."""
    from pipeline.grid import window_tuple
    from pipeline.stages.segment import segment_tile

    tile, out = _SURVEY["tiles"][i], _SURVEY["stage_dir"]
    levels = _SURVEY["stage_levels"]
    clock = time.thread_time if _SURVEY.get("threads") == 1 else time.perf_counter
    prof: dict[str, float] = {}
    c0, t0 = time.process_time(), clock()
    res = segment_tile(
        rasters=_SURVEY["stage_rasters"],
        grid=_SURVEY["grid"].to_dict(),
        padded=window_tuple(tile.padded),
        core=window_tuple(tile.core),
        params={**_SURVEY["stage_params"], "model": model},
        footprints_path=str(out / f"{i}.geojson"),
        probability_path=str(out / f"{i}.tif"),
        overview_paths=[str(out / f"{i}.ovr{k}.tif") for k in range(1, levels + 1)],
        profile=prof,
    )
    return {
        "profile": {"segment_tile": clock() - t0, **prof},
        "cpu_s": time.process_time() - c0,
        "buildings": res["buildings"],
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss0_mb": _SURVEY.get("rss0_mb", 0.0),
    }


def _stage_final(task: str, n_tiles: int) -> dict[str, float]:
    """One of the stage's two last tasks, wall seconds: ``merge`` (stitch the tiles'
    footprints) or ``probability_cog`` (assemble the probability COG). The stage yields them
    together, so they run side by side on two workers (``_run`` does the same)."""
    from pipeline.grid import window_tuple
    from pipeline.stages.segment import probability_cog, pyramid_windows, segment_merge

    out, tiles, levels = _SURVEY["stage_dir"], _SURVEY["tiles"], _SURVEY["stage_levels"]
    grid = _SURVEY["grid"]
    t0 = time.perf_counter()
    if task == "merge":
        segment_merge(
            tiles=[str(out / f"{i}.geojson") for i in range(n_tiles)],
            cores=[t.core_bounds(grid) for t in tiles[:n_tiles]],
            windows=[t.padded_bounds(grid) for t in tiles[:n_tiles]],
            crs_wkt=_SURVEY["crs"],
            out_path=str(out / "buildings.gpkg"),
        )
    else:
        probability_cog(
            chunks=[(str(out / f"{i}.tif"), window_tuple(tiles[i].core)) for i in range(n_tiles)],
            grid=_SURVEY["grid"].to_dict(),
            out_path=str(out / "building_probability.tif"),
            overview_chunks=[
                [
                    (
                        str(out / f"{i}.ovr{k + 1}.tif"),
                        pyramid_windows(window_tuple(t.core), levels)[k],
                    )
                    for i, t in enumerate(tiles[:n_tiles])
                ]
                for k in range(levels)
            ]
            or None,
        )
    return {task: time.perf_counter() - t0}


def _run(pool: Any, variant: str, n_tiles: int) -> tuple[float, list[dict[str, Any]]]:
    t0 = time.perf_counter()
    jobs = [(i, variant) for i in range(n_tiles)]
    res = pool.map(_tile, jobs, chunksize=1) if pool is not None else [_tile(j) for j in jobs]
    if variant.startswith("stage-io"):
        finals = ("merge", "probability_cog")
        if pool is not None:  # side by side, as the stage's scheduler runs them
            jobs = [pool.apply_async(_stage_final, (k, n_tiles)) for k in finals]
            prof = {k: v for j in jobs for k, v in j.get().items()}
        else:
            prof = {k: v for f in finals for k, v in _stage_final(f, n_tiles).items()}
        res.append({"profile": prof, "cpu_s": 0.0, "buildings": 0})
        res[-1].update(rss_mb=0.0, rss0_mb=0.0)
    return time.perf_counter() - t0, res


def bench_variant(variant: str, a: argparse.Namespace, n_tiles: int, mpx: float) -> dict:
    in_workers = VARIANTS[variant][3]
    load0 = os.getloadavg()
    if in_workers:
        threads = max(1, a.cores // a.workers)
        pool = mp.get_context("fork").Pool(a.workers, _init_worker, (threads,))
        n_proc, ort_threads = a.workers, threads
    else:
        _init_worker(a.cores)
        pool, n_proc, ort_threads = None, 1, a.cores
    try:
        _run(pool, variant, n_tiles)  # warm-up: sessions load once per process
        runs = [_run(pool, variant, n_tiles) for _ in range(a.repeat)]
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    walls = [w for w, _ in runs]
    steps: dict[str, list[float]] = {}
    for _, res in runs:
        tot: dict[str, float] = {}
        for r in res:
            for k, v in r["profile"].items():
                tot[k] = tot.get(k, 0.0) + v
        for k, v in tot.items():
            steps.setdefault(k, []).append(v)
    med = statistics.median(walls)
    cpu = statistics.median([sum(r["cpu_s"] for r in res) for _, res in runs])
    return {
        "variant": variant,
        "model": VARIANTS[variant][0],
        "processes": n_proc,
        "ort_threads_per_process": ort_threads,
        "seconds_median": round(med, 2),
        "seconds_all": [round(w, 2) for w in walls],
        "input_mpx_per_s_median": round(mpx / med, 2),
        "input_mpx_per_s_best": round(mpx / min(walls), 2),
        "step_clock": "thread CPU" if in_workers and ort_threads == 1 else "wall",
        # summed over tiles
        "seconds_by_step_median": {k: round(statistics.median(v), 3) for k, v in steps.items()},
        "worker_cpu_s_median": round(cpu, 2),
        # what the wall time would be with the cores to ourselves and perfect tile balance
        "cpu_bound_input_mpx_per_s": round(mpx / (cpu / min(a.cores, n_proc * ort_threads)), 2),
        "buildings": sum(r["buildings"] for r in runs[0][1]),
        "peak_rss_worker_mb": round(max(r["rss_mb"] for _, res in runs for r in res)),
        "peak_rss_worker_above_fork_mb": round(
            max(r["rss_mb"] - r["rss0_mb"] for _, res in runs for r in res)
        ),
        "loadavg_before": [round(x, 2) for x in load0],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }


def _working_cogs(folder: Path, compression: str) -> dict[str, str]:
    """The survey as the ingest stage writes its working COGs (its own mosaic task), cached."""
    from pipeline.config import IngestParams
    from pipeline.io.cog import use_predictor
    from pipeline.stages.ingest import LAYERS, ingest_mosaic

    # the cache key holds what shapes the decoding cost: codec, predictors, block size
    params = {"compression": compression, "cog_blocksize_px": IngestParams().cog_blocksize_px}
    pred = "".join("p" if use_predictor(d, compression) else "n" for d in ("uint8", "float32"))
    cache = folder / f"working-{compression}-{pred}-{params['cog_blocksize_px']}"
    sources = {"ortho": "odm_orthophoto.tif", "ndsm": "ndsm.tif", "dsm": "dsm.tif"}
    out = {}
    for layer, name in sources.items():
        path = cache / Path(LAYERS[layer][0]).name
        if not path.exists():
            cache.mkdir(exist_ok=True)
            g = _SURVEY["grid"]
            ingest_mosaic(
                layer=layer,
                chunks=[(str(folder / name), (0, 0, g.width, g.height))],
                grid=g.to_dict(),
                out_path=str(path),
                params=params,
            )
        out[layer] = str(path)
    return out


def _prepare_stage(
    folder: Path, rasters: dict, transform: Affine, crs: str, inputs: str, compression: str
) -> None:
    """Working-grid rasters for the stage's task: ingest-like working COGs (``inputs`` "cog")
    or the sample's own tiled GeoTIFFs plus an nDSM ("sample", the bench before 2026-12-14)."""
    import tempfile

    from pipeline.config import SegmentStageParams
    from pipeline.grid import window_tuple
    from pipeline.io.cog import write_geotiff
    from pipeline.stages.segment import pyramid_levels

    ndsm = folder / "ndsm.tif"
    if not ndsm.exists():
        write_geotiff(ndsm, rasters["ndsm"][None], crs_wkt=crs, transform=transform, nodata=-9999.0)
    if inputs == "cog":
        _SURVEY["stage_rasters"] = _working_cogs(folder, compression)
    else:
        _SURVEY["stage_rasters"] = {
            "ortho": str(folder / "odm_orthophoto.tif"),
            "ndsm": str(ndsm),
            "dsm": str(folder / "dsm.tif"),
        }
    _SURVEY["stage_params"] = SegmentStageParams().model_dump(mode="json")
    cores = [window_tuple(t.core) for t in _SURVEY["tiles"]]
    _SURVEY["stage_levels"] = pyramid_levels(_SURVEY["grid"], cores)  # as the stage plans it
    _SURVEY["stage_dir"] = Path(tempfile.mkdtemp(prefix="twin-bench-segment-stage-"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--extent-m", type=float, default=400.0)
    ap.add_argument("--tile-size-m", type=float, default=200.0)
    ap.add_argument(
        "--overlap-m",
        type=float,
        default=RECOMMENDED_OVERLAP_M,
        help="tile margin (default: the stage's, stages.segment.overlap_m)",
    )
    ap.add_argument("--workers", type=int, default=2, help="tile processes (stage: one per core)")
    ap.add_argument("--cores", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--variants", default="fp32,int8,rule,legacy,stage-io")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-bench-segment"))
    ap.add_argument("--repeat", type=int, default=3, help="timed runs after one warm-up")
    ap.add_argument(
        "--inputs",
        choices=("cog", "sample"),
        default="cog",
        help="stage-io reads: working COGs as ingest writes them, or the sample's GeoTIFFs",
    )
    ap.add_argument(
        "--compression",
        default=None,
        choices=("deflate", "zstd", "lzw"),
        help="codec of the working COGs (default: the ingest stage's default)",
    )
    ap.add_argument(
        "--model",
        default=None,
        help="run the variants of the bundled fp32 model with this model (name or .onnx path)",
    )
    a = ap.parse_args()
    if a.model:  # workers fork after this, so they see the substitution
        for k, v in VARIANTS.items():
            if v[0] == "building-rgbn-unet8":
                VARIANTS[k] = (a.model, *v[1:])

    folder = a.cache / f"seed{a.seed}_{a.extent_m:g}m"
    if not (folder / "dsm.tif").exists():
        generate_sample(folder, seed=a.seed, extent_m=a.extent_m, gsd_m=0.1)
    rasters, transform, crs = read_survey(folder)
    h, w = rasters["ndsm"].shape
    grid = WorkingGrid(crs=crs, transform=transform, width=w, height=h)
    tiles = make_tiles(grid, tile_size_m=a.tile_size_m, overlap_m=a.overlap_m)
    _SURVEY.update(rasters=rasters, transform=transform, crs=crs, tiles=tiles, grid=grid)
    if a.compression is None:
        # imported after the survey is loaded: pipeline.config's imports (~60 MB) would
        # otherwise raise the main process's peak RSS during the load
        from pipeline.config import IngestParams

        a.compression = IngestParams().compression
    if any(v.startswith("stage-io") for v in a.variants.split(",")):
        _prepare_stage(folder, rasters, transform, crs, a.inputs, a.compression)
    padded_px = sum(int(t.padded.width * t.padded.height) for t in tiles)
    mpx = h * w / 1e6
    out = {
        "survey": f"seed {a.seed}, {a.extent_m:g} m at 0.1 m",
        "survey_mpx": round(mpx, 2),
        "padded_mpx": round(padded_px / 1e6, 2),
        "tiles": len(tiles),
        "tile_size_m": a.tile_size_m,
        "overlap_m": a.overlap_m,
        "cores": a.cores,
        "repeat": a.repeat,
        "stage_inputs": f"working COGs, {a.compression}" if a.inputs == "cog" else "sample",
        "peak_rss_main_after_loading_mb": round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        ),
        "variants": [],
    }
    # in-process variants last: forking after onnxruntime/OpenCV threads ran in this process
    # can deadlock the children
    for v in sorted(a.variants.split(","), key=lambda v: not VARIANTS[v][3]):
        out["variants"].append(bench_variant(v, a, len(tiles), mpx))
        print(json.dumps(out["variants"][-1]), flush=True)
    out["peak_rss_main_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    if "stage_dir" in _SURVEY:  # the stage task's outputs (~20 MB a run)
        shutil.rmtree(_SURVEY["stage_dir"], ignore_errors=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
