"""Heights benchmark and accuracy checks.

    python bench/heights.py speed [--n 10000] [--size 4000]      # vs rasterstats, exactextract
    python bench/heights.py sample --seed 101 [--extent-m 250]   # pipeline.sample truth
    python bench/heights.py alexandria ../shared/data
    python bench/heights.py delft ../shared/data

Every speed contender runs in its own subprocess; peak RSS is read from the child's rusage.
Seconds: from after the footprints are loaded and the contender's modules imported, raster
read from disk included; median of --repeat runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PCTS = (50, 70, 90)


# ---------------------------------------------------------------- speed -----------------------
def _make_speed_data(out: Path, n: int, size: int, gsd: float) -> None:
    import geopandas as gpd
    import rasterio

    from pipeline.heights.synthetic import grid_of_boxes

    side = int(np.ceil(np.sqrt(n)))
    cell = size * gsd / side
    top = size * gsd
    boxes = grid_of_boxes(side, cell_m=cell, origin=(0.0, top), seed=1)[:n]
    rng = np.random.default_rng(2)
    dsm = (50 + rng.normal(0, 3, (size, size))).astype(np.float32)
    dsm[rng.random((size, size)) < 0.01] = -9999.0  # nodata specks
    profile = dict(driver="GTiff", width=size, height=size, count=1, dtype="float32",
                   crs="EPSG:32631", nodata=-9999.0, tiled=True, blockxsize=256, blockysize=256,
                   transform=rasterio.transform.from_origin(0, top, gsd, gsd))  # fmt: skip
    with rasterio.open(out / "dsm.tif", "w", **profile) as dst:
        dst.write(dsm, 1)
    gpd.GeoDataFrame({"id": [str(i) for i in range(n)]}, geometry=boxes, crs="EPSG:32631").to_file(
        out / "footprints.gpkg"
    )


_IMPORTS = {
    "ours": ("pipeline.heights.zonal", "pipeline.heights.io"),
    "rasterstats": ("rasterstats",),
    "exactextract": ("exactextract", "exactextract.raster"),
}


def _run_one(method: str, data: Path, result: Path) -> None:
    import geopandas as gpd
    import rasterio

    gdf = gpd.read_file(data / "footprints.gpkg")
    stats = ["median", "percentile_70", "percentile_90", "max", "count"]
    # Every contender's modules are imported before the clock starts (importing
    # pipeline.heights alone takes ~0.4 s, exactextract ~0.01 s): the clock measures the
    # zonal statistics, raster read from disk included, for all of them alike.
    for mod in _IMPORTS.get(method.split("_")[0], ()):
        importlib.import_module(mod)
    t0 = time.perf_counter()
    c0 = time.process_time()
    if method == "ours":
        # The fast path: per-polygon scanline pixels, one gather, one sort; nodata as given.
        from pipeline.heights.zonal import polygon_zonal_stats

        with rasterio.open(data / "dsm.tif") as src:
            arr = src.read(1)
            transform, nd = src.transform, src.nodata
        z = polygon_zonal_stats(gdf.geometry.values, arr, transform, percentiles=PCTS, nodata=nd)
        med, p70, p90, mx, cnt = (z.percentiles[50.0], z.percentiles[70.0],
                                  z.percentiles[90.0], z.maximum, z.count)  # fmt: skip
    elif method == "ours_labels":
        from pipeline.heights.zonal import rasterize_labels, zonal_stats

        with rasterio.open(data / "dsm.tif") as src:
            arr = src.read(1)
            transform = src.transform
        arr = np.where(arr == -9999.0, np.float32(np.nan), arr)
        labels = rasterize_labels(gdf.geometry.values, transform, arr.shape)
        z = zonal_stats(labels, arr, len(gdf), percentiles=PCTS)
        med, p70, p90, mx, cnt = (z.percentiles[50.0], z.percentiles[70.0],
                                  z.percentiles[90.0], z.maximum, z.count)  # fmt: skip
    elif method == "ours_full":
        from pipeline.heights.io import measure_from_rasters

        with rasterio.open(data / "dsm.tif") as src:
            flat = src.read(1)
        # DTM 5 m below the DSM everywhere: the full measurement (rings, planes) on the same data.
        dtm_path = data / "dtm.tif"
        if not dtm_path.exists():
            with rasterio.open(data / "dsm.tif") as src:
                prof = src.profile
            with rasterio.open(dtm_path, "w", **prof) as dst:
                dst.write(np.where(flat == -9999.0, flat, 45.0).astype(np.float32), 1)
            t0 = time.perf_counter()
        table = measure_from_rasters(gdf, data / "dsm.tif", dtm_path, check=False)
        med = table["roof_z_p50"].to_numpy()
        p70 = table["roof_z_p70"].to_numpy()
        p90 = table["roof_z_p90"].to_numpy()
        mx = table["roof_z_max"].to_numpy()
        cnt = table["roof_pixel_count"].to_numpy()
    elif method in ("rasterstats_path", "rasterstats_array"):
        from rasterstats import zonal_stats as rs

        if method == "rasterstats_path":
            out = rs(gdf.geometry, str(data / "dsm.tif"), stats=stats)
        else:
            with rasterio.open(data / "dsm.tif") as src:
                arr, transform, nd = src.read(1), src.transform, src.nodata
            out = rs(gdf.geometry, arr, affine=transform, nodata=nd, stats=stats)
        med, p70, p90, mx, cnt = (np.array([o[k] if o[k] is not None else np.nan for o in out],
                                           dtype=float) for k in stats)  # fmt: skip
    elif method.startswith("exactextract"):
        from exactextract import exact_extract

        ops = ["median", "quantile(q=0.7)", "quantile(q=0.9)", "max", "count"]
        if method == "exactextract":  # as documented: raster path + GeoDataFrame, defaults
            df = exact_extract(str(data / "dsm.tif"), gdf, ops, output="pandas")
        elif method == "exactextract_rs":  # its faster strategy for many small features
            df = exact_extract(
                str(data / "dsm.tif"), gdf, ops, output="pandas", strategy="raster-sequential"
            )
        elif method == "exactextract_np":  # raster already in memory (no GDAL reads)
            from exactextract.raster import NumPyRasterSource

            with rasterio.open(data / "dsm.tif") as src:
                arr, b, nd = src.read(1), src.bounds, src.nodata
            rast = NumPyRasterSource(arr, b.left, b.bottom, b.right, b.top, nodata=nd)
            df = exact_extract(rast, gdf, ops, output="pandas")
        else:
            raise ValueError(method)
        med, p70, p90, mx, cnt = (df[c].to_numpy(dtype=float) for c in df.columns)
    else:
        raise ValueError(method)
    seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0
    np.savez(result, med=med, p70=p70, p90=p90, mx=mx, cnt=cnt, seconds=seconds, cpu=cpu)


def speed(args: argparse.Namespace) -> None:
    work = Path(args.work or tempfile.mkdtemp(prefix="heights_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "dsm.tif").exists():
        _make_speed_data(work, args.n, args.size, args.gsd)
    methods = args.methods.split(",")
    res = {}
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for m in methods:
        out = work / f"{m}.npz"
        runs = []  # (seconds, CPU, process wall, peak RSS) per run
        for _ in range(args.repeat):  # the machine is shared: median of N
            t0 = time.perf_counter()
            cmd = [sys.executable, __file__, "_one", m, str(work), str(out)]
            p = subprocess.run(cmd, check=False)
            wall = time.perf_counter() - t0
            if p.returncode != 0:
                break
            r = np.load(out)
            peak = json.loads((work / f"{m}.rss").read_text())["peak_rss_mb"]
            runs.append((float(r["seconds"]), float(r["cpu"]), wall, peak))
        if p.returncode != 0:
            print(f"{m}: failed ({p.returncode})")
            continue
        res[m] = np.load(out)
        sec, cpu, wall, peak = np.asarray(runs).T
        print(f"{m:18s} median {np.median(sec):6.2f} s (min {sec.min():6.2f}), CPU "
              f"{np.median(cpu):6.2f} s, process wall {np.median(wall):6.1f} s, peak RSS "
              f"{peak.max():6.0f} MB  (n={len(runs)}; load "
              f"{os.getloadavg()[0]:.2f})")  # fmt: skip
    ref = res.get("rasterstats_array") or res.get("rasterstats_path")
    if ref is not None:
        for m, r in res.items():
            for k in ("med", "p70", "p90", "mx", "cnt"):
                a, b = r[k].astype(float), ref[k].astype(float)
                both = np.isfinite(a) & np.isfinite(b)
                same = np.mean(a[both] == b[both]) if both.any() else float("nan")
                diff = np.max(np.abs(a[both] - b[both])) if both.any() else float("nan")
                print(
                    f"  {m:18s} {k:4s} identical {same:7.2%}  max|diff| {diff:.3g}"
                    f"  (nan mismatch {int(np.sum(np.isfinite(a) != np.isfinite(b)))})"
                )


def _one(argv: list[str]) -> None:
    method, data, out = argv
    _run_one(method, Path(data), Path(out))
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    Path(out).with_suffix(".rss").write_text(json.dumps({"peak_rss_mb": peak_kb / 1024}))


# ------------------------------------------------------------- accuracy -----------------------
def _report(name: str, est: np.ndarray, ref: np.ndarray, naive: np.ndarray | None = None) -> None:
    ok = np.isfinite(est) & np.isfinite(ref)
    d = est[ok] - ref[ok]
    line = (f"{name}: n={ok.sum()} median|d|={np.median(np.abs(d)):.3f} m "
            f"p90|d|={np.percentile(np.abs(d), 90):.3f} m bias(median d)={np.median(d):+.3f} m "
            f"corr={np.corrcoef(est[ok], ref[ok])[0, 1]:.4f}")  # fmt: skip
    print(line)
    if naive is not None:
        okn = np.isfinite(naive) & np.isfinite(ref)
        dn = naive[okn] - ref[okn]
        print(f"  naive mean nDSM: n={okn.sum()} median|d|={np.median(np.abs(dn)):.3f} m "
              f"p90|d|={np.percentile(np.abs(dn), 90):.3f} m bias={np.median(dn):+.3f} m "
              f"corr={np.corrcoef(naive[okn], ref[okn])[0, 1]:.4f}")  # fmt: skip


def _naive(geoms, dsm_path: Path, dtm_path: Path) -> np.ndarray:
    """Mean nDSM (DSM - DTM) over the footprint's cells (pixel centre inside)."""
    import rasterio

    from pipeline.heights.zonal import rasterize_labels, zonal_stats

    with rasterio.open(dsm_path) as a, rasterio.open(dtm_path) as b:
        dsm = a.read(1, masked=True).filled(np.nan).astype(np.float32)
        dtm = b.read(1, masked=True).filled(np.nan).astype(np.float32)
        labels = rasterize_labels(geoms, a.transform, dsm.shape)
    return zonal_stats(labels, dsm - dtm, len(geoms)).mean


def sample(args: argparse.Namespace) -> None:
    import geopandas as gpd

    from pipeline.heights import HeightsParams, measure_from_rasters, summarise
    from pipeline.sample import generate_sample

    out = Path(args.work or tempfile.mkdtemp(prefix="heights_sample_"))
    if not (out / "truth" / "buildings.geojson").exists():
        generate_sample(out, seed=args.seed, extent_m=args.extent_m, gsd_m=args.gsd)
    truth = gpd.read_file(out / "truth" / "buildings.geojson")
    truth["id"] = truth["id"].astype(str)
    t0 = time.perf_counter()
    params = HeightsParams(plane_backend=args.backend)
    table = measure_from_rasters(truth, out / "dsm.tif", out / "dtm.tif", params=params)
    print(f"seed {args.seed}: {len(truth)} buildings measured in {time.perf_counter() - t0:.1f} s")
    print(summarise(table))
    _report("height vs truth", table["height"].to_numpy(), truth["height"].to_numpy(),
            _naive(truth.geometry.values, out / "dsm.tif", out / "dtm.tif"))  # fmt: skip
    _report("ground_z vs truth", table["ground_z"].to_numpy(), truth["ground_z"].to_numpy())
    _report("eave_height", table["eave_height"].to_numpy(), truth["eave_height"].to_numpy())
    _report("ridge_height", table["ridge_height"].to_numpy(), truth["ridge_height"].to_numpy())
    ok = table["roof_type"].to_numpy() == truth["roof_type"].to_numpy()
    print(f"roof_type correct {ok.mean():.1%} ({ok.sum()}/{len(ok)})")
    for t, e in zip(truth["roof_type"], table["roof_type"], strict=True):
        if t != e:
            print("   truth", t, "->", e)
    err = np.abs(table["height"] - truth["height"])
    unc = table["height_uncertainty_m"]
    print(f"|err| <= uncertainty for {np.mean(err <= unc):.0%} (1-sigma: ~68% expected); "
          f"<= 2 sigma {np.mean(err <= 2 * unc):.0%}")  # fmt: skip


def alexandria(args: argparse.Namespace) -> None:
    import geopandas as gpd
    import rasterio

    from pipeline.heights import HeightsParams, measure_from_rasters, summarise

    d = Path(args.data) / "alexandria"
    b = gpd.read_file(d / "buildings.geojson")
    with rasterio.open(d / "dsm.tif") as src:
        b = b.to_crs(src.crs)
    b["id"] = [str(i) for i in range(len(b))]
    extra = {} if args.erosion_m is None else {"roof_erosion_m": args.erosion_m}
    table = measure_from_rasters(b, d / "dsm.tif", d / "dtm.tif", params=HeightsParams(**extra))
    print(summarise(table))
    ref = b["HEIGHT"].to_numpy(dtype=float)
    _report("height vs HEIGHT", table["height"].to_numpy(), ref,
            _naive(b.geometry.values, d / "dsm.tif", d / "dtm.tif"))  # fmt: skip
    for q in ("roof_z_p50", "roof_z_p90", "roof_z_max"):
        _report(f"{q} - ground_z vs HEIGHT", (table[q] - table["ground_z"]).to_numpy(), ref)


def delft(args: argparse.Namespace) -> None:
    """roof_z_p90 vs 3dfier's measuredHeight: DSM cells vs roof points (two footprint rules)."""
    import geopandas as gpd
    from rasterio.windows import Window

    from pipeline.grid import WorkingGrid
    from pipeline.heights import HeightsParams, measure_buildings, summarise
    from pipeline.heights.points import roof_point_stats
    from pipeline.pointcloud import PointCloudParams, rasterise_window, scan_point_clouds
    from pipeline.pointcloud.query import iter_points_in_bbox

    d = Path(args.data) / "delft"
    survey = scan_point_clouds(sorted(d.glob("*.laz")), crs_override="EPSG:7415")
    fp = gpd.read_file(d / "bgt_pand.sqlite")
    fp = fp.set_crs(28992, allow_override=True)
    fp["id"] = fp["gml_id"].astype(str)  # the CityJSON objects are keyed by the BGT gml_id
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, args.gsd)
    r = rasterise_window(survey, grid, Window(0, 0, grid.width, grid.height),
                         params=PointCloudParams(resolution_m=args.gsd))  # fmt: skip
    city = json.loads((d / "reference_lod1.city.json").read_text())
    ref = {k: o.get("attributes", {}).get("measuredHeight") for k, o in city["CityObjects"].items()}
    truth = fp["id"].map(ref).to_numpy(float)
    print(f"{len(fp)} BGT footprints, {np.isfinite(truth).sum()} with measuredHeight")
    naive = None
    for name, radius in (("dsm", None), ("points", 0.0), ("points", 3.0)):
        extra = {} if args.erosion_m is None else {"roof_erosion_m": args.erosion_m}
        params = HeightsParams(roof_point_vertex_radius_m=radius or 0.0, **extra)
        pts = None
        t0 = time.perf_counter()
        if radius is not None:
            qs = sorted({50.0, 70.0, 90.0, params.height_percentile})
            chunks = iter_points_in_bbox(survey, tuple(fp.total_bounds + [-5, -5, 5, 5]))
            pts = roof_point_stats(fp.geometry.values, chunks, classes=params.roof_point_classes,
                                   vertex_radius_m=radius, percentiles=qs)  # fmt: skip
        table = measure_buildings(fp, r.dsm, r.dtm, grid.transform, params=params,
                                  ground_interpolated=r.dtm_interpolated, nodata=None,
                                  roof_points=pts)  # fmt: skip
        label = name if radius is None else f"points (class 6, vertex radius {radius:g} m)"
        flags = summarise(table)["flags"]
        print(f"--- roof from {label}: {time.perf_counter() - t0:.1f} s; flags {flags}")
        if naive is None:
            # Naive: mean DSM over the footprint's cells (no erosion, no percentile).
            from pipeline.heights.zonal import polygon_zonal_stats

            naive = polygon_zonal_stats(fp.geometry.values, r.dsm, grid.transform).mean
            _report("naive mean DSM vs measuredHeight", naive, truth)
        _report(f"roof_z_p90 vs measuredHeight [{label}]", table["roof_z_p90"].to_numpy(), truth)


def main() -> None:
    from pipeline.datasets import default_data_dir

    if len(sys.argv) > 1 and sys.argv[1] == "_one":
        _one(sys.argv[2:])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--n", type=int, default=10_000)
    s.add_argument("--size", type=int, default=4000)
    s.add_argument("--gsd", type=float, default=0.1)
    s.add_argument("--work")
    s.add_argument("--repeat", type=int, default=1, help="runs per method; median is reported")
    s.add_argument(
        "--methods",
        default="ours,ours_labels,ours_full,rasterstats_array,rasterstats_path,exactextract,"
        "exactextract_rs,exactextract_np",
    )
    s = sub.add_parser("sample")
    s.add_argument("--seed", type=int, default=101)
    s.add_argument("--extent-m", type=float, default=250.0)
    s.add_argument("--gsd", type=float, default=0.1)
    s.add_argument("--backend", default="auto")
    s.add_argument("--work")
    for name in ("alexandria", "delft"):
        s = sub.add_parser(name)
        s.add_argument("data", nargs="?", default=str(default_data_dir(ROOT)))
        s.add_argument("--gsd", type=float, default=0.5)
        s.add_argument("--erosion-m", type=float, default=None, help="default: HeightsParams'")
    a = ap.parse_args()
    {"speed": speed, "sample": sample, "alexandria": alexandria, "delft": delft}[a.cmd](a)


if __name__ == "__main__":
    main()
