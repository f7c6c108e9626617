"""Vector layers: GeoPackage writing with stable bytes, and per-tile reads.

GDAL stamps GeoPackages with the current time (``gpkg_contents.last_change``); the runner's
cache and the kill-and-resume guarantee need the same content to give the same bytes, so every
write fixes that stamp (``OGR_CURRENT_DATE``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import geopandas as gpd
import pyogrio
from pyogrio.errors import DataSourceError

from pipeline.errors import InputIOError
from pipeline.io.atomic import atomic_path
from pipeline.types import BBox

#: Building columns that hold lists or dicts (stored as JSON text in GeoPackages).
NESTED_COLUMNS = ("flags", "roof_planes", "roof_parts", "record_ids", "detection_ids")

#: Timestamp written into every GeoPackage we produce (content, not time, identifies a file).
FIXED_DATE = "2000-01-01T00:00:00.000Z"


def write_gpkg(layers: Mapping[str, gpd.GeoDataFrame], path: str | Path) -> None:
    """Write ``layers`` (name -> frame) into one GeoPackage at ``path``, atomically.

    List and dict values are stored as JSON text (:func:`encode_nested`).
    """
    # A process-wide GDAL option; every GeoPackage this package writes wants the same value.
    pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": FIXED_DATE})
    with atomic_path(path) as tmp:
        for i, (name, frame) in enumerate(layers.items()):
            pyogrio.write_dataframe(
                encode_nested(frame),
                tmp,
                layer=name,
                driver="GPKG",
                append=i > 0,
                layer_options={"SPATIAL_INDEX": "YES"},
            )


def read_layer(path: str | Path, layer: str, *, bbox: BBox | None = None) -> gpd.GeoDataFrame:
    """Read ``layer`` of ``path``, optionally only features intersecting ``bbox`` (layer CRS)."""
    try:
        return pyogrio.read_dataframe(path, layer=layer, bbox=bbox)
    except DataSourceError as exc:
        raise InputIOError(f"cannot read layer {layer!r} ({exc})", path=path) from None


def encode_nested(frame: gpd.GeoDataFrame) -> gpd.GeoDataFrame:
    """Lists and dicts become JSON text (GeoPackage columns are scalar).

    :func:`decode_nested` reverses it.
    """
    out = frame.copy()
    for col in out.columns:
        # lists and dicts live only in object columns (an empty string column maps to strings)
        if col == out.geometry.name or out[col].dtype != object:
            continue
        nested = out[col].map(lambda v: isinstance(v, list | tuple | dict))
        if nested.any():
            out[col] = out[col].map(
                lambda v: (
                    json.dumps(list(v) if isinstance(v, tuple) else v, sort_keys=True)
                    if isinstance(v, list | tuple | dict)
                    else v
                )
            )
    return out


def _decode(value: object) -> object:
    # Only text that encode_nested wrote is decoded; a plain string value stays a string.
    if isinstance(value, str) and value[:1] in ("[", "{"):
        return json.loads(value)
    return value


def decode_nested(
    frame: gpd.GeoDataFrame, columns: tuple[str, ...] = NESTED_COLUMNS
) -> gpd.GeoDataFrame:
    """JSON text columns written by :func:`encode_nested` back to lists and dicts."""
    out = frame.copy()
    for col in columns:
        if col in out.columns:
            out[col] = out[col].map(_decode)
    return out
