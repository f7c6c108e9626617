"""RFC 7946 GeoJSON of the buildings: WGS 84 longitude/latitude, right-hand rule, no ``crs``.

* Coordinates are (longitude, latitude) degrees (RFC 7946 sect. 3.1.1, 4), 2D: the building's
  heights are attributes (metres, input vertical datum), not coordinates.
* Snapped to ``10**-decimals`` degrees with GEOS's precision reducer (``shapely.set_precision``),
  which keeps polygons valid; 7 decimals ~ 1 cm (RFC 7946 sect. 11.2 recommends ~6-7).
* Exterior rings counter-clockwise, holes clockwise (sect. 3.1.6).
* Every attribute of the input frame goes into ``properties`` (lists and dicts as JSON;
  NaN as null; floats rounded to ``attribute_decimals``), plus ``tile`` and ``lod``; the
  building id is also the feature ``id``. A building whose footprint could not be repaired
  has ``"geometry": null`` (sect. 3.2) and a ``geometry_skipped`` flag.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray
from shapely.geometry import mapping

from pipeline.export.enu import working_to_lonlat


def to_lonlat(geoms: NDArray, crs: str, decimals: int) -> NDArray:
    """Working-CRS polygons -> WGS 84 lon/lat polygons, snapped and RFC 7946-oriented."""
    tr = working_to_lonlat(crs)

    def fwd(xy: NDArray) -> NDArray:
        lon, lat = tr.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([lon, lat])

    g = np.asarray(geoms, dtype=object)
    ok = ~shapely.is_missing(g)
    out = np.full(len(g), None, dtype=object)
    if ok.any():
        ll = shapely.transform(g[ok], fwd)
        ll = shapely.set_precision(ll, 10.0**-decimals)
        out[ok] = shapely.orient_polygons(ll, exterior_cw=False)
    return out


def _value(v: Any, decimals: int) -> Any:
    """A JSON-safe value: numpy scalars to Python, NaN to None, floats rounded."""
    if v is None or v is pd.NA or v is pd.NaT:
        return None
    if isinstance(v, np.ndarray):
        return [_value(x, decimals) for x in v.tolist()]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return None if not math.isfinite(v) else round(v, decimals)
    if isinstance(v, dict):
        return {str(k): _value(x, decimals) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_value(x, decimals) for x in v]
    if hasattr(v, "model_dump"):
        return _value(v.model_dump(), decimals)
    if isinstance(v, bool | int | str):
        return v
    return str(v)


def features(
    frame: pd.DataFrame, lonlat: NDArray, columns: Iterable[str], decimals: int
) -> list[dict[str, Any]]:
    """GeoJSON Feature dicts, one per row of ``frame`` (``lonlat`` aligned with its rows)."""
    cols = list(columns)
    records = frame[cols].to_dict(orient="records")
    out = []
    for rec, geom in zip(records, lonlat, strict=True):
        props = {k: _value(v, decimals) for k, v in rec.items()}
        out.append(
            {
                "type": "Feature",
                "id": props["id"],
                "geometry": None if geom is None or geom.is_empty else mapping(geom),
                "properties": props,
            }
        )
    return out


def collection_bytes(feats: list[dict[str, Any]], lonlat: NDArray, name: str) -> bytes:
    """FeatureCollection bytes (UTF-8) with a ``bbox``; no ``crs`` member (RFC 7946 sect. 4)."""
    doc: dict[str, Any] = {"type": "FeatureCollection", "name": name}
    valid = [g for g in lonlat if g is not None and not g.is_empty]
    if valid:
        b = shapely.total_bounds(np.asarray(valid, dtype=object))
        doc["bbox"] = [float(x) for x in b]
    doc["features"] = feats
    # Compact separators: the survey file can hold many thousands of buildings.
    text = json.dumps(doc, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
    return (text + "\n").encode("utf-8")
