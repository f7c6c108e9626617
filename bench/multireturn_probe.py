"""Probe: does the multi-return share separate roofs from tree crowns on real lidar?

Usage: python bench/multireturn_probe.py [DATA_DIR]   (default ../shared/data)

Montpellier (IGN LiDAR HD, EPSG:2154): the six test tiles rasterised on the 0.5 m working
grid with cell edges on 0.25 + k * 0.5 m (cells centred on multiples of 0.5 m, as the ingest
output /tmp/mtp/rasters), plus the crop to tile 77055_627760 (the ingest tile, 101 x 101).
Delft (AHN3, EPSG:28992): both files on the grid of the ingest output /tmp/delft/rasters.
nDSM and majority class come from the repo's own rasteriser on the same grid (the ingest
outputs, when present, are checked to match). Prints one JSON object per line:

- ``kind="dist"``: p10/p50/p90 of the share in tall (nDSM >= 2 m) building cells (class 6)
  and tall vegetation cells (classes 3/4/5; AHN3 has no vegetation class, its class 1
  "unclassified" is mostly trees there), per returns mode and window;
- ``kind="gate"``: precision/recall/F1 of "nDSM >= 2 m" against class 6, without and with a
  gate removing tall cells whose windowed share exceeds a threshold (NaN share: kept); also
  the share of removed building cells lying within 1 m of the class-6 edge, and how many tall
  class-6 blobs of >= 10 m2 lose more than half their cells.
"""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from rasterio.windows import Window
from scipy import ndimage

from pipeline.datasets import default_data_dir
from pipeline.grid import WorkingGrid
from pipeline.pointcloud import PointCloudParams, rasterise_records, scan_point_clouds
from pipeline.pointcloud.binning import window_points
from pipeline.pointcloud.returns import multi_return_counts

TALL_M = 2.0
THRESHOLDS = (0.2, 0.3, 0.4, 0.5)
WINDOWS = ("cell", "median3", "median5", "pooled3", "pooled5")
DELFT_CRS = "EPSG:28992"  # AHN3 files carry no CRS
MTP_TILE_ORIGIN = (770549.75, 6277600.25)  # top-left corner of the 101 x 101 ingest tile


def windowed_median(values: np.ndarray, size: int, *, block_rows: int = 256) -> np.ndarray:
    """Median of the finite values in a ``size`` x ``size`` window around each cell.

    Analysis only: the stage's gate (``fusion.multi_return_gate``) counts cells without a
    pulse as 0 and uses OpenCV's median.

    NaN cells are ignored; NaN where the whole window is NaN. The raster is padded with NaN,
    so edge cells use the part of the window inside it. Processed in blocks of rows to bound
    memory (``size**2`` values per cell of a block).

    Parameters
    ----------
    values:
        2-D float raster (e.g. :func:`multi_return_share`).
    size:
        Odd window width, cells (1 returns a float32 copy).

    Returns
    -------
    numpy.ndarray
        float32 of ``values.shape``.
    """
    if size < 1 or size % 2 == 0:
        raise ValueError(f"size must be a positive odd number of cells, not {size}")
    v = np.asarray(values, dtype=np.float32)
    if size == 1:
        return v.copy()
    h = size // 2
    padded = np.pad(v, h, mode="constant", constant_values=np.nan)
    out = np.empty_like(v)
    for r0 in range(0, v.shape[0], block_rows):
        r1 = min(r0 + block_rows, v.shape[0])
        win = sliding_window_view(padded[r0 : r1 + 2 * h], (size, size))
        win = win.reshape(win.shape[0], win.shape[1], -1)
        # All-NaN windows (no points at all nearby) are expected: NaN out, no warning.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out[r0:r1] = np.nanmedian(win, axis=-1)
    return out


def _windowed(multi: np.ndarray, total: np.ndarray, kind: str) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(total > 0, multi / np.maximum(total, 1), np.nan).astype(np.float32)
    if kind == "cell":
        return share
    size = int(kind[-1])
    if kind.startswith("median"):
        return windowed_median(share, size)
    # Pooled: split pulses / all pulses within the window (ratio of window sums).
    m = ndimage.uniform_filter(multi.astype(np.float64), size, mode="constant")
    t = ndimage.uniform_filter(total.astype(np.float64), size, mode="constant")
    # Clip: the filter's float sums can leave -1e-17 where no pulse split.
    return np.where(t > 1e-9, np.clip(m / np.maximum(t, 1e-9), 0, 1), np.nan).astype(np.float32)


def _pcts(v: np.ndarray) -> dict[str, Any]:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    p = np.percentile(v, [10, 50, 90])
    return {"n": int(v.size), "p10": round(p[0], 3), "p50": round(p[1], 3), "p90": round(p[2], 3)}


def _prf(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    tp = int((pred & truth).sum())
    fp = int((pred & ~truth).sum())
    fn = int((~pred & truth).sum())
    p = tp / max(tp + fp, 1)
    r = tp / max(tp + fn, 1)
    return {
        "precision": round(p, 4),
        "recall": round(r, 4),
        "f1": round(2 * p * r / max(p + r, 1e-12), 4),
        "tp": tp,
        "fp": fp,
        "fn": fn,
    }


@dataclass(frozen=True)
class SiteLabels:
    """The probes' labels on a (cropped) site: tall cells, class-6 cells, tall vegetation
    cells, tall class-6 blobs with their sizes, those of >= 10 m2 (40 cells), and the 1 m edge
    band of class 6."""

    tall: np.ndarray
    building: np.ndarray
    veg: np.ndarray
    blobs: np.ndarray
    blob_cells: np.ndarray
    big: np.ndarray
    edge: np.ndarray

    def gate_scores(self, pred: np.ndarray) -> dict[str, Any]:
        """Cell P/R/F1 of ``pred`` against class 6, and what a gate ``pred`` costs."""
        row: dict[str, Any] = _prf(pred, self.building)
        veg = self.veg
        row["veg_tall_removed"] = round(int((veg & ~pred).sum()) / max(int(veg.sum()), 1), 4)
        lost = self.tall & self.building & ~pred
        edge_share = float(self.edge[lost].mean()) if lost.any() else 0.0
        row["bld_removed_in_1m_edge"] = round(edge_share, 3)
        kept = np.bincount(self.blobs[pred & self.building], minlength=len(self.blob_cells))
        row["buildings_ge10m2_mostly_removed"] = int(
            np.sum(self.big & (kept < 0.5 * self.blob_cells))
        )
        return row


def site_labels(ndsm: np.ndarray, classes: np.ndarray, veg_classes: tuple[int, ...]) -> SiteLabels:
    """:class:`SiteLabels` of a site's nDSM (m) and lidar classes."""
    tall = np.nan_to_num(ndsm, nan=-1.0) >= TALL_M
    building = classes == 6
    blobs, n_blobs = ndimage.label(tall & building)
    blob_cells = np.bincount(blobs.ravel(), minlength=n_blobs + 1)
    big = blob_cells >= 40  # 10 m2
    big[0] = False
    return SiteLabels(
        tall=tall,
        building=building,
        veg=tall & np.isin(classes, veg_classes),
        blobs=blobs,
        blob_cells=blob_cells,
        big=big,
        edge=building & (ndimage.distance_transform_edt(building) <= 2),
    )


def _rasterise(
    files: list[Path], grid: WorkingGrid, crs: str | None = None
) -> dict[str, np.ndarray]:
    survey = scan_point_clouds(files, crs_override=crs)
    params = PointCloudParams()
    records = window_points(survey, grid, Window(0, 0, grid.width, grid.height))
    shape = (grid.height, grid.width)
    r = rasterise_records(records, shape, 0.5, survey=survey, params=params)
    out: dict[str, np.ndarray] = {"ndsm": r.dsm - r.dtm, "classes": r.classes}
    for mode in ("first", "all"):
        out[f"multi_{mode}"], out[f"total_{mode}"] = multi_return_counts(
            records, shape, returns=mode
        )
    return out


def _crop(layers: dict[str, np.ndarray], r0: int, c0: int, h: int, w: int) -> dict[str, Any]:
    return {k: v[r0 : r0 + h, c0 : c0 + w] for k, v in layers.items()}


def _check_ingest(name: str, layers: dict[str, np.ndarray], folder: Path) -> None:
    """Print how our nDSM/classes compare with the ingest output on the same grid."""
    import rasterio

    if not (folder / "ndsm.tif").exists():
        print(json.dumps({"site": name, "kind": "ingest_check", "missing": str(folder)}))
        return
    with rasterio.open(folder / "ndsm.tif") as s:
        ndsm = s.read(1, masked=True).filled(np.nan)
    with rasterio.open(folder / "classes.tif") as s:
        classes = s.read(1)
    both = np.isfinite(ndsm) & np.isfinite(layers["ndsm"])
    diff = np.abs(ndsm[both] - layers["ndsm"][both])
    print(
        json.dumps(
            {
                "site": name,
                "kind": "ingest_check",
                "ndsm_abs_diff_p99_m": round(float(np.percentile(diff, 99)), 3),
                "tall_agreement": round(
                    float(np.mean((ndsm[both] >= TALL_M) == (layers["ndsm"][both] >= TALL_M))), 4
                ),
                "classes_equal": round(float(np.mean(classes == layers["classes"])), 4),
            }
        )
    )


def _report(
    site: str,
    layers: dict[str, np.ndarray],
    veg_classes: tuple[int, ...],
    box: tuple[int, int, int, int] | None = None,
) -> None:
    """Print dist and gate rows; windows use the whole layers, then ``box`` (r0, c0, h, w)."""
    r0, c0, h, w = box if box is not None else (0, 0, *layers["ndsm"].shape)

    def crop(a: np.ndarray) -> np.ndarray:
        return a[r0 : r0 + h, c0 : c0 + w]

    lab = site_labels(crop(layers["ndsm"]), crop(layers["classes"]), veg_classes)
    tall, building, veg = lab.tall, lab.building, lab.veg
    pulses = crop(layers["total_first"])[tall]
    head = {"site": site, "kind": "gate", "gate": "none", **_prf(tall, building)}
    head.update(
        buildings_ge10m2=int(lab.big.sum()), pulses_per_tall_cell_p50=float(np.median(pulses))
    )
    print(json.dumps(head))
    for mode in ("first", "all"):
        for kind in WINDOWS:
            share = crop(_windowed(layers[f"multi_{mode}"], layers[f"total_{mode}"], kind))
            row = {"site": site, "kind": "dist", "returns": mode, "window": kind}
            row["building_tall"] = _pcts(share[tall & building])
            row["vegetation_tall"] = _pcts(share[veg])
            row["tall_nan_share"] = round(float(np.mean(~np.isfinite(share[tall]))), 4)
            print(json.dumps(row))
            for t in THRESHOLDS:
                # NaN share (no pulse in the window): no evidence, the cell is kept.
                pred = tall & ~(np.nan_to_num(share, nan=0.0) > t)
                row = {"site": site, "kind": "gate", "returns": mode, "window": kind}
                row.update(threshold=t, **lab.gate_scores(pred))
                print(json.dumps(row))


def site_grids(root: Path, gsd_m: float = 0.5) -> dict[str, Any]:
    """The probes' two sites: Montpellier's six LAZ tiles on IGN's grid (cells centred on
    multiples of ``gsd_m``) with the (row, col) of tile 77055_627760's corner in it, and
    Delft's two files on the grid of the ingest output /tmp/delft when present."""
    import rasterio

    mtp_files = sorted((root / "montpellier").glob("*.laz"))
    survey = scan_point_clouds(mtp_files, crs_override=None)
    grid = WorkingGrid.from_bounds(survey.crs, survey.bounds, gsd_m, origin_m=(0.25, 0.25))
    c0 = round((MTP_TILE_ORIGIN[0] - grid.transform.c) / gsd_m)
    r0 = round((grid.transform.f - MTP_TILE_ORIGIN[1]) / gsd_m)
    delft_files = sorted((root / "delft").glob("*.laz"))
    ref = Path("/tmp/delft/rasters/ndsm.tif")
    dsurvey = scan_point_clouds(delft_files, crs_override=DELFT_CRS)
    if ref.exists():
        with rasterio.open(ref) as s:
            dgrid = WorkingGrid(
                crs=dsurvey.crs, transform=s.transform, width=s.width, height=s.height
            )
    else:
        dgrid = WorkingGrid.from_bounds(dsurvey.crs, dsurvey.bounds, gsd_m)
    return {
        "montpellier": (mtp_files, grid, (r0, c0)),
        "delft": (delft_files, dgrid, ref.parent),
    }


def main(argv: list[str]) -> int:
    root = Path(argv[1]) if len(argv) > 1 else default_data_dir(Path(__file__).resolve().parents[1])
    sites = site_grids(root)
    mtp_files, grid, (r0, c0) = sites["montpellier"]
    mtp = _rasterise(mtp_files, grid)
    # Windowed layers are computed on the whole extent, then cropped: no artificial tile edge.
    tile = _crop(mtp, r0, c0, 101, 101)
    _check_ingest("montpellier_77055_627760", tile, Path("/tmp/mtp/rasters"))
    _report("montpellier_6tiles", mtp, (3, 4, 5))
    _report("montpellier_77055_627760", mtp, (3, 4, 5), (r0, c0, 101, 101))
    delft_files, dgrid, ingest_dir = sites["delft"]
    delft = _rasterise(delft_files, dgrid, DELFT_CRS)
    _check_ingest("delft", delft, ingest_dir)
    _report("delft", delft, (1,))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
