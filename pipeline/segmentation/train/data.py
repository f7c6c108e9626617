"""Training data from synthetic sample surveys: model-grid channels and 3-class labels.

Labels: 0 background, 1 building, 2 building edge (building pixels within ``edge_px`` of a
footprint boundary, shared walls of terraced pairs included), so that the model learns to
separate touching buildings. No torch here: the evaluation can use it too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import geopandas as gpd
import numpy as np
import rasterio
from affine import Affine
from rasterio.features import rasterize

from pipeline.sample import generate_sample
from pipeline.segmentation.channels import build_channels, layers_from_rasters
from pipeline.segmentation.resample import to_model_grid


@dataclass
class Scene:
    """One survey on the model grid: channels (C, H, W) float32 raw, labels (H, W) uint8."""

    seed: int
    channels: np.ndarray
    valid: np.ndarray
    labels: np.ndarray
    transform: Affine


def read_survey(folder: Path) -> tuple[dict[str, np.ndarray], Affine, str]:
    """Raw rasters of a sample survey folder (ortho RGBA, dsm, ndsm = dsm - dtm)."""
    with rasterio.open(folder / "odm_orthophoto.tif") as src:
        ortho = src.read()
        transform, crs = src.transform, src.crs.to_wkt()
    with rasterio.open(folder / "dsm.tif") as src:
        dsm = src.read(1)
    with rasterio.open(folder / "dtm.tif") as src:
        dtm = src.read(1)
    bad = (dsm == -9999) | (dtm == -9999)
    ndsm = np.where(bad, np.float32(-9999), dsm - dtm).astype(np.float32)
    return {"ortho": ortho, "dsm": dsm, "ndsm": ndsm}, transform, crs


def label_raster(
    footprints: gpd.GeoSeries,
    transform: Affine,
    shape: tuple[int, int],
    edge_px: int = 2,
    *,
    with_walls: bool = False,
) -> np.ndarray:
    """3-class labels of ``footprints`` on the grid ``transform`` / ``shape``.

    With ``with_walls`` edge pixels next to another building (shared walls) get value 3
    (still class 2, but weighted more in training).
    """
    ids = np.zeros(shape, np.int32)
    if len(footprints):
        ids = rasterize(
            ((g, i + 1) for i, g in enumerate(footprints)),
            out_shape=shape,
            transform=transform,
            fill=0,
            dtype="int32",
        )
    k = np.ones((2 * edge_px + 1, 2 * edge_px + 1), np.uint8)
    idf = ids.astype(np.float32)
    hi = cv2.dilate(idf, k)
    lo = cv2.erode(idf, k)
    edge = (ids > 0) & ((hi != idf) | (lo != idf))
    labels = (ids > 0).astype(np.uint8)
    labels[edge] = 2
    if with_walls:
        # shared walls: near another building's pixels (not background), value 3 (= class 2)
        other = np.where(ids > 0, idf, np.float32(-1))
        lo_b = cv2.erode(np.where(ids > 0, idf, np.float32(1e9)), k)
        wall = (ids > 0) & ((cv2.dilate(other, k) != idf) | (lo_b != idf)) & edge
        wall &= cv2.dilate((ids > 0).astype(np.uint8), k).astype(bool)
        near_bg = cv2.erode((ids > 0).astype(np.uint8), k) == 0
        wall &= ~(near_bg & ~((cv2.dilate(other, k) > idf) | (lo_b < idf)))
        labels[wall] = 3
    return labels


def make_scene(
    seed: int,
    cache: Path,
    channel_names: list[str],
    model_gsd_m: float,
    *,
    extent_m: float = 200.0,
    gsd_m: float = 0.1,
) -> Scene:
    """Generate (or reuse) sample ``seed`` and bring it to the model grid."""
    folder = cache / f"seed{seed}_{extent_m:g}m_{gsd_m:g}"
    if not (folder / "truth" / "buildings.geojson").exists():
        generate_sample(folder, seed=seed, extent_m=extent_m, gsd_m=gsd_m)
    rasters, transform, _ = read_survey(folder)
    layers = to_model_grid(layers_from_rasters(rasters), gsd_m, model_gsd_m)
    stack, valid = build_channels(layers, channel_names, model_gsd_m)
    mt = transform * Affine.scale(model_gsd_m / gsd_m)
    truth = gpd.read_file(folder / "truth" / "buildings.geojson")
    labels = label_raster(truth.geometry, mt, stack.shape[1:], with_walls=True)
    return Scene(seed, stack, valid, labels, mt)


def parse_seeds(spec: str) -> list[int]:
    """The sample seeds a command-line list names: ``"1000-1039,1900"`` -> 1000 ... 1039, 1900
    (ranges inclusive)."""
    out: list[int] = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out
