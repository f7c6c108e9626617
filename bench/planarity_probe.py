"""Probe: does a point-level plane-fit residual separate roofs from tree crowns on real lidar?

Usage: python bench/planarity_probe.py [DATA_DIR]   (default ../shared/data)

Analysis (its ``resid`` layer at k = 3 became the ingest's ``plane_residual`` layer). Same
sites, grids, rasteriser, tall-cell and label definitions as ``bench/multireturn_probe.py``
(its helpers are imported from there): the six
Montpellier test tiles (IGN LiDAR HD) and their crop to the ingest tile 77055_627760, and both
Delft AHN3 files (class 1 "unclassified", mostly trees there, stands in for vegetation).

The cue: for each 0.5 m cell, a least-squares plane ``z = a x + b y + c`` is fitted to the
first/only returns (not withheld, not noise 7/18, ``return_number <= 1`` with 0 counted as
first; the point selection of ``pipeline/pointcloud/returns.py``) in the cell's k x k
neighbourhood of cells (k = 3 and 5). Layers (NaN with fewer than 6 points or a degenerate
x/y spread):

- ``resid``: RMS vertical residual of that plane, metres;
- ``lmin``: square root of the smallest eigenvalue of the points' 3-D covariance (RMS
  distance to the total-least-squares plane, metres; does not grow with the roof pitch);
- ``slope``: ``hypot(a, b)`` of the fitted plane (reported as a distribution only).

The layers are computed by ``pipeline/pointcloud/planarity.py`` (the ingest's
``plane_residual`` layer is ``resid`` at k = 3): per-cell moment sums (n, x, y, z, xx, xy,
yy, xz, yz, zz; float64, x/y in metres from the cell's own corner) by ``np.bincount``, moved
into the centre cell's frame and summed over k x k cells from shifted copies (exact, no
running sums), then centred covariances. (Before, x/y were from the window origin and z from
its median; the output rows are identical, the cost the same.)
Prints one JSON object per line:

- ``kind="cost"``: CPU seconds (``time.process_time``, best of 3) and tracemalloc peak of
  computing the layers, per site and k, also per million selected points;
- ``kind="dist"``: p10/p50/p90 of each layer (cell value, 3x3 and 5x5 NaN-aware median) in
  tall (nDSM >= 2 m) class-6 cells, tall vegetation cells, and the tall vegetation cells the
  multi-return gate keeps (5x5 median first-return share <= 0.3: the dense crowns);
- ``kind="gate"``: precision/recall/F1 against class 6 of "tall, and not (windowed layer >
  t)" (NaN: kept), alone and combined with the multi-return gate at its default (``mr``) and
  with both the multi-return and the roughness gate (``mr+rough``: 5x5 median of
  |nDSM - 3x3 median| > 0.15 m dropped, ``fusion.roughness_mad_m``), with the share of tall
  vegetation removed, the share of removed building cells within 1 m of the class-6 edge and
  the number of tall class-6 blobs of >= 10 m2 that lose more than half their cells;
  ``window="component"``: the same, but dropping whole connected components of the ``mr`` /
  ``mr+rough`` mask in which fewer than ``min_planar_share`` of the cells are planar seeds
  (cell residual <= 0.05 or 0.08 m); ``layer="area"``: the control, dropping components
  under 15 m2 only; ``window="component+area"``: both.
"""

from __future__ import annotations

import json
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
from multireturn_probe import DELFT_CRS, _pcts, site_grids, site_labels, windowed_median
from rasterio.windows import Window
from scipy import ndimage

from pipeline.datasets import default_data_dir
from pipeline.grid import WorkingGrid
from pipeline.pointcloud import PointCloudParams, rasterise_records, scan_point_clouds
from pipeline.pointcloud.binning import window_points
from pipeline.pointcloud.planarity import MIN_POINTS, CellMoments, cell_moments, window_plane_fit
from pipeline.pointcloud.returns import multi_return_counts
from pipeline.segmentation.fusion import roughness_mad_m

GSD_M = 0.5
KS = (3, 5)
LAYERS = ("resid", "lmin")
WINDOWS = ("cell", "median3", "median5")
THRESHOLDS = (0.03, 0.05, 0.08, 0.1, 0.15, 0.2, 0.3)
MR_MAX = 0.3  # multi-return gate default (SegmentParams.multi_return_max), 5x5 median
ROUGH_MAX_M = 0.15  # roughness gate default (SegmentParams.roughness_max_m), 2.25 m window
SEED_T = (0.05, 0.08)  # planar seed: cell residual <= this, metres
SEED_SHARES = (0.02, 0.05, 0.1, 0.2)  # component kept if this share of its cells are seeds
MIN_AREA_CELLS = 60  # 15 m2: the area filter the planar test is compared with


def plane_layers(moments: CellMoments, k: int, *, eigen: bool = True) -> dict[str, np.ndarray]:
    """``resid``, ``slope`` and (if ``eigen``) ``lmin`` over k x k cells (float32, NaN with
    fewer than :data:`MIN_POINTS` points or collinear ones): the ingest's implementation,
    :func:`pipeline.pointcloud.planarity.window_plane_fit`."""
    fit = window_plane_fit(moments, k, min_points=MIN_POINTS, eigen=eigen)
    out = {"resid": fit.residual, "slope": fit.slope}
    if fit.lmin is not None:
        out["lmin"] = fit.lmin
    return out


def plane_moments(records: np.ndarray, shape: tuple[int, int]) -> CellMoments:
    """Per-cell moments of the first/only returns (``planarity.cell_moments``)."""
    return cell_moments(records, shape, GSD_M)


def _measure_cost(site: str, records: np.ndarray, shape: tuple[int, int]) -> None:
    """Print CPU time (best of 3) and tracemalloc peak of building the layers, per k."""
    n_sel = int(plane_moments(records, shape).n.sum())
    for k in KS:
        for eigen in (False, True):
            cpu = []
            for _ in range(3):
                t0 = time.process_time()
                plane_layers(plane_moments(records, shape), k, eigen=eigen)
                cpu.append(time.process_time() - t0)
            tracemalloc.start()
            plane_layers(plane_moments(records, shape), k, eigen=eigen)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            row = {"site": site, "kind": "cost", "k": k, "layers": "all" if eigen else "resid"}
            row.update(records=int(records.size), points_used=n_sel, cells=shape[0] * shape[1])
            row.update(cpu_s=round(min(cpu), 3), peak_mb=round(peak / 2**20, 1))
            row["cpu_s_per_mpt"] = round(min(cpu) / max(n_sel, 1) * 1e6, 3)
            row["peak_mb_per_mpt"] = round(peak / 2**20 / max(n_sel, 1) * 1e6, 1)
            print(json.dumps(row))


def _rasterise(
    site: str, files: list[Path], grid: WorkingGrid, crs: str | None = None
) -> dict[str, np.ndarray]:
    survey = scan_point_clouds(files, crs_override=crs)
    records = window_points(survey, grid, Window(0, 0, grid.width, grid.height))
    shape = (grid.height, grid.width)
    r = rasterise_records(records, shape, GSD_M, survey=survey, params=PointCloudParams())
    out: dict[str, np.ndarray] = {"ndsm": r.dsm - r.dtm, "classes": r.classes}
    multi, total = multi_return_counts(records, shape, returns="first")
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(total > 0, multi / np.maximum(total, 1), np.nan)
    out["mr_share_median5"] = windowed_median(share, 5)
    out["rough"] = roughness_mad_m(out["ndsm"].astype(np.float32), GSD_M)
    _measure_cost(site, records, shape)
    moments = plane_moments(records, shape)
    for k in KS:
        for name, layer in plane_layers(moments, k).items():
            for window in WINDOWS:
                key = f"{name}{k}_{window}"
                out[key] = layer if window == "cell" else windowed_median(layer, int(window[-1]))
    return out


def _report(
    site: str,
    layers: dict[str, np.ndarray],
    veg_classes: tuple[int, ...],
    box: tuple[int, int, int, int] | None = None,
) -> None:
    """Print dist and gate rows; windows use the whole layers, then ``box`` (r0, c0, h, w)."""
    r0, c0, h, w = box if box is not None else (0, 0, *layers["ndsm"].shape)
    lay = {key: v[r0 : r0 + h, c0 : c0 + w] for key, v in layers.items()}
    lab = site_labels(lay["ndsm"], lay["classes"], veg_classes)
    tall, building, veg = lab.tall, lab.building, lab.veg
    mr_keep = ~(np.nan_to_num(lay["mr_share_median5"], nan=0.0) > MR_MAX)
    rough_keep = ~(lay["rough"] > ROUGH_MAX_M)
    veg_dense = veg & mr_keep

    def gate_row(pred: np.ndarray, **head: Any) -> dict[str, Any]:
        return {"site": site, "kind": "gate", **head, **lab.gate_scores(pred)}

    base = {"none": tall, "mr": tall & mr_keep, "mr+rough": tall & mr_keep & rough_keep}
    for combo, pred in base.items():
        row = gate_row(pred, combo=combo, layer="none")
        if combo == "none":
            row.update(buildings_ge10m2=int(lab.big.sum()), veg_tall=int(veg.sum()))
            row["veg_tall_mr_kept"] = int(veg_dense.sum())
        print(json.dumps(row))
    # Object level: drop whole candidate components with too few planar cells (seeds).
    for combo in ("mr", "mr+rough"):
        comps, n_comps = ndimage.label(base[combo])
        size = np.bincount(comps.ravel(), minlength=n_comps + 1)
        big_comp = (size >= MIN_AREA_CELLS)[comps]
        # Control: the area filter alone (does the planar test add anything to it?).
        row = gate_row(base[combo] & big_comp, combo=combo, layer="area", window="component")
        row["components_dropped"] = int(np.sum(size[1:] < MIN_AREA_CELLS))
        print(json.dumps(row))
        for k in KS:
            for seed_t in SEED_T:
                seed = np.nan_to_num(lay[f"resid{k}_cell"], nan=np.inf) <= seed_t
                planar = np.bincount(comps[seed], minlength=n_comps + 1) / np.maximum(size, 1)
                for s_min in SEED_SHARES:
                    pred = base[combo] & (planar >= s_min)[comps]
                    head = {"combo": combo, "layer": f"resid{k}_cell<={seed_t}", "k": k}
                    row = gate_row(pred, **head, window="component", min_planar_share=s_min)
                    row["components_dropped"] = int(np.sum(planar[1:] < s_min))
                    print(json.dumps(row))
                    row = gate_row(pred & big_comp, **head, window="component+area")
                    row["min_planar_share"] = s_min
                    print(json.dumps(row))
    for k in KS:
        slope = lay[f"slope{k}_cell"]
        row = {"site": site, "kind": "dist", "layer": "slope", "k": k, "window": "cell"}
        row.update(building_tall=_pcts(slope[tall & building]), vegetation_tall=_pcts(slope[veg]))
        print(json.dumps(row))
        for name in LAYERS:
            for window in WINDOWS:
                v = lay[f"{name}{k}_{window}"]
                row = {"site": site, "kind": "dist", "layer": name, "k": k, "window": window}
                row["building_tall"] = _pcts(v[tall & building])
                row["vegetation_tall"] = _pcts(v[veg])
                row["vegetation_tall_mr_kept"] = _pcts(v[veg_dense])
                row["tall_nan_share"] = round(float(np.mean(~np.isfinite(v[tall]))), 4)
                print(json.dumps(row))
                for t in THRESHOLDS:
                    keep = ~(np.nan_to_num(v, nan=0.0) > t)  # NaN: no evidence, kept
                    for combo, pred in base.items():
                        head = {"combo": combo, "layer": name, "k": k, "window": window}
                        print(json.dumps(gate_row(pred & keep, **head, threshold=t)))


def main(argv: list[str]) -> int:
    root = Path(argv[1]) if len(argv) > 1 else default_data_dir(Path(__file__).resolve().parents[1])
    sites = site_grids(root, GSD_M)
    mtp_files, grid, (r0, c0) = sites["montpellier"]
    mtp = _rasterise("montpellier_6tiles", mtp_files, grid)
    _report("montpellier_6tiles", mtp, (3, 4, 5))
    _report("montpellier_77055_627760", mtp, (3, 4, 5), (r0, c0, 101, 101))
    delft_files, dgrid, _ = sites["delft"]
    delft = _rasterise("delft", delft_files, dgrid, DELFT_CRS)
    _report("delft", delft, (1,))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
