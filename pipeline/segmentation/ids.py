"""Stable building ids derived from geometry in the working CRS.

``id = "b" + blake2b("{ix}:{iy}")[:12 hex]`` where ``(ix, iy)`` is the footprint centroid
rounded to ``grid_m`` (default 1 m). The same building gets the same id on a rerun and when a
neighbouring tile changes, independent of run order; a footprint change that moves the centroid
across a rounding boundary changes the id. Ties (two footprints whose centroids round to the
same cell, e.g. a building in another's courtyard) get ``-2``, ``-3``... by descending area.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry


def building_ids(footprints: Sequence[BaseGeometry], *, grid_m: float = 1.0) -> list[str]:
    """Stable ids of ``footprints`` (working CRS, metres)."""
    if len(footprints) == 0:
        return []
    geoms = np.asarray(footprints, dtype=object)
    c = shapely.get_coordinates(shapely.centroid(geoms))
    cells = np.round(c / grid_m).astype(np.int64)
    base = [
        "b" + hashlib.blake2b(f"{ix}:{iy}".encode(), digest_size=6).hexdigest() for ix, iy in cells
    ]
    area = shapely.area(geoms)
    out = list(base)
    seen: dict[str, int] = {}
    for i in np.argsort(-area, kind="stable"):
        k = seen.get(base[i], 0) + 1
        seen[base[i]] = k
        if k > 1:
            out[i] = f"{base[i]}-{k}"
    return out
