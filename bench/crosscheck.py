"""Benchmarks of the records cross-check.

Modes:

- ``speed``: N synthetic detections against ~N synthetic records (default 100 000): median
  seconds and peak RSS of the whole cross-check, of its overlap step, and of the same overlap
  step with ``geopandas.overlay`` (what a user would otherwise write), each run in its own
  process, variants alternating.
- ``accuracy``: samples from ``pipeline.sample.generate_sample`` for the given seeds, with the
  TRUTH footprints (and truth heights) as detections, scored against
  ``truth/discrepancies.json`` (precision/recall per kind, drift error).
- ``pipeline``: samples (0.1 m) for unseen seeds with the records shift, the REAL pipeline
  (``twin run``: ingest, tile, segment, heights, crosscheck) on each, scored against
  ``truth/discrepancies.json`` with the pipeline's own detections; every error is attributed
  to the segmentation, the heights or the cross-check (``pipeline.crosscheck.diagnose``).
  Seeds run one after the other; ``--reuse`` keeps the detections (``stages/heights``) of an
  earlier run and reruns only the crosscheck stage's task (for iterating on the cross-check).
- ``realdata``: records vs crude nDSM blobs on Alexandria (the pipeline's own detections:
  ``twin workflow alexandria && twin run alexandria.yaml``).

Usage: ``python bench/crosscheck.py speed [--n 100000] [--repeat 3]``,
``python bench/crosscheck.py accuracy [--seeds 101-110] [--shift 1.2,-0.7]``,
``python bench/crosscheck.py pipeline --seeds 301-305 --shift 1.2,-0.7 [--work /tmp/xc]``,
``python bench/crosscheck.py realdata [--data ../shared/data]``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import shapely

from pipeline.crosscheck import CrosscheckParams, RecordsMapping, crosscheck, read_records
from pipeline.crosscheck.coverage import coverage_from_raster
from pipeline.crosscheck.matching import overlaps, translate_each
from pipeline.crosscheck.records import RecordSet
from pipeline.datasets import default_data_dir

CRS = "EPSG:32633"


def _rects(cx: np.ndarray, cy: np.ndarray, u0, u1, v0, v1, theta: np.ndarray) -> np.ndarray:
    """Rotated rectangles [u0,u1] x [v0,v1] in each building frame, vectorised."""
    us = np.stack([u0, u1, u1, u0, u0], axis=1)
    vs = np.stack([v0, v0, v1, v1, v0], axis=1)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x = cx[:, None] + c * us - s * vs
    y = cy[:, None] + s * us + c * vs
    return shapely.polygons(np.stack([x, y], axis=2))


def synthetic(n: int, seed: int = 0, shift=(1.2, -0.7)) -> tuple[gpd.GeoDataFrame, RecordSet]:
    """``n`` detections on a 20 m grid and ``~n`` records: jitter, drift, offsets, splits,
    10 % unrecorded buildings and 5 % records without a building."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    gx, gy = np.meshgrid(np.arange(side) * 20.0, np.arange(side) * 20.0)
    cx, cy = gx.ravel()[:n] + 500_000, gy.ravel()[:n] + 5_000_000
    half_l, half_w = rng.uniform(4, 7.5, n), rng.uniform(3, 6, n)
    theta = rng.uniform(0, np.pi, n)
    det = _rects(cx, cy, -half_l, half_l, -half_w, half_w, theta)
    height = rng.uniform(3, 30, n)

    kind = rng.choice(
        ["ok", "none", "offset", "split", "height"], n, p=[0.7, 0.1, 0.08, 0.04, 0.08]
    )
    jit = np.clip(rng.normal(0, 0.1, (n, 2)), -0.3, 0.3)
    ang, mag = rng.uniform(0, 2 * np.pi, n), rng.uniform(1, 3, n)
    dx = shift[0] + jit[:, 0] + np.where(kind == "offset", mag * np.cos(ang), 0.0)
    dy = shift[1] + jit[:, 1] + np.where(kind == "offset", mag * np.sin(ang), 0.0)
    keep = (kind != "none") & (kind != "split")
    whole = translate_each(det[keep], dx[keep], dy[keep])
    sp = kind == "split"
    a = _rects(cx[sp], cy[sp], -half_l[sp], 0 * half_l[sp], -half_w[sp], half_w[sp], theta[sp])
    b = _rects(cx[sp], cy[sp], 0 * half_l[sp], half_l[sp], -half_w[sp], half_w[sp], theta[sp])
    halves = translate_each(np.concatenate([a, b]), np.tile(dx[sp], 2), np.tile(dy[sp], 2))
    n_ghost = n // 20
    ghosts = _rects(
        rng.uniform(cx.min(), cx.max(), n_ghost) + 10.0,
        rng.uniform(cy.min(), cy.max(), n_ghost) + 10.0,
        np.full(n_ghost, -2.0),
        np.full(n_ghost, 2.0),
        np.full(n_ghost, -2.0),
        np.full(n_ghost, 2.0),
        np.zeros(n_ghost),
    )
    rec_geoms = np.concatenate([whole, halves, ghosts])
    rec_h = np.concatenate(
        [
            height[keep] + np.where(kind[keep] == "height", 6.0, 0.2),
            np.tile(height[sp], 2),
            rng.uniform(3, 10, n_ghost),
        ]
    )
    dets = gpd.GeoDataFrame(
        {"id": np.arange(n).astype(str), "height": height}, geometry=det, crs=CRS
    )
    recs = gpd.GeoDataFrame(
        {
            "record_id": [f"R{i}" for i in range(len(rec_geoms))],
            "record_height": rec_h,
            "height_source": "height",
            "levels": np.nan,
        },
        geometry=rec_geoms,
        crs=CRS,
    )
    return dets, RecordSet(frame=recs, summary=None)  # type: ignore[arg-type]


def _overlay_overlaps(dets: gpd.GeoDataFrame, recs: gpd.GeoDataFrame) -> dict[str, float]:
    """What a user would otherwise write: ``geopandas.overlay`` intersections, then the areas
    and IoU per pair (the many-to-many step of the matching, nothing after it)."""
    a = dets[["geometry"]].assign(det=np.arange(len(dets)), a_det=dets.area)
    b = recs[["geometry"]].assign(rec=np.arange(len(recs)), a_rec=recs.area)
    inter = gpd.overlay(a, b, how="intersection", keep_geom_type=True)
    area = inter.area.to_numpy()
    keep = area > 0
    iou = area / (inter["a_det"].to_numpy() + inter["a_rec"].to_numpy() - area)
    return {
        "pairs": int(keep.sum()),
        "area": float(area[keep].sum()),
        "iou": float(iou[keep].sum()),
    }


def _speed_variant(variant: str, n: int) -> dict[str, Any]:
    """One timed run of ``variant`` (in its own process, so that its peak RSS is its own)."""
    dets, records = synthetic(n)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    if variant == "crosscheck":
        coverage = shapely.box(*dets.total_bounds).buffer(50.0)
        res = crosscheck(dets, records, coverage=coverage)
        out: dict[str, Any] = {"summary": res.report.summary_line()}
    elif variant == "overlaps":
        ov = overlaps(dets.geometry.to_numpy(), records.frame.geometry.to_numpy())
        out = {"pairs": len(ov.det), "area": float(ov.inter_m2.sum()), "iou": float(ov.iou.sum())}
    else:
        out = _overlay_overlaps(dets, records.frame)
    out["seconds"] = time.perf_counter() - t0
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["rss_after_generate_mb"] = rss0
    out["records"] = len(records.frame)
    return out


def speed(n: int, repeat: int, variants: list[str]) -> None:
    """Median seconds and peak RSS per variant, each run in a fresh forked process.

    ``crosscheck``: the whole stage computation (matching, drift, classes, heights);
    ``overlaps``: its many-to-many overlap step (STRtree + vectorised intersections);
    ``overlay``: the same step with ``geopandas.overlay`` (the alternative).
    """
    ctx = mp.get_context("fork")
    results: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    for _ in range(repeat):  # variants alternate, so drift of the machine hits all alike
        for v in variants:
            with ctx.Pool(1) as pool:
                results[v].append(pool.apply(_speed_variant, (v, n)))
    print(f"detections {n}, records {results[variants[0]][0]['records']}, load {os.getloadavg()}")
    for v, runs in results.items():
        secs = [r["seconds"] for r in runs]
        every = ", ".join(f"{s:.2f}" for s in secs)
        line = (
            f"{v}: median {statistics.median(secs):.2f} s (all {every});"
            f" peak RSS {max(r['peak_rss_mb'] for r in runs):.0f} MB"
            f" ({max(r['rss_after_generate_mb'] for r in runs):.0f} MB after generating)"
        )
        if "pairs" in runs[0]:
            r = runs[0]
            line += f"; pairs {r['pairs']}, intersection {r['area']:.1f} m2, sum IoU {r['iou']:.3f}"
        print(line)
        if "summary" in runs[0]:
            print(f"  {runs[0]['summary']}")


def _parse_seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def noisy(dets: gpd.GeoDataFrame, seed: int) -> gpd.GeoDataFrame:
    """Truth footprints degraded like a segmentation might: each grown/shrunk by U(-0.4,
    0.4) m, moved by N(0, 0.2) m per axis, simplified 0.3 m; heights + N(0, 0.5) m."""
    rng = np.random.default_rng(seed + 10_000)
    n = len(dets)
    g = shapely.buffer(dets.geometry.to_numpy(), rng.uniform(-0.4, 0.4, n), join_style="mitre")
    g = translate_each(g, rng.normal(0, 0.2, n), rng.normal(0, 0.2, n))
    out = dets.copy()
    out["geometry"] = shapely.simplify(g, 0.3)
    out["height"] = dets["height"] + rng.normal(0, 0.5, n)
    return out


def _write_ndsm(dsm: Path, dtm: Path, out: Path) -> Path:
    """nDSM = DSM - DTM (m, float32, nodata NaN) beside the sample, for part heights."""
    import rasterio

    with rasterio.open(dsm) as a, rasterio.open(dtm) as b:
        nd = a.read(1, masked=True).astype("float32") - b.read(1, masked=True)
        profile = {**a.profile, "dtype": "float32", "nodata": float("nan")}
    with rasterio.open(out, "w", **profile) as dst:
        dst.write(nd.filled(np.nan), 1)
    return out


def accuracy(
    seeds: list[int],
    shift: tuple[float, float],
    extent_m: float,
    noise: bool = False,
    use_ndsm: bool = False,
) -> dict:
    from pipeline.crosscheck.evaluate import score
    from pipeline.sample import generate_sample

    totals: dict[str, dict[str, int]] = {}
    drift_errors = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            paths = generate_sample(
                Path(tmp) / "s", seed=seed, extent_m=extent_m, gsd_m=0.5, records_shift_m=shift
            )
            crs = json.loads(paths.truth_discrepancies.read_text())["crs"]
            mapping = RecordsMapping(id_field="record_id")
            records = read_records(paths.records, mapping=mapping, working_crs=crs)
            dets = gpd.read_file(paths.truth_buildings)
            dets["id"] = dets["id"].astype(str)
            if noise:
                dets = noisy(dets, seed)
            cov = coverage_from_raster(paths.dsm, crs)
            ndsm = _write_ndsm(paths.dsm, paths.dtm, Path(tmp) / "ndsm.tif") if use_ndsm else None
            res = crosscheck(dets, records, coverage=cov, params=CrosscheckParams(), ndsm=ndsm)
            s = score(res, paths.truth_discrepancies)
        drift_errors.append(s.get("drift_error_m", float("nan")))
        for kind, v in s["kinds"].items():
            t = totals.setdefault(kind, {"true": 0, "predicted": 0, "tp": 0})
            for k in t:
                t[k] += v[k]
            if v["false_positives"] or v["false_negatives"]:
                print(f"seed {seed} {kind}: FP {v['false_positives']} FN {v['false_negatives']}")
        print(f"seed {seed}: drift error {s.get('drift_error_m')} m", flush=True)
    _print_totals(totals)
    print(
        f"drift error: max {np.nanmax(drift_errors):.3f} m, median "
        f"{np.nanmedian(drift_errors):.3f} m over {len(seeds)} seeds"
    )
    return {"totals": totals, "drift_errors": drift_errors}


def _print_totals(totals: dict[str, dict[str, int]]) -> None:
    """Precision/recall table per injected kind."""
    print(f"{'kind':14s} {'true':>5s} {'pred':>5s} {'tp':>5s} {'prec':>6s} {'recall':>6s}")
    for kind, t in totals.items():
        p = t["tp"] / t["predicted"] if t["predicted"] else float("nan")
        r = t["tp"] / t["true"] if t["true"] else float("nan")
        print(f"{kind:14s} {t['true']:5d} {t['predicted']:5d} {t['tp']:5d} {p:6.3f} {r:6.3f}")


def _run(cmd: list[str]) -> None:
    import subprocess

    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")


def pipeline_accuracy(
    seeds: list[int],
    shift: tuple[float, float],
    extent_m: float,
    work: Path,
    reuse: bool,
    workers: int,
    verbose: bool,
) -> dict:
    """Samples -> ``twin run`` (to crosscheck) -> score with the pipeline's own detections."""
    from pipeline.crosscheck.diagnose import cause_counts, diagnose
    from pipeline.crosscheck.evaluate import load_result, score
    from pipeline.stages.crosscheck import crosscheck_task

    totals: dict[str, dict[str, int]] = {}
    drift_errors, ci_hits, all_rows = [], 0, []
    for seed in seeds:
        sdir = work / f"s{seed}_{extent_m:g}m_{shift[0]:g}_{shift[1]:g}"
        if not (sdir / "truth" / "discrepancies.json").exists():
            _run(
                [
                    "twin", "sample", str(sdir), "--seed", str(seed), "--extent-m",
                    str(extent_m), "--gsd", "0.1", "--records-shift-m", f"{shift[0]},{shift[1]}",
                    "--log-level", "WARNING",
                ]
            )  # fmt: skip
        t0 = time.perf_counter()
        heights_layer = sdir / "out" / "stages" / "heights" / "buildings.gpkg"
        if reuse and heights_layer.exists():
            # the pipeline's detections of an earlier run; only the crosscheck stage's task
            # reruns (any code change invalidates the runner's cache of every stage)
            crosscheck_task(
                buildings=str(heights_layer),
                records=str(sdir / "records.geojson"),
                mapping={"id_field": "record_id"},
                params={},
                coverage=str(sdir / "out" / "rasters" / "dsm.tif"),
                working_crs=json.loads((sdir / "truth" / "discrepancies.json").read_text())["crs"],
                ndsm=str(sdir / "out" / "rasters" / "ndsm.tif"),
                out_path=str(sdir / "out" / "buildings.gpkg"),
                report_path=str(sdir / "out" / "reports" / "crosscheck.json"),
            )
        else:
            _run(
                [
                    "twin", "run", str(sdir / "workflow.yaml"), "--out", str(sdir / "out"),
                    "--workers", str(workers), "--log-level", "WARNING",
                    "--stages", "ingest,tile,segment,heights,crosscheck",  # no export needed
                ]
            )  # fmt: skip
        secs = time.perf_counter() - t0
        res = load_result(sdir / "out")
        disc = sdir / "truth" / "discrepancies.json"
        truth_b = gpd.read_file(sdir / "truth" / "buildings.geojson")  # read once, for both
        s = score(res, disc, truth_b)
        rows = diagnose(res, s, disc, truth_b)
        for r in rows:
            r["seed"] = seed
        all_rows.extend(rows)
        drift_errors.append(s.get("drift_error_m", float("nan")))
        ci_hits += bool(s.get("drift_ci_contains_shift"))
        for kind, v in s["kinds"].items():
            t = totals.setdefault(kind, {"true": 0, "predicted": 0, "tp": 0})
            for k in t:
                t[k] += v[k]
        print(
            f"seed {seed}: {secs:.0f} s, drift {np.round(s.get('drift_m', [np.nan] * 2), 3)} "
            f"error {s.get('drift_error_m', float('nan')):.3f} m, CI contains shift "
            f"{s.get('drift_ci_contains_shift')}; errors by cause {cause_counts(rows)}",
            flush=True,
        )
        if verbose:
            for r in rows:
                print(f"   {r}")
    _print_totals(totals)
    print(
        f"drift error: max {np.nanmax(drift_errors):.3f} m, median "
        f"{np.nanmedian(drift_errors):.3f} m; CI contains the shift in {ci_hits}/{len(seeds)}"
    )
    by_kind: dict[str, dict[str, int]] = {}
    for r in all_rows:
        k = by_kind.setdefault(f"{r['kind']} {r['error']}", {})
        k[r["cause"]] = k.get(r["cause"], 0) + 1
    print("errors by kind and cause:")
    for k, v in sorted(by_kind.items()):
        print(f"  {k:18s} {dict(sorted(v.items()))}")
    print(f"all errors by cause: {cause_counts(all_rows)}")
    return {"totals": totals, "drift_errors": drift_errors, "errors": all_rows}


def crude_detections(dsm: Path, dtm: Path, min_height_m: float = 2.5) -> gpd.GeoDataFrame:
    """NOT the segmentation stage: nDSM > ``min_height_m`` blobs (>= 30 m2, opened 1 px)
    polygonised, with the 70th percentile nDSM as height. Trees come out as buildings."""
    import rasterio
    from rasterio import features
    from scipy import ndimage
    from shapely.geometry import shape

    with rasterio.open(dsm) as a, rasterio.open(dtm) as b:
        ndsm = a.read(1, masked=True).astype(float) - b.read(1, masked=True).astype(float)
        transform, crs = a.transform, a.crs
    valid = ~np.ma.getmaskarray(ndsm)
    h = np.where(valid, ndsm.filled(0.0), 0.0)
    mask = ndimage.binary_opening(h > min_height_m, iterations=1)
    labels, n = ndimage.label(mask)
    px_m2 = abs(transform.a * transform.e)
    sizes = np.bincount(labels.ravel(), minlength=n + 1) * px_m2
    keep = sizes >= 30.0
    keep[0] = False
    labels = np.where(keep[labels], labels, 0).astype(np.int32)
    geoms, ids = [], []
    for geom, value in features.shapes(labels, mask=labels > 0, transform=transform):
        geoms.append(shape(geom))
        ids.append(int(value))
    frame = gpd.GeoDataFrame({"label": ids}, geometry=geoms, crs=crs).dissolve("label")
    lab = labels.ravel()
    sel = lab > 0
    order = np.lexsort((h.ravel()[sel], lab[sel]))
    lv, hv = lab[sel][order], h.ravel()[sel][order]
    starts = np.searchsorted(lv, frame.index.to_numpy())
    ends = np.searchsorted(lv, frame.index.to_numpy(), side="right")
    p70 = hv[(starts + np.floor(0.7 * (ends - starts - 1))).astype(int)]
    frame = frame.reset_index()
    frame["id"] = "d" + frame["label"].astype(str)
    frame["height"] = p70
    return frame[["id", "height", "geometry"]]


def realdata(data: Path) -> None:
    """Alexandria: records vs crude nDSM blobs; Delft: reading only (no DSM raster here)."""
    alex = data / "alexandria"
    mapping = RecordsMapping(height_field="HEIGHT")
    rs = read_records(alex / "buildings.geojson", mapping=mapping, working_crs="EPSG:26918")
    print(f"alexandria records: {rs.summary.model_dump_json()}")
    dets = crude_detections(alex / "dsm.tif", alex / "dtm.tif")
    res = crosscheck(dets, rs, coverage=alex / "dsm.tif", mapping=mapping)
    r = res.report
    print(f"crude nDSM detections: {len(dets)}")
    print(r.summary_line())
    print(
        f"  drift CI E {r.drift.east_ci_m} N {r.drift.north_ci_m}, pairs {r.drift.pairs}, "
        f"spread {r.drift.spread_m}"
    )
    print(f"  record counts {r.record_counts.model_dump()}")
    print(f"  detection counts {r.detection_counts.model_dump()}")
    print(f"  heights {r.heights.model_dump()}")
    recs = res.records
    for status in ("missing", "out_of_coverage", "changed", "split", "merged"):
        sub = recs[recs.status == status]
        if len(sub):
            print(
                f"  {status}: areas m2 {np.round(sub.area.to_numpy()).tolist()} "
                f"heights {sub.record_height.round(1).tolist()} "
                f"covered {sub.covered_ratio.round(2).tolist()}"
            )
    new = res.buildings[res.buildings.match == "new"]
    print(
        f"  new: {len(new)}, areas m2 {np.round(new.area.to_numpy()).tolist()}, "
        f"heights {new.height.round(1).tolist()}"
    )
    if len(dets):
        out = Path(tempfile.gettempdir()) / "crosscheck_alexandria"
        out.mkdir(exist_ok=True)
        res.buildings.to_file(out / "buildings.gpkg")
        res.records.to_file(out / "records.gpkg")
        print(f"  layers written to {out}")
    delft = data / "delft" / "bgt_pand.sqlite"
    rd = read_records(delft, mapping=RecordsMapping(id_field="gml_id"), working_crs="EPSG:28992")
    print(f"\ndelft records: {rd.summary.model_dump_json()}")
    print("delft: no DSM raster or detections yet (LAZ needs the pointcloud + segmentation stages)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    sp = sub.add_parser("speed")
    sp.add_argument("--n", type=int, default=100_000)
    sp.add_argument("--repeat", type=int, default=3)
    sp.add_argument("--variants", default="crosscheck,overlaps,overlay")
    ac = sub.add_parser("accuracy")
    ac.add_argument("--seeds", default="101-110")
    ac.add_argument("--shift", default="1.2,-0.7")
    ac.add_argument("--extent-m", type=float, default=400.0)
    ac.add_argument("--noise", action="store_true", help="degrade the truth footprints")
    ac.add_argument(
        "--ndsm", action="store_true", help="give the nDSM (merged records' part heights)"
    )
    pp = sub.add_parser("pipeline")
    pp.add_argument("--seeds", default="301-303")
    pp.add_argument("--shift", default="1.2,-0.7")
    pp.add_argument("--extent-m", type=float, default=400.0)
    pp.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "xc_bench")
    pp.add_argument(
        "--reuse",
        action="store_true",
        help="reuse the detections of an earlier run; rerun only the crosscheck task",
    )
    pp.add_argument("--workers", type=int, default=1)
    pp.add_argument("-v", "--verbose", action="store_true", help="print every error")
    rd = sub.add_parser("realdata")
    rd.add_argument(
        "--data", type=Path, default=default_data_dir(Path(__file__).resolve().parents[1])
    )
    args = ap.parse_args(argv)
    if args.mode == "speed":
        speed(args.n, args.repeat, args.variants.split(","))
    elif args.mode == "accuracy":
        e, n = (float(v) for v in args.shift.split(","))
        accuracy(_parse_seeds(args.seeds), (e, n), args.extent_m, args.noise, args.ndsm)
    elif args.mode == "pipeline":
        e, n = (float(v) for v in args.shift.split(","))
        args.work.mkdir(parents=True, exist_ok=True)
        pipeline_accuracy(
            _parse_seeds(args.seeds),
            (e, n),
            args.extent_m,
            args.work,
            args.reuse,
            args.workers,
            args.verbose,
        )
    else:
        realdata(args.data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
