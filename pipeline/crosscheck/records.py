"""Read public building records from any OGR source into the working CRS.

GeoJSON, GeoPackage, Shapefile, FlatGeobuf, SpatiaLite and OpenStreetMap ``.osm`` /
``.osm.pbf`` (GDAL's OSM driver: closed ``building=*`` ways and building multipolygon
relations, both in its ``multipolygons`` layer) through pyogrio. Invalid footprints are
repaired with ``make_valid`` and counted; heights are parsed from numbers or text and every
value that cannot be used becomes null and is counted, never a silent zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import shapely
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError as PyprojCRSError

from pipeline.crosscheck.params import RecordsMapping
from pipeline.crosscheck.report import RecordsInputSummary
from pipeline.errors import CRSError, InputDataError, InputIOError
from pipeline.types import BBox

#: Columns of the returned records frame (besides ``geometry``).
RECORD_COLUMNS = ("record_id", "record_height", "height_source", "levels")

_OSM_DRIVER = "OSM"
_OSM_LAYER = "multipolygons"
_FEET_M = 0.3048
# "12", "12.5", "12,5", "12 m", "12m", "12 metres", "40 ft", "40'" (whole string, nothing else)
_NUMBER_RE = (
    r"^\s*(?P<num>[+-]?(?:\d+(?:[.,]\d*)?|[.,]\d+))\s*"
    r"(?P<unit>m|meters?|metres?|ft|feet|foot|')?\s*$"
)
_POLYGONAL = (shapely.GeometryType.POLYGON, shapely.GeometryType.MULTIPOLYGON)


class RecordsFormatError(InputDataError):
    """A records source lacks a geometry column, a mapped field, or a usable layer."""


@dataclass
class RecordSet:
    """Records in the working CRS and what happened while reading them.

    Attributes
    ----------
    frame:
        GeoDataFrame (working CRS, metres) with ``record_id`` (str, unique),
        ``record_height`` (float m above ground or NaN), ``height_source`` ('height',
        'levels' or None), ``levels`` (float storeys or NaN) and polygonal ``geometry``.
    summary:
        Counts of repaired, dropped and unparseable values, for the report.
    """

    frame: gpd.GeoDataFrame
    summary: RecordsInputSummary
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ParsedValues:
    """Parsed numbers (NaN when unusable) and counts of what could not be used."""

    values: np.ndarray
    unparseable: int
    out_of_range: int
    examples: list[str]


def parse_lengths(raw: pd.Series, *, max_value: float, allow_units: bool = True) -> ParsedValues:
    """Parse heights or storey counts given as numbers or text.

    Accepts ``12``, ``12.5``, ``12,5`` (decimal comma), ``12 m`` / ``12 metres`` and, if
    ``allow_units``, ``40 ft`` / ``40'`` (feet, converted at 0.3048 m). Anything else
    (``3;4``, ``ca. 10``, ``12-15``) is unparseable; values <= 0 or > ``max_value`` are out of
    range. Both become NaN and are counted; empty/null cells are neither.

    Parameters
    ----------
    raw:
        The field's values as read (numbers, strings or nulls).
    max_value:
        Largest plausible value in the output unit (m, or storeys).
    allow_units:
        False for storey counts: a unit then makes the value unparseable.

    Returns
    -------
    ParsedValues
        ``values`` float64 (metres or storeys), NaN where null or unusable.
    """
    n = len(raw)
    values = np.full(n, np.nan)
    if n == 0:
        return ParsedValues(values, 0, 0, [])
    if pd.api.types.is_numeric_dtype(raw.dtype) and not pd.api.types.is_bool_dtype(raw.dtype):
        values = raw.to_numpy(dtype=float, na_value=np.nan)
        bad_text = np.zeros(n, bool)
    else:
        text = raw.astype("string").str.strip()
        present = text.notna() & (text != "")
        parts = text.str.extract(_NUMBER_RE)
        num = pd.to_numeric(parts["num"].str.replace(",", ".", regex=False), errors="coerce")
        unit = parts["unit"].str.lower()
        feet = unit.isin(["ft", "feet", "foot", "'"]).fillna(False).to_numpy(bool)
        has_unit = unit.notna().to_numpy(bool)
        values = num.to_numpy(dtype=float, na_value=np.nan)
        if allow_units:
            values = np.where(feet, values * _FEET_M, values)
        else:
            values = np.where(has_unit, np.nan, values)
        bad_text = present.to_numpy(bool) & np.isnan(values)
    finite = np.isfinite(values)
    out_of_range = finite & ((values <= 0) | (values > max_value))
    # inf/-inf from numeric sources are out of range too, not "missing"
    out_of_range |= np.isinf(values)
    examples = [str(v) for v in raw[bad_text | out_of_range].head(5).tolist()]
    values = np.where(out_of_range | ~np.isfinite(values), np.nan, values)
    return ParsedValues(values, int(bad_text.sum()), int(out_of_range.sum()), examples)


def _resolve_field(name: str | None, columns: list[str]) -> str | None:
    """The column called ``name`` (exact, else unique case-insensitive match), or None."""
    if name is None:
        return None
    if name in columns:
        return name
    folded = [c for c in columns if c.lower() == name.lower()]
    return folded[0] if len(folded) == 1 else None


def _osm_tag(frame: pd.DataFrame, key: str) -> pd.Series | None:
    """A tag from the OSM driver's ``other_tags`` hstore text (``"k"=>"v",...``)."""
    if "other_tags" not in frame.columns:
        return None
    pattern = r'(?:^|,)"' + key.replace(":", r"\:") + r'"=>"((?:[^"\\]|\\.)*)"'
    return frame["other_tags"].astype("string").str.extract(pattern, expand=False)


def _pick_layer(path: Path, mapping: RecordsMapping, driver: str | None) -> str | None:
    try:
        layers = [str(name) for name in pyogrio.list_layers(path)[:, 0]]
    except Exception as exc:  # pyogrio raises DataSourceError and friends
        raise InputIOError(f"cannot open as a vector source: {exc}", path=path) from exc
    if mapping.layer is not None:
        if mapping.layer not in layers:
            raise RecordsFormatError(
                f"no layer {mapping.layer!r}; layers are {layers}", path=path, field="layer"
            )
        return mapping.layer
    if driver == _OSM_DRIVER:
        return _OSM_LAYER
    if len(layers) == 1:
        return layers[0]
    raise RecordsFormatError(
        f"the source has {len(layers)} layers {layers}: name one in the mapping",
        path=path,
        field="layer",
    )


def _driver_of(path: Path) -> str | None:
    name = path.name.lower()
    if name.endswith((".osm", ".osm.pbf", ".pbf")):
        return _OSM_DRIVER
    return None


def _repair(geoms: np.ndarray) -> tuple[np.ndarray, int, int, int]:
    """Polygonal 2D footprints: (geoms or None, n repaired, n empty/null, n non-polygonal)."""
    geoms = shapely.force_2d(geoms)
    missing = shapely.is_missing(geoms) | shapely.is_empty(geoms)
    n_empty = int(missing.sum())
    types = shapely.get_type_id(geoms)
    polygonal = np.isin(types, _POLYGONAL) & ~missing
    # collections may hold polygons (GML, some SpatiaLite exports): keep their polygon parts
    collection = (types == shapely.GeometryType.GEOMETRYCOLLECTION) & ~missing
    geoms = geoms.copy()
    if collection.any():
        geoms[collection] = _polygon_parts(geoms[collection])
        polygonal |= collection & ~shapely.is_empty(geoms)
    n_non_polygonal = int((~polygonal & ~missing).sum())
    invalid = polygonal & ~shapely.is_valid(geoms)
    n_repaired = int(invalid.sum())
    if n_repaired:
        fixed = shapely.make_valid(geoms[invalid], method="structure", keep_collapsed=False)
        fixed = _polygon_parts(fixed)
        geoms[invalid] = fixed
    keep = polygonal & ~shapely.is_empty(geoms) & (shapely.area(geoms) > 0)
    n_empty += int((polygonal & ~keep).sum())
    geoms = np.where(keep, geoms, None)
    return geoms, n_repaired, n_empty, n_non_polygonal


def _polygon_parts(geoms: np.ndarray) -> np.ndarray:
    """Each geometry reduced to its polygon parts (a MultiPolygon; empty when none)."""
    parts, index = shapely.get_parts(geoms, return_index=True)
    keep = shapely.get_type_id(parts) == shapely.GeometryType.POLYGON
    out = np.array([shapely.MultiPolygon()] * len(geoms), dtype=object)
    if keep.any():
        idx = index[keep]
        grouped = shapely.multipolygons(parts[keep], indices=idx)
        out[np.unique(idx)] = grouped
    return out


def _record_ids(
    frame: pd.DataFrame, id_col: str | None, driver: str | None, fids: np.ndarray | None
) -> pd.Series:
    if id_col is not None:
        ids = frame[id_col].astype("string")
        fallback = pd.Series(np.arange(len(frame)).astype(str), index=frame.index)
        return ids.fillna("row/" + fallback).astype(str)
    if driver == _OSM_DRIVER and {"osm_id", "osm_way_id"} <= set(frame.columns):
        rel = frame["osm_id"].astype("string")
        way = frame["osm_way_id"].astype("string")
        return ("relation/" + rel).fillna("way/" + way).fillna("row/").astype(str)
    if fids is not None:
        return pd.Series(np.asarray(fids).astype(str), index=frame.index)
    return pd.Series(np.arange(len(frame)).astype(str), index=frame.index)


def _unique_ids(ids: pd.Series) -> tuple[pd.Series, int]:
    """Suffix repeated ids with '#2', '#3'... so every record id is unique."""
    rank = ids.groupby(ids).cumcount()
    dup = rank > 0
    out = ids.where(~dup, ids + "#" + (rank + 1).astype(str))
    return out, int(dup.sum())


def inspect_records(
    path: str | Path, mapping: RecordsMapping, *, total_bounds: bool = False
) -> tuple[str, dict[str, Any]]:
    """The layer :func:`read_records` reads and its ``pyogrio.read_info``, without reading
    features: checks that the source opens, the layer exists and holds geometries (the run
    checks this at its start, before the stages that come before the cross-check), then the
    explicitly mapped fields and the CRS. ``total_bounds`` also asks the driver for the
    layer's extent (``info["total_bounds"]``; a scan for drivers that do not store it).

    Raises
    ------
    InputIOError
        The source does not exist or cannot be opened.
    RecordsFormatError
        No geometry column, no usable layer, or an explicitly mapped field is absent.
    CRSError
        No CRS in the source and none in the mapping.
    """
    path = Path(path)
    if not path.exists():
        raise InputIOError("records file does not exist", path=path, field="inputs.records")
    layer = _pick_layer(path, mapping, _driver_of(path))
    try:
        info = pyogrio.read_info(path, layer=layer, force_total_bounds=total_bounds)
    except Exception as exc:
        raise InputIOError(f"cannot read layer {layer!r}: {exc}", path=path) from exc
    if info.get("geometry_type") is None:
        raise RecordsFormatError(
            "the layer has no geometry column (expected building footprints)",
            path=path,
            field="geometry",
        )
    if (_driver_of(path) or info.get("driver")) != _OSM_DRIVER:
        # OSM tags may sit in other_tags, which only the features show
        _fields(path, mapping, [str(f) for f in info["fields"]], None, None, [])
    _source_crs(info.get("crs"), mapping, path)
    return layer, info


class RecordsOutsideSurveyError(InputDataError):
    """No record touches the survey: usually the wrong records file or a CRS mix-up."""


def outside_survey_message(
    n: int | None, records: BBox, survey: BBox, units: str = "working CRS, m", decimals: int = 1
) -> str:
    """What :class:`RecordsOutsideSurveyError` says: both extents, in ``units``."""
    rb, sb = (np.round(np.asarray(b, float), decimals).tolist() for b in (records, survey))
    what = f"none of the {n} records" if n is not None and n >= 0 else "no record"
    return (
        f"{what} lies in the survey: records span {rb}, the survey {sb} ({units}). "
        "Wrong file, or a wrong/missing CRS in the records?"
    )


def check_records_overlap(
    path: str | Path, mapping: RecordsMapping, survey: BBox, crs: str
) -> None:
    """Refuse records whose layer extent (from the driver, before any feature is read as a
    record) does not meet the survey's bounds ``survey`` (working CRS ``crs``, metres).

    Both extents are compared in WGS 84 longitude/latitude, where any source CRS gives finite
    numbers (records from another continent overflow a UTM zone). Conservative: touching
    the bounds is enough here; the cross-check tests the records against the DSM's valid
    area once it has read them. OSM sources are not checked (their extent needs every node).

    Raises
    ------
    RecordsOutsideSurveyError
        The two extents are disjoint (the message gives both, in degrees).
    """
    path = Path(path)
    # an OSM source's extent would need every node: not asked for
    osm = _driver_of(path) == _OSM_DRIVER
    _, full = inspect_records(path, mapping, total_bounds=not osm)
    if osm or full.get("driver") == _OSM_DRIVER:
        return
    bounds = full.get("total_bounds")
    if bounds is None or not np.all(np.isfinite(bounds)) or full.get("features", 0) == 0:
        return
    src = _source_crs(full.get("crs"), mapping, path)
    rec = Transformer.from_crs(src, "EPSG:4326", always_xy=True).transform_bounds(
        *bounds, densify_pts=21
    )
    sur = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform_bounds(
        *survey, densify_pts=21
    )
    if not (np.all(np.isfinite(rec)) and np.all(np.isfinite(sur))):
        return  # left to the cross-check's own test
    if rec[2] < sur[0] or rec[0] > sur[2] or rec[3] < sur[1] or rec[1] > sur[3]:
        raise RecordsOutsideSurveyError(
            outside_survey_message(full.get("features"), rec, sur, "lon/lat degrees", 5),
            path=path,
            field="records",
        )


def _source_crs(crs: Any, mapping: RecordsMapping, path: Path) -> Any:
    """The records' CRS: the source's, else the mapping's ``source_crs``."""
    if crs is not None:
        return crs
    if mapping.source_crs is None:
        raise CRSError(
            "the records declare no CRS; set source_crs in the records mapping",
            path=path,
            field="source_crs",
        )
    return mapping.source_crs


def read_records(path: str | Path, *, mapping: RecordsMapping, working_crs: str) -> RecordSet:
    """Read building records and reproject them to the working CRS.

    Parameters
    ----------
    path:
        Any OGR vector source (GeoJSON, GPKG, SHP, FGB, SpatiaLite, OSM ``.osm``/``.osm.pbf``).
    mapping:
        Which layer and fields hold the id, height (m) and storey count.
    working_crs:
        Projected CRS (metres) of the survey, e.g. ``"EPSG:32618"``.

    Returns
    -------
    RecordSet
        Footprints in ``working_crs`` and the counts of repaired/dropped/unparseable values.

    Raises
    ------
    InputIOError
        The source does not exist or cannot be opened.
    RecordsFormatError
        No geometry column, a mapped field or layer is absent.
    CRSError
        The source has no CRS (and the mapping gives none), or the working CRS is not metric.
    """
    path = Path(path)
    layer, info = inspect_records(path, mapping)
    target = _working_crs(working_crs)
    raw, driver = _read_layer(path, layer)
    driver = driver or info.get("driver")
    notes: list[str] = []
    n_read = len(raw)
    if driver == _OSM_DRIVER and "building" in raw.columns:
        is_building = raw["building"].notna() & (raw["building"].astype("string") != "no")
        raw = raw[is_building.to_numpy(bool)]
    columns = [str(c) for c in raw.columns if c != raw.geometry.name]
    fields = _fields(path, mapping, columns, driver, raw, notes)
    src_crs = _source_crs(raw.crs, mapping, path)
    if raw.crs is None:
        raw = raw.set_crs(src_crs)
    ids = _record_ids(raw, fields["id"], driver, raw.index.to_numpy())
    ids, n_dup = _unique_ids(ids.reset_index(drop=True))
    heights = _RecordHeights.of(raw, fields, mapping)

    geoms, n_repaired, n_empty, n_non_poly = _repair(raw.geometry.to_numpy())
    frame = gpd.GeoDataFrame(
        {
            "record_id": ids.to_numpy(str),
            "record_height": heights.height,
            "height_source": pd.array(heights.source, dtype="string"),
            "levels": heights.levels.values,
        },
        geometry=gpd.GeoSeries(geoms, crs=src_crs),
    )
    frame = frame[~shapely.is_missing(geoms)].reset_index(drop=True)
    frame, n_repaired_after = _reproject(frame, target, working_crs, path)
    h, lv = heights.parsed, heights.levels
    summary = RecordsInputSummary(
        path=str(path),
        layer=layer,
        driver=str(driver) if driver else None,
        source_crs=CRS.from_user_input(src_crs).to_string(),
        features_read=n_read,
        records_used=len(frame),
        geometry_repaired=n_repaired + n_repaired_after,
        geometry_dropped_empty=n_empty,
        geometry_dropped_not_polygon=n_non_poly,
        not_building_dropped=n_read - len(raw),
        duplicate_ids_renamed=n_dup,
        height_field=fields["height"],
        levels_field=fields["levels"],
        id_field=fields["id"],
        height_unparseable=h.unparseable,
        height_out_of_range=h.out_of_range,
        levels_unparseable=lv.unparseable,
        levels_out_of_range=lv.out_of_range,
        height_from_levels=int(heights.from_levels.sum()),
        height_missing=int(frame["record_height"].isna().sum()),
        unparseable_examples=(h.examples + lv.examples)[:10],
    )
    return RecordSet(frame=frame, summary=summary, notes=notes)


def _read_layer(path: Path, layer: str) -> tuple[gpd.GeoDataFrame, str | None]:
    """The layer's features (index = OGR feature id) and the file's driver when its name
    tells it."""
    driver = _driver_of(path)
    try:
        raw = pyogrio.read_dataframe(path, layer=layer, fid_as_index=True)
    except Exception as exc:
        raise InputIOError(f"cannot read layer {layer!r}: {exc}", path=path) from exc
    if not isinstance(raw, gpd.GeoDataFrame) or raw.geometry.name not in raw.columns:
        raise RecordsFormatError(
            "the layer has no geometry column (expected building footprints)",
            path=path,
            field="geometry",
        )
    return raw, driver


@dataclass(frozen=True)
class _RecordHeights:
    """Each record's height (m): its height field where parseable, else its storeys times
    the storey height (``from_levels``); ``source`` says which, None when neither."""

    height: np.ndarray
    source: np.ndarray
    from_levels: np.ndarray
    parsed: ParsedValues  # the height field
    levels: ParsedValues  # the storeys field

    @classmethod
    def of(
        cls, raw: gpd.GeoDataFrame, fields: dict[str, Any], mapping: RecordsMapping
    ) -> _RecordHeights:
        h = parse_lengths(_series(raw, fields["height"]), max_value=mapping.max_height_m)
        lv = parse_lengths(
            _series(raw, fields["levels"]),
            max_value=mapping.max_height_m / mapping.storey_height_m,
            allow_units=False,
        )
        from_levels = np.isnan(h.values) & np.isfinite(lv.values)
        height = np.where(from_levels, lv.values * mapping.storey_height_m, h.values)
        source = np.where(np.isfinite(h.values), "height", np.where(from_levels, "levels", None))
        return cls(height, source, from_levels, h, lv)


def _reproject(
    frame: gpd.GeoDataFrame, target: CRS, working_crs: str, path: Path
) -> tuple[gpd.GeoDataFrame, int]:
    """The records in the working CRS, and how many geometries the reprojection made invalid
    (repaired)."""
    try:
        frame = frame.to_crs(target)
    except Exception as exc:
        raise CRSError(f"cannot reproject records to {working_crs}: {exc}", path=path) from exc
    # reprojection may bend a valid ring into an invalid one (rare, near-degenerate rings)
    bad = ~shapely.is_valid(frame.geometry.to_numpy())
    n_repaired = 0
    if bad.any():
        fixed, n_repaired, _, _ = _repair(frame.geometry.to_numpy()[bad])
        frame.loc[bad, "geometry"] = fixed
        frame = frame[~frame.geometry.isna()].reset_index(drop=True)
    return frame, n_repaired


def _working_crs(working_crs: str) -> CRS:
    try:
        crs = CRS.from_user_input(working_crs)
    except PyprojCRSError as exc:
        raise CRSError(f"unknown working CRS {working_crs!r}", field="working_crs") from exc
    if not crs.is_projected or crs.axis_info[0].unit_name not in ("metre", "meter"):
        raise CRSError(
            f"working CRS {working_crs!r} must be projected in metres", field="working_crs"
        )
    return crs


def _series(frame: pd.DataFrame, spec: str | None) -> pd.Series:
    """The values of a resolved field spec: a column, 'other_tags:<key>' (OSM), or nulls."""
    if spec is None:
        return pd.Series([None] * len(frame), dtype="object", index=frame.index)
    if spec.startswith("other_tags:"):
        tag = _osm_tag(frame, spec.split(":", 1)[1])
        assert tag is not None
        return tag
    return frame[spec]


def _fields(
    path: Path,
    mapping: RecordsMapping,
    columns: list[str],
    driver: str | None,
    frame: pd.DataFrame | None,
    notes: list[str],
) -> dict[str, Any]:
    """Resolve mapped field names against the source's columns (and OSM ``other_tags``, from
    ``frame``)."""
    out: dict[str, Any] = {}
    explicit = mapping.model_fields_set
    for key, attr in (("id", "id_field"), ("height", "height_field"), ("levels", "levels_field")):
        name = getattr(mapping, attr)
        col = _resolve_field(name, columns)
        osm = col is None and name is not None and driver == _OSM_DRIVER and frame is not None
        if osm and _osm_tag(frame, name) is not None:
            col = f"other_tags:{name}"
        if col is None and name is not None:
            if attr in explicit:
                raise RecordsFormatError(
                    f"field {name!r} not found; fields are {columns}", path=path, field=attr
                )
            notes.append(f"default {attr} {name!r} not in {path.name}: not used")
        out[key] = col
    return out
