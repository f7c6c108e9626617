"""Deterministic, atomic writers: GeoTIFF written in strips, GeoJSON, JSON and text.

Every file is written to a temporary name in its destination folder and moved into place
with ``os.replace`` once complete, so a final path never holds a half-written file.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from affine import Affine
from rasterio.crs import CRS
from rasterio.windows import Window
from shapely.geometry import mapping
from shapely.geometry.base import BaseGeometry

BLOCK = 256
# fixed creation options: same inputs, same bytes
_GTIFF = {
    "tiled": True,
    "blockxsize": BLOCK,
    "blockysize": BLOCK,
    "compress": "deflate",
    "zlevel": 6,
}


@contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; move it to ``final`` if the block succeeds."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(final: Path, text: str) -> None:
    """Write UTF-8 text atomically."""
    with atomic_path(final) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(final: Path, obj: Any) -> None:
    """Write JSON atomically with the keys in insertion order (deterministic)."""
    write_text(final, json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=False) + "\n")


def round_coords(obj: Any, ndigits: int) -> Any:
    """Round every float of nested coordinate lists/tuples; tuples become lists."""
    if isinstance(obj, (list, tuple)):
        return [round_coords(o, ndigits) for o in obj]
    return round(float(obj), ndigits) + 0.0  # + 0.0 turns -0.0 into 0.0


def geometry_json(geom: BaseGeometry, ndigits: int) -> dict[str, Any]:
    """GeoJSON geometry dict with rounded coordinates."""
    m = mapping(geom)
    return {"type": m["type"], "coordinates": round_coords(m["coordinates"], ndigits)}


def write_geojson(
    final: Path,
    features: list[dict[str, Any]],
    *,
    name: str,
    crs_urn: str | None = None,
) -> None:
    """Write a FeatureCollection, one feature per line, atomically.

    ``crs_urn`` adds the (pre-RFC 7946) top-level ``crs`` member that GDAL/OGR reads; leave it
    out for RFC 7946 lon/lat files.
    """
    head: dict[str, Any] = {"type": "FeatureCollection", "name": name}
    if crs_urn:
        head["crs"] = {"type": "name", "properties": {"name": crs_urn}}
    lines = [
        json.dumps(f, ensure_ascii=False, allow_nan=False, separators=(",", ":")) for f in features
    ]
    body = json.dumps(head, separators=(",", ":"))[:-1]
    text = body + ',"features":[\n' + ",\n".join(lines) + "\n]}\n"
    write_text(final, text)


def clean_float(x: float, ndigits: int = 3) -> float:
    """Round a finite float for JSON output."""
    if not math.isfinite(x):
        raise ValueError(f"non-finite value {x!r}")
    return round(float(x), ndigits) + 0.0


class StripWriter:
    """A tiled deflate GeoTIFF written strip by strip to a temporary path, then moved."""

    def __init__(
        self,
        final: Path,
        *,
        width: int,
        height: int,
        count: int,
        dtype: str,
        crs: CRS,
        transform: Affine,
        nodata: float | None,
        predictor: int,
        photometric: str | None = None,
    ) -> None:
        self.final = final
        self.tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp.tif")
        opts = dict(_GTIFF, predictor=predictor)
        if photometric:
            opts["photometric"] = photometric
        if count == 4:
            opts["alpha"] = "YES"
        self._ds = rasterio.open(
            self.tmp,
            "w",
            driver="GTiff",
            width=width,
            height=height,
            count=count,
            dtype=dtype,
            crs=crs,
            transform=transform,
            nodata=nodata,
            **opts,
        )

    def write(self, row0: int, data: np.ndarray) -> None:
        """Write bands ``(count, h, width)`` starting at row ``row0``."""
        self._ds.write(data, window=Window(0, row0, data.shape[-1], data.shape[-2]))

    def commit(self) -> None:
        """Close the file and move it to its final name."""
        self._ds.close()
        os.replace(self.tmp, self.final)

    def abort(self) -> None:
        """Close and delete the temporary file."""
        if not self._ds.closed:
            self._ds.close()
        if self.tmp.exists():
            self.tmp.unlink()
