"""Export speed and output size per 1,000 buildings (pipeline.export).

    python bench/export.py [--buildings 5000] [--tile-size 250] [--geoid GRID] [--keep DIR]

Synthetic footprints in EPSG:5186 (boxes, L shapes, courtyards; 10 % with two roof parts for
LoD1.3), 12 m apart on a grid. Prints seconds and bytes (GLB, GeoJSON, all) per 1,000.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
from shapely.geometry import Polygon, box

from pipeline.export import ExportParams, export_twin


def synthetic(n: int, seed: int = 0) -> gpd.GeoDataFrame:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    geoms, parts = [], []
    for k in range(n):
        x = 200_000.0 + (k % side) * 30.0
        y = 550_000.0 + (k // side) * 30.0
        w, d = rng.uniform(8, 20), rng.uniform(8, 20)
        kind = k % 3
        if kind == 0:
            g = box(x, y, x + w, y + d)
        elif kind == 1:
            g = Polygon([(x, y), (x + w, y), (x + w, y + d / 2), (x + w / 2, y + d / 2),
                         (x + w / 2, y + d), (x, y + d)])  # fmt: skip
        else:
            g = box(x, y, x + w, y + d).difference(box(x + 3, y + 3, x + w - 3, y + d - 3))
        geoms.append(g)
        parts.append(None)
    b = gpd.GeoDataFrame(
        {
            "id": [f"b{k}" for k in range(n)],
            "ground_z": rng.uniform(40, 60, n),
            "height": rng.uniform(3, 40, n),
            "roof_type": rng.choice(["flat", "gable", "hip"], n),
            "flags": [[] for _ in range(n)],
        },
        geometry=geoms,
        crs="EPSG:5186",
    )
    b["roof_parts"] = pd.Series([None] * n, dtype=object)
    for k in range(0, n, 10):
        g = b.geometry.iloc[k]
        x0, y0, x1, y1 = g.bounds
        mid = (x0 + x1) / 2
        z0 = b.ground_z.iloc[k]
        top = z0 + b.height.iloc[k]
        halves = [g.intersection(box(x0, y0, mid, y1)), g.intersection(box(mid, y0, x1, y1))]
        b.at[k, "roof_parts"] = [
            {"level": i, "roof_z": z, "height": z - z0, "area_m2": h.area, "wkt": h.wkt}
            for i, (h, z) in enumerate(zip(halves, [top, top + 3], strict=True))
        ]
    return b


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--buildings", type=int, default=5000)
    ap.add_argument("--tile-size", type=float, default=250.0)
    ap.add_argument("--geoid", default="/usr/share/proj/egm96_15.gtx")
    ap.add_argument("--keep", type=Path, default=None, help="write here and keep the output")
    a = ap.parse_args()
    b = synthetic(a.buildings)
    params = ExportParams(tile_size_m=a.tile_size, geoid_grid=Path(a.geoid))
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = a.keep or Path(tmp_dir)
        t0 = time.perf_counter()
        r = export_twin(b, Path(tmp), working_crs="EPSG:5186", vertical_datum="KGD2002",
                        params=params)  # fmt: skip
        dt = time.perf_counter() - t0
        glb = sum(p.stat().st_size for p in r.glbs)
        gj_all = r.buildings_geojson.stat().st_size
        gj_tiles = sum(p.stat().st_size for p in r.tile_geojsons)
        total = sum(p.stat().st_size for p in Path(r.twin_dir).rglob("*") if p.is_file())
    per = 1000.0 / a.buildings
    print(f"buildings {a.buildings}, tiles {r.counts['tiles']}, LoD1.3 {r.counts['lod13']}")
    print(f"time {dt:.2f} s total, {dt * per:.3f} s per 1000 buildings")
    print(
        f"per 1000 buildings: GLB {glb * per / 1e6:.2f} MB, buildings.geojson "
        f"{gj_all * per / 1e6:.2f} MB, tile geojsons {gj_tiles * per / 1e6:.2f} MB, "
        f"all files {total * per / 1e6:.2f} MB"
    )


if __name__ == "__main__":
    main()
