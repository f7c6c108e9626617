"""Benchmark the pipeline on sample surveys of several extents: wall time, Mpx/s, peak RSS.

For each extent it writes a sample (``twin sample``), then in the same run measures

* ``twin run --stages ingest`` (windowed ingest on a local dask cluster), and
* the alternative a user would otherwise write: read each raster whole, warp it onto the grid
  in memory with ``rasterio.warp.reproject``, subtract, and write COGs from memory,

reporting the median wall time over ``--repeat`` runs, the peak RSS summed over the whole
process tree (runner, scheduler and dask workers) and that of its largest single process,
sampled every 50 ms. Peak RSS of the pipeline must stay
flat as the survey grows; the in-memory alternative grows with the area.

Usage::

    python bench/run.py --extents 200,400,800 --gsd 0.1 --repeat 3
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

HERE = Path(__file__).resolve().parent


def _tree_rss(proc: psutil.Process) -> dict[int, int]:
    rss = {}
    for p in [proc, *proc.children(recursive=True)]:
        with contextlib.suppress(psutil.Error):  # a worker may exit between listing and reading
            rss[p.pid] = p.memory_info().rss
    return rss


def measure(cmd: list[str]) -> tuple[float, int, int]:
    """Run ``cmd``; return (seconds, peak RSS summed over its process tree, peak RSS of its
    largest single process), bytes."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ps = psutil.Process(proc.pid)
    peak_total = peak_one = 0
    while proc.poll() is None:
        rss = _tree_rss(ps)
        if rss:
            peak_total = max(peak_total, sum(rss.values()))
            peak_one = max(peak_one, max(rss.values()))
        time.sleep(0.05)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr.read().decode()}")
    return seconds, peak_total, peak_one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--extents", default="200,400,800", help="survey edges in metres")
    ap.add_argument("--gsd", type=float, default=0.1, help="ground sampling distance, m")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (median)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    twin = [sys.executable, "-m", "pipeline.cli"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="twin-bench-") as tmp:
        for extent in (float(e) for e in args.extents.split(",")):
            survey = Path(tmp) / f"s{int(extent)}"
            subprocess.run(
                [*twin, "sample", str(survey), "--extent-m", str(extent), "--gsd", str(args.gsd)],
                check=True,
                capture_output=True,
            )
            wf = survey / "workflow.yaml"
            pixels = round(extent / args.gsd) ** 2
            runs, naive = [], []
            for _ in range(args.repeat):
                out = survey / "out"
                shutil.rmtree(out, ignore_errors=True)
                runs.append(
                    measure(
                        [
                            *twin,
                            "run",
                            str(wf),
                            "--workers",
                            str(args.workers),
                            "--stages",
                            "ingest",  # the in-memory alternative does ingest only
                            "--log-level",
                            "WARNING",
                        ]
                    )
                )
                manifest = json.loads((out / "manifest.json").read_text())
                naive_out = survey / "naive"
                shutil.rmtree(naive_out, ignore_errors=True)
                naive.append(
                    measure(
                        [sys.executable, str(HERE / "naive_ingest.py"), str(wf), str(naive_out)]
                    )
                )
            stage_s = {s["name"]: s["seconds"] for s in manifest["stages"]}
            row = {
                "extent_m": extent,
                "gsd_m": args.gsd,
                "megapixels": pixels / 1e6,
                "pipeline_s": statistics.median(r[0] for r in runs),
                "pipeline_peak_rss_mb": statistics.median(r[1] for r in runs) / 2**20,
                "pipeline_largest_process_mb": statistics.median(r[2] for r in runs) / 2**20,
                "ingest_mpx_per_s": pixels / 1e6 / stage_s["ingest"],
                "naive_s": statistics.median(r[0] for r in naive),
                "naive_peak_rss_mb": statistics.median(r[1] for r in naive) / 2**20,
            }
            rows.append(row)
            print(
                f"{extent:>5.0f} m  {row['megapixels']:6.1f} Mpx  "
                f"pipeline {row['pipeline_s']:6.1f} s  {row['pipeline_peak_rss_mb']:7.0f} MB "
                f"(largest process {row['pipeline_largest_process_mb']:4.0f} MB)  "
                f"ingest {row['ingest_mpx_per_s']:5.2f} Mpx/s  |  in-memory "
                f"{row['naive_s']:6.1f} s  {row['naive_peak_rss_mb']:7.0f} MB",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
