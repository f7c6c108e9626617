"""3D Tiles 1.1 ``tileset.json``: a root with one child tile per GLB.

* root: ``region`` bounding volume (EPSG:4979 radians, ellipsoidal heights) that contains every
  child's box, ``refine: "ADD"``, geometric error ``root_geometric_error_m`` (default half a
  tile side): rendered with no children, the buildings are missing, an error of that order.
* child: ``transform`` = tile ENU -> ECEF (column-major), ``box`` = the axis-aligned box of
  the GLB's vertices in the tile frame (z-up; glTF content is rotated y-up -> z-up by the
  runtime before the transform, 3D Tiles 1.1 sect. "glTF transforms"), padded 1 cm;
  geometric error 0 (leaf: the LoD1 content is the full detail), tile ``metadata``.
* ``schema`` (3D Metadata: classes building, tile, twin) and tileset ``metadata`` (twin:
  version, working CRS, vertical datum, geoid model, what the ECEF heights are).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.export.enu import TileFrame
from pipeline.export.metadata import schema

BOX_PAD_M = 0.01
REGION_PAD_RAD = 2e-7  # ~1.3 m: covers straight box edges between corners
REGION_PAD_H_M = 1.0  # covers the sagitta of box edges (~1 mm per 250 m) with margin


@dataclass(frozen=True)
class TileContent:
    """What the tileset needs of one written GLB."""

    tile_id: str
    uri: str
    frame: TileFrame
    enu_min: NDArray  # (3,) of the float32 vertices, metres
    enu_max: NDArray
    building_count: int


def box_of(lo: NDArray, hi: NDArray, pad: float = BOX_PAD_M) -> list[float]:
    """3D Tiles ``box`` (centre, three half-axes) of an axis-aligned box, metres."""
    lo, hi = np.asarray(lo, float) - pad, np.asarray(hi, float) + pad
    c, h = (lo + hi) / 2, (hi - lo) / 2
    return [*map(float, c), float(h[0]), 0.0, 0.0, 0.0, float(h[1]), 0.0, 0.0, 0.0, float(h[2])]


def box_corners(box: list[float]) -> NDArray:
    """The 8 corners (8, 3) of a 3D Tiles box, in its frame."""
    b = np.asarray(box, float)
    c, axes = b[:3], b[3:].reshape(3, 3)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    return c + signs @ axes


def region_of(llh: NDArray) -> list[float]:
    """3D Tiles ``region`` [west, south, east, north, min h, max h] of lon/lat/h points."""
    lon, lat = np.radians(llh[:, 0]), np.radians(llh[:, 1])
    return [
        float(max(lon.min() - REGION_PAD_RAD, -np.pi)),
        float(max(lat.min() - REGION_PAD_RAD, -np.pi / 2)),
        float(min(lon.max() + REGION_PAD_RAD, np.pi)),
        float(min(lat.max() + REGION_PAD_RAD, np.pi / 2)),
        float(llh[:, 2].min() - REGION_PAD_H_M),
        float(llh[:, 2].max() + REGION_PAD_H_M),
    ]


def build_tileset(
    contents: list[TileContent],
    *,
    twin_properties: dict[str, str],
    root_geometric_error: float,
    tileset_version: str,
    fallback_llh: NDArray | None = None,
) -> dict[str, Any]:
    """The tileset.json document.

    Parameters
    ----------
    contents:
        One per GLB (may be empty: then the root has no children and ``fallback_llh``, points
        (lon, lat, h) around the survey, gives the root region).
    twin_properties:
        Values of the ``twin`` class for the tileset metadata (empty strings are omitted).
    """
    children, corners = [], []
    for c in contents:
        box = box_of(c.enu_min, c.enu_max)
        corners.append(c.frame.to_geodetic(box_corners(box)))
        children.append(
            {
                "boundingVolume": {"box": box},
                "geometricError": 0.0,
                "transform": c.frame.transform(),
                "content": {"uri": c.uri},
                "metadata": {
                    "class": "tile",
                    "properties": {
                        "tile_id": c.tile_id,
                        "origin_longitude": c.frame.lon,
                        "origin_latitude": c.frame.lat,
                        "origin_height": c.frame.h,
                        "building_count": c.building_count,
                    },
                },
            }
        )
    if corners:
        llh = np.concatenate(corners)
    elif fallback_llh is not None and len(fallback_llh):
        llh = np.asarray(fallback_llh, float)
    else:
        llh = np.zeros((1, 3))
    root: dict[str, Any] = {
        "boundingVolume": {"region": region_of(llh)},
        "geometricError": float(root_geometric_error),
        "refine": "ADD",
    }
    if children:
        root["children"] = children
    return {
        "asset": {"version": "1.1", "tilesetVersion": tileset_version},
        "geometricError": float(2.0 * root_geometric_error),
        "schema": schema(with_tiles=True),
        "metadata": {
            "class": "twin",
            "properties": {k: v for k, v in twin_properties.items() if v != ""},
        },
        "root": root,
    }
