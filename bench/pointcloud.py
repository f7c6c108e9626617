"""Point-cloud rasterising benchmark: throughput on the Delft AHN3 files, peak RSS vs size.

Usage:
    python bench/pointcloud.py [DATA_DIR]            # default ../shared/data
    python bench/pointcloud.py --run OUT.json FILE... # one measured run (used internally)

Each run (in a fresh subprocess, so peak RSS is its own) scans, bins into 100 m tiles with the
required overlap, and rasterises every tile. The 4x cloud is the Delft files replicated as
2 x 2 shifted copies, written to a temporary LAZ chunk by chunk (never whole in memory).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

from pipeline.datasets import default_data_dir
from pipeline.grid import WorkingGrid, make_tiles
from pipeline.pointcloud import PointCloudParams, bin_points, rasterise_window, scan_point_clouds

CHUNK_POINTS = 200_000
TILE_M = 100.0


def measured_run(files: list[str], out_json: str) -> None:
    params = PointCloudParams()
    t0 = time.perf_counter()
    survey = scan_point_clouds(files, crs_override="EPSG:7415", chunk_points=CHUNK_POINTS)
    t_scan = time.perf_counter() - t0
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, params.resolution_m)
    tiles = make_tiles(grid, tile_size_m=TILE_M, overlap_m=params.required_overlap_m())
    with tempfile.TemporaryDirectory() as work:
        t1 = time.perf_counter()
        bins = bin_points(survey, grid, [t.padded for t in tiles], work)
        t_bin = time.perf_counter() - t1
        t2 = time.perf_counter()
        valid = 0
        for tile in tiles:
            r = rasterise_window(survey, grid, tile.padded, params=params, bins=bins)
            valid += int(np.isfinite(r.dsm).sum())
        t_rast = time.perf_counter() - t2
    total = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {
        "points": survey.point_count,
        "tiles": len(tiles),
        "grid_px": [grid.width, grid.height],
        "scan_s": round(t_scan, 2),
        "bin_s": round(t_bin, 2),
        "rasterise_s": round(t_rast, 2),
        "total_s": round(total, 2),
        "points_per_s_total": round(survey.point_count / total),
        "points_per_s_rasterise": round(survey.point_count / (t_bin + t_rast)),
        "peak_rss_mb": round(peak_mb, 1),
        "spill_points": sum(bins.counts),
    }
    Path(out_json).write_text(json.dumps(result))


def write_replicated(files: list[Path], out: Path, copies: tuple[int, int] = (2, 2)) -> None:
    """Stream ``files`` into one LAZ holding ``copies`` shifted replicas (same density)."""
    with laspy.open(files[0]) as first:
        header = first.header
    mins = np.min([laspy.open(f).header.mins for f in files], axis=0)
    maxs = np.max([laspy.open(f).header.maxs for f in files], axis=0)
    span = maxs - mins + 1.0
    new_header = laspy.LasHeader(point_format=header.point_format, version=header.version)
    new_header.scales, new_header.offsets = header.scales, header.offsets
    with laspy.open(out, mode="w", header=new_header) as writer:
        for i in range(copies[0]):
            for j in range(copies[1]):
                for f in files:
                    with laspy.open(f) as reader:
                        for pts in reader.chunk_iterator(CHUNK_POINTS):
                            pts.x = pts.x + i * span[0]
                            pts.y = pts.y + j * span[1]
                            writer.write_points(pts)


def _run_subprocess(files: list[str]) -> dict[str, object]:
    with tempfile.NamedTemporaryFile(suffix=".json") as tmp:
        subprocess.run([sys.executable, __file__, "--run", tmp.name, *files], check=True)
        return json.loads(Path(tmp.name).read_text())


def main(argv: list[str]) -> int:
    if len(argv) > 2 and argv[1] == "--run":
        measured_run(argv[3:], argv[2])
        return 0
    root = Path(argv[1]) if len(argv) > 1 else default_data_dir(Path(__file__).resolve().parents[1])
    files = sorted((root / "delft").glob("*.laz"))
    base = _run_subprocess([str(f) for f in files])
    print("delft 1x:", json.dumps(base))
    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "delft_x4.laz"
        write_replicated(files, big)
        x4 = _run_subprocess([str(big)])
    print("delft 4x:", json.dumps(x4))
    print(
        f"peak RSS 1x {base['peak_rss_mb']} MB, 4x {x4['peak_rss_mb']} MB "
        f"(points x{x4['points'] / base['points']:.1f}); machine shared with other engineers"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
