"""The 3D Metadata schema shared by the GLBs (EXT_structural_metadata) and the tileset.

One class per entity: ``building`` (a feature of a GLB: property table rows, feature id =
row), ``tile`` (tile metadata in tileset.json) and ``twin`` (tileset metadata). Heights are
metres; elevations (``ground_z``, ``roof_z``) are in the input vertical datum, as in the
GeoJSON; the placed geometry is in WGS 84 ellipsoidal heights (see ``twin.heights_in_ecef``).
"""

from __future__ import annotations

from typing import Any

SCHEMA_ID = "twin_buildings"

# name -> (type, componentType or None, description); order = property table order
BUILDING_PROPERTIES: dict[str, tuple[str, str | None, str]] = {
    "id": ("STRING", None, "Building id, the same as in buildings.geojson."),
    "height": ("SCALAR", "FLOAT32", "LoD1.2 height above ground_z, metres."),
    "ground_z": ("SCALAR", "FLOAT64", "Ground elevation, metres, input vertical datum."),
    "roof_z": ("SCALAR", "FLOAT64", "LoD1.2 roof elevation, metres, input vertical datum."),
    "roof_type": ("STRING", None, "flat, shed, gable, hip, multi-level, complex; empty: unknown."),
    "lod": ("STRING", None, "1.2 (prism) or 1.3 (blocks from roof parts)."),
    "match": ("STRING", None, "Cross-check class against the public records; empty: none."),
    "record_id": ("STRING", None, "Matched public record id; empty: none."),
    "flags": ("STRING", None, "Comma-separated flag codes (heights, crosscheck, export)."),
}

OPTIONAL_STRINGS = {"roof_type", "match", "record_id", "flags"}

TILE_PROPERTIES: dict[str, tuple[str, str | None, str]] = {
    "tile_id": ("STRING", None, "Tile id (column_row of the fixed grid in the working CRS)."),
    "origin_longitude": ("SCALAR", "FLOAT64", "ENU origin longitude, degrees (EPSG:4979)."),
    "origin_latitude": ("SCALAR", "FLOAT64", "ENU origin latitude, degrees (EPSG:4979)."),
    "origin_height": ("SCALAR", "FLOAT64", "ENU origin height, metres above WGS 84 ellipsoid."),
    "building_count": ("SCALAR", "UINT32", "Buildings meshed in this tile."),
}

TWIN_PROPERTIES: dict[str, tuple[str, str | None, str]] = {
    "twin_version": ("STRING", None, "Version of the twin."),
    "working_crs": ("STRING", None, "Working CRS of the survey (authority code or WKT)."),
    "vertical_datum": ("STRING", None, "Vertical datum of the input heights; empty: unstated."),
    "geoid_model": ("STRING", None, "Geoid model used for h = H + N; empty: none."),
    "heights_in_ecef": (
        "STRING",
        None,
        "ellipsoidal, orthometric-converted, or orthometric-unconverted (explicitly accepted).",
    ),
}


def _class(name: str, props: dict[str, tuple[str, str | None, str]], required: set[str]) -> dict:
    out: dict[str, Any] = {}
    for key, (typ, comp, desc) in props.items():
        p: dict[str, Any] = {"type": typ, "description": desc}
        if comp is not None:
            p["componentType"] = comp
        if key in required:
            p["required"] = True
        elif typ == "STRING":
            p["noData"] = ""
        out[key] = p
    return {"name": name, "properties": out}


def building_class() -> dict[str, Any]:
    required = set(BUILDING_PROPERTIES) - OPTIONAL_STRINGS
    return _class("Building", BUILDING_PROPERTIES, required)


def schema(*, with_tiles: bool) -> dict[str, Any]:
    """Metadata schema: building class only (GLB) or building, tile and twin (tileset)."""
    classes: dict[str, Any] = {"building": building_class()}
    if with_tiles:
        classes["tile"] = _class("Tile", TILE_PROPERTIES, set(TILE_PROPERTIES))
        classes["twin"] = _class(
            "Twin", TWIN_PROPERTIES, {"twin_version", "working_crs", "heights_in_ecef"}
        )
    return {"id": SCHEMA_ID, "classes": classes}
