"""``export_twin``: buildings -> ``OUT/twin/`` (GeoJSON, GLB per tile, tileset.json, index.json)."""

from __future__ import annotations

import functools
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyproj
import shapely
from shapely.geometry import Polygon

from pipeline.errors import CRSError, InputDataError
from pipeline.export import attributes as attrs
from pipeline.export import geojson as gj
from pipeline.export.enu import TileFrame, lonlat_of, working_to_lonlat
from pipeline.export.geoid import HeightModel, resolve_height_model
from pipeline.export.geometry import polygons_of, repair_footprints
from pipeline.export.glb import glb_bytes
from pipeline.export.index import (
    Counts,
    HeightsInfo,
    LocalOrigin,
    TileEntry,
    TileSchemeInfo,
    TwinIndex,
)
from pipeline.export.mesh import Block, TileMesh, build_mesh
from pipeline.export.params import ExportParams
from pipeline.export.scheme import TileScheme
from pipeline.export.tileset import TileContent, build_tileset
from pipeline.io.atomic import write_bytes_atomic
from pipeline.io.checksum import sha256_file
from pipeline.types import BBox

LOD13_MIN_COVER = 0.9  # roof parts must cover this share of the footprint, else LoD1.2
EXTENT_DENSIFY = 21  # points per survey edge projected to lon/lat (edges curve in lon/lat)


@dataclass(frozen=True)
class SurveyExtent:
    """Where the survey lies: the root region of a twin without any mesh.

    Attributes
    ----------
    bounds:
        (left, bottom, right, top) of the survey in the working CRS, metres.
    ground_z:
        (lowest, highest) DTM elevation in metres, in the input vertical datum; ``None`` when
        unknown.
    """

    bounds: BBox
    ground_z: tuple[float, float] | None = None


@dataclass
class ExportResult:
    """What :func:`export_twin` wrote (absolute paths) and counted."""

    twin_dir: Path
    buildings_geojson: Path
    tileset: Path
    index: Path
    glbs: list[Path]
    tile_geojsons: list[Path]
    counts: dict[str, int]
    heights_in_ecef: str
    geoid_model: str | None
    warnings: list[str] = field(default_factory=list)


def _creation_time() -> str:
    """Now (UTC), or ``SOURCE_DATE_EPOCH`` when set: the reproducible-builds convention, so a
    rerun (or a resumed run) can produce a byte-identical index."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = datetime.fromtimestamp(int(epoch), UTC) if epoch else datetime.now(UTC)
    return when.isoformat(timespec="seconds")


def _flag(flags: list[list[dict[str, str]]], i: int, code: str, reason: str) -> None:
    flags[i].append({"code": code, "reason": reason})


@functools.lru_cache(maxsize=8)  # once per export, not once per tile
def _crs_label(crs: str) -> str:
    c = pyproj.CRS.from_user_input(crs)
    auth = c.to_authority(min_confidence=90)
    return f"{auth[0]}:{auth[1]}" if auth else c.to_wkt()


def _blocks_of(
    i: int,
    parts: list[Polygon],
    ground: float,
    roof: float,
    roof_parts: list[dict[str, Any]],
    params: ExportParams,
    flags: list[list[dict[str, str]]],
    feature: int,
) -> tuple[list[Block], str]:
    """Prisms of building ``i``: LoD1.3 blocks from roof parts when usable, else LoD1.2."""
    if params.lod13 and roof_parts:
        blocks, footprint_area = [], sum(p.area for p in parts)
        try:
            for rp in roof_parts:
                top = float(rp.get("roof_z", ground + float(rp["height"])))
                for poly in polygons_of(shapely.from_wkt(rp["wkt"]), params.min_area_m2):
                    if np.isfinite(top) and top > ground:
                        blocks.append(Block(poly, ground, top, feature))
        except (KeyError, TypeError, ValueError, shapely.errors.GEOSException) as exc:
            blocks = []
            _flag(flags, i, "lod13_fallback", f"unreadable roof_parts ({exc}); LoD1.2 used")
        else:
            cover = sum(b.polygon.area for b in blocks) / max(footprint_area, 1e-9)
            if blocks and cover >= LOD13_MIN_COVER:
                return blocks, "1.3"
            _flag(
                flags,
                i,
                "lod13_fallback",
                f"roof parts cover {cover:.0%} of the footprint; LoD1.2 used",
            )
    return [Block(p, ground, roof, feature) for p in parts], "1.2"


def _check_input(buildings: Any, working_crs: str) -> pd.DataFrame:
    if not hasattr(buildings, "geometry") or "id" not in buildings.columns:
        raise InputDataError("buildings must be a GeoDataFrame with an 'id' column", field="id")
    if buildings.crs is not None and not pyproj.CRS.from_user_input(buildings.crs).equals(
        pyproj.CRS.from_user_input(working_crs), ignore_axis_order=True
    ):
        raise CRSError(
            f"buildings are in {buildings.crs.to_string()}, not the working CRS {working_crs}",
            field="geometry",
        )
    ids = buildings["id"]
    if ids.isna().any():
        raise InputDataError(f"{int(ids.isna().sum())} buildings have no id", field="id")
    ids = ids.astype(str)
    dup = ids[ids.duplicated()].unique()
    if len(dup):
        raise InputDataError(f"building ids must be unique; repeated: {list(dup[:5])}", field="id")
    frame = pd.DataFrame(buildings.drop(columns=buildings.geometry.name)).copy()
    frame["id"] = ids.to_numpy()
    return frame


def export_twin(
    buildings: Any,
    out_dir: Path,
    *,
    working_crs: str,
    vertical_datum: str | None,
    params: ExportParams,
    extent: SurveyExtent | None = None,
) -> ExportResult:
    """Write the twin for AR clients under ``out_dir/twin/``.

    Parameters
    ----------
    buildings:
        GeoDataFrame in ``working_crs`` (projected, metres): ``id`` (unique), polygon
        footprints, and the heights columns (``ground_z``, ``height`` in metres in the input
        vertical datum; optional ``roof_type``, ``roof_parts``, ``flags``) and crosscheck
        columns (``match``, ``record_id``), any of which may be absent. Every column is
        carried into the GeoJSON.
    out_dir:
        Output folder; ``twin/`` inside it is replaced as a whole (written beside it, then
        renamed), so readers never see a half-written twin. Call under the run lock.
    working_crs:
        CRS of the geometries (e.g. ``"EPSG:5186"``).
    vertical_datum:
        Datum of the heights as stated by the inputs (e.g. ``"EPSG:5709"``, ``"KGD2002"``,
        ``"ellipsoidal"``); ``None`` when not stated (then treated as orthometric).
    params:
        :class:`ExportParams` (tile size, geoid grid, acceptance of orthometric heights...).
    extent:
        The survey's extent. It is used only when no building is meshed: then the tileset's
        root region is the footprints' extent, or else the survey's, at the ground heights.

    Raises
    ------
    GeoidRequiredError
        Orthometric heights, no geoid grid and no ``accept_orthometric`` (nothing written).
    CRSError, InputDataError
        Buildings not in the working CRS, missing or repeated ids.
    """
    frame = _check_input(buildings, working_crs)
    heights = resolve_height_model(vertical_datum, params)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in list(out_dir.glob(".twin.tmp-*")) + list(out_dir.glob(".twin.old-*")):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out_dir / f".twin.tmp-{uuid.uuid4().hex[:12]}"
    try:
        result = _write(
            frame,
            np.asarray(buildings.geometry.values, dtype=object),
            tmp,
            working_crs,
            heights,
            params,
            extent,
        )
        final = out_dir / "twin"
        old = out_dir / f".twin.old-{uuid.uuid4().hex[:12]}"
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _relocate(result, tmp, out_dir / "twin")


def _relocate(r: ExportResult, old: Path, new: Path) -> ExportResult:
    def mv(p: Path) -> Path:
        return new / p.relative_to(old)

    r.twin_dir = new
    r.buildings_geojson, r.tileset, r.index = mv(r.buildings_geojson), mv(r.tileset), mv(r.index)
    r.glbs = [mv(p) for p in r.glbs]
    r.tile_geojsons = [mv(p) for p in r.tile_geojsons]
    return r


@dataclass
class _Buildings:
    """Per building (row of the frame): its repaired footprint and prism heights, the tile it
    falls in, and what the export decided (flags, LoD, meshed)."""

    frame: pd.DataFrame
    parts: list[list[Polygon]]  # the footprint's polygons >= min_area_m2
    footprint: np.ndarray  # shapely (Multi)Polygon or None (skipped)
    repaired: np.ndarray
    skipped: np.ndarray
    ground: np.ndarray  # ground_z, m (input datum)
    height: np.ndarray  # m above ground
    roof: np.ndarray  # ground + height, m (the prisms' top)
    has_height: np.ndarray
    roof_parts: list[Any]  # the heights stage's roof_parts per building (None: none)
    roof_type: np.ndarray
    match: np.ndarray
    record_id: np.ndarray
    tile_of: np.ndarray  # tile id or None
    flags: list[list[dict[str, str]]]
    lod: np.ndarray = field(init=False)
    meshed: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.lod = np.full(len(self.frame), None, dtype=object)
        self.meshed = np.zeros(len(self.frame), dtype=bool)

    @classmethod
    def prepare(
        cls, frame: pd.DataFrame, geoms: np.ndarray, params: ExportParams, scheme: TileScheme
    ) -> _Buildings:
        n = len(frame)
        flags = [
            attrs.upstream_flags(v) for v in frame.get("flags", pd.Series([None] * n)).tolist()
        ]
        parts, repaired, skipped = repair_footprints(geoms, params.min_area_m2)
        for i in np.flatnonzero(repaired):
            _flag(flags, int(i), "geometry_repaired", "invalid footprint repaired (make_valid)")
        for i in np.flatnonzero(skipped):
            _flag(
                flags,
                int(i),
                "geometry_skipped",
                f"no polygon of at least {params.min_area_m2} m2; not meshed, geometry null",
            )
        footprint = np.array(
            [shapely.MultiPolygon(p) if len(p) > 1 else (p[0] if p else None) for p in parts],
            dtype=object,
        )
        ground = attrs.column(frame, "ground_z")
        height = attrs.column(frame, "height")
        has_height = np.isfinite(ground) & np.isfinite(height) & (height > 0)
        for i in np.flatnonzero(~has_height & ~skipped):
            _flag(flags, int(i), "no_height", "ground_z or height missing; footprint only")
        tile_of = np.full(n, None, dtype=object)
        if (~skipped).any():
            tile_of[~skipped] = scheme.assign(footprint[~skipped])
        return cls(
            frame, parts, footprint, repaired, skipped, ground, height, ground + height, has_height,
            frame["roof_parts"].tolist() if "roof_parts" in frame.columns else [None] * n,
            attrs.text(frame, "roof_type"), attrs.text(frame, "match"),
            attrs.text(frame, "record_id"), tile_of, flags,
        )  # fmt: skip

    def tile_ids(self) -> list[str]:
        """The occupied tiles, by column then row."""
        ids = {t for t in self.tile_of if t is not None}
        return sorted(ids, key=lambda s: tuple(map(int, s.split("_"))))


@dataclass
class _TileOut:
    entry: TileEntry
    members: np.ndarray  # rows of the buildings in the tile
    content: TileContent | None = None  # the tileset's content (None: no mesh)
    glb: Path | None = None
    mesh_failed: int = 0  # buildings with a height that produced no mesh


def _write_tile(
    b: _Buildings,
    tid: str,
    twin: Path,
    crs: str,
    heights: HeightModel,
    params: ExportParams,
    scheme: TileScheme,
) -> _TileOut:
    """Mesh the tile's buildings with a height into ``tiles/{tid}.glb`` (ENU frame at the
    tile's footprints, property table of its buildings); its index entry."""
    members = np.flatnonzero(b.tile_of == tid)
    out = _TileOut(_tile_entry(tid, len(members), scheme), members)
    mesh_members = members[b.has_height[members]]
    if not len(mesh_members):
        return out
    frame_t = _tile_frame(b.footprint[mesh_members], b.ground[mesh_members], crs, heights)
    mesh, present = _mesh_buildings(b, mesh_members, crs, heights, params, frame_t)
    out.mesh_failed = len(mesh_members) - len(present)
    if not mesh.empty:
        _write_glb(out, b, mesh, mesh_members[present], frame_t, twin, crs, heights)
    return out


def _tile_entry(tid: str, building_count: int, scheme: TileScheme) -> TileEntry:
    """The index entry of tile ``tid`` (``column_row``) before anything is written for it."""
    col, row = map(int, tid.split("_"))
    return TileEntry(
        id=tid,
        column=col,
        row=row,
        bounds_working=scheme.bounds(col, row),
        bounds_wgs84=None,
        origin=None,
        glb=None,
        geojson=None,
        building_count=building_count,
        mesh_count=0,
    )


def _mesh_buildings(
    b: _Buildings,
    rows: np.ndarray,
    crs: str,
    heights: HeightModel,
    params: ExportParams,
    frame_t: TileFrame,
) -> tuple[TileMesh, np.ndarray]:
    """One mesh of buildings ``rows`` (prisms or roof parts, LoD set per building) in the tile
    frame ``frame_t``; flags the buildings with a part that failed to triangulate and marks
    the meshed ones. Returns the mesh and the sorted positions in ``rows`` that it holds; the
    mesh's feature ids index those (the rows of the GLB's property table)."""
    blocks: list[Block] = []
    for k, i in enumerate(rows):
        parts = attrs.parts(b.roof_parts[i])
        block, b.lod[i] = _blocks_of(
            int(i), b.parts[i], b.ground[i], b.roof[i], parts, params, b.flags, k
        )
        blocks.extend(block)
    mesh, failed = build_mesh(blocks, crs, heights, frame_t)
    for k in {blocks[j].feature for j in failed}:
        _flag(
            b.flags,
            int(rows[k]),
            "mesh_failed",
            "a footprint part could not be triangulated; part left out",
        )
    present = np.unique(mesh.feature_ids)
    b.meshed[rows[present]] = True
    b.lod[rows[np.setdiff1d(np.arange(len(rows)), present)]] = None
    # Feature ids = rows of the property table: renumber densely over meshed ones.
    mesh.feature_ids = np.searchsorted(present, mesh.feature_ids)
    return mesh, present


def _write_glb(
    out: _TileOut,
    b: _Buildings,
    mesh: TileMesh,
    rows: np.ndarray,
    frame_t: TileFrame,
    twin: Path,
    crs: str,
    heights: HeightModel,
) -> None:
    """Write the tile's GLB (``mesh`` of buildings ``rows``, with their property table) and
    fill in its tileset content and index entry (origin, file reference, mesh count)."""
    table = attrs.table(
        rows,
        b.frame,
        b.ground,
        b.height,
        b.roof,
        b.roof_type,
        b.lod,
        b.match,
        b.record_id,
        b.flags,
    )
    tid = out.entry.id
    extras = {"working_crs": _crs_label(crs), "heights_in_ecef": heights.in_ecef}
    data = glb_bytes(mesh, table, frame_t, tile_id=tid, extras=extras)
    out.glb = twin / "tiles" / f"{tid}.glb"
    write_bytes_atomic(out.glb, data)
    pos32 = mesh.positions.astype(np.float32)
    # Bounds of what the GLB really holds (float32, through the y-up round trip).
    out.content = TileContent(
        tid, f"tiles/{tid}.glb", frame_t, pos32.min(0).astype(float), pos32.max(0).astype(float),
        len(rows),
    )  # fmt: skip
    out.entry.origin = LocalOrigin(
        longitude=frame_t.lon, latitude=frame_t.lat, height=frame_t.h, transform=frame_t.transform()
    )
    out.entry.glb = attrs.fileref(twin, out.glb, data)
    out.entry.mesh_count = len(rows)


def _write_geojson(
    b: _Buildings, tiles: list[_TileOut], twin: Path, crs: str, params: ExportParams
) -> tuple[Path, bytes, list[Path], np.ndarray]:
    """``buildings.geojson`` (and ``tiles/{id}.geojson`` when asked) after meshing, when
    flags and LoD are final; each tile entry's lon/lat bounds. Returns the file, its bytes,
    the per-tile files and the footprints in lon/lat (degrees)."""
    frame = b.frame.copy()
    frame["flags"] = b.flags
    frame["tile"] = list(b.tile_of)
    frame["lod"] = list(b.lod)
    for name in ("ground_z", "height"):
        if name not in frame.columns:
            frame[name] = np.nan
    columns = ["id"] + [c for c in frame.columns if c != "id"]
    lonlat = gj.to_lonlat(b.footprint, crs, params.coordinate_decimals)
    feats = gj.features(frame, lonlat, columns, params.attribute_decimals)
    tile_geojsons: list[Path] = []
    for t in tiles:
        tid, members = t.entry.id, t.members
        valid = [g for g in lonlat[members] if g is not None]
        if valid:
            t.entry.bounds_wgs84 = tuple(float(v) for v in shapely.total_bounds(np.asarray(valid)))
        if params.per_tile_geojson:
            data = gj.collection_bytes([feats[i] for i in members], lonlat[members], f"tile {tid}")
            path = twin / "tiles" / f"{tid}.geojson"
            write_bytes_atomic(path, data)
            tile_geojsons.append(path)
            t.entry.geojson = attrs.fileref(twin, path, data)
    all_path = twin / "buildings.geojson"
    all_data = gj.collection_bytes(feats, lonlat, "buildings")
    write_bytes_atomic(all_path, all_data)
    return all_path, all_data, tile_geojsons, lonlat


def _write_tileset(
    b: _Buildings,
    contents: list[TileContent],
    lonlat: np.ndarray,
    twin: Path,
    crs: str,
    heights: HeightModel,
    params: ExportParams,
    extent: SurveyExtent | None,
) -> tuple[Path, bytes]:
    """``tileset.json`` over the tiles' contents; without any mesh, a root region spanning
    the footprints (else the survey)."""
    twin_props = {
        "twin_version": params.twin_version,
        "working_crs": _crs_label(crs),
        "vertical_datum": heights.vertical_datum or "",
        "geoid_model": heights.geoid_model or "",
        "heights_in_ecef": heights.in_ecef,
    }
    fallback = None
    if not contents:
        valid = [g for g in lonlat if g is not None]
        lonlat_bounds = tuple(shapely.total_bounds(np.asarray(valid))) if valid else None
        fallback = _fallback_llh(lonlat_bounds, b.ground[~b.skipped], crs, heights, extent)
    root_ge = params.root_geometric_error_m
    tileset = build_tileset(
        contents,
        twin_properties=twin_props,
        root_geometric_error=params.tile_size_m / 2 if root_ge is None else root_ge,
        tileset_version=params.twin_version,
        fallback_llh=fallback,
    )
    path = twin / "tileset.json"
    data = (json.dumps(tileset, indent=1, allow_nan=False) + "\n").encode()
    write_bytes_atomic(path, data)
    return path, data


def _write(
    frame: pd.DataFrame,
    geoms: np.ndarray,
    twin: Path,
    crs: str,
    heights: HeightModel,
    params: ExportParams,
    extent: SurveyExtent | None,
) -> ExportResult:
    """Every file of the twin, ``index.json`` last (it names and checksums the others)."""
    scheme = TileScheme(params.tile_size_m, params.tile_origin)
    b = _Buildings.prepare(frame, geoms, params, scheme)
    (twin / "tiles").mkdir(parents=True, exist_ok=True)
    tiles = [_write_tile(b, tid, twin, crs, heights, params, scheme) for tid in b.tile_ids()]
    all_path, all_data, tile_geojsons, lonlat = _write_geojson(b, tiles, twin, crs, params)
    contents = [t.content for t in tiles if t.content is not None]
    ts_path, ts_data = _write_tileset(b, contents, lonlat, twin, crs, heights, params, extent)
    glbs = [t.glb for t in tiles if t.glb is not None]
    counts = Counts(
        buildings=len(frame),
        meshed=int(b.meshed.sum()),
        lod13=int(np.sum(b.lod == "1.3")),
        without_height=int(np.sum(~b.has_height & ~b.skipped)),
        geometry_repaired=int(b.repaired.sum()),
        geometry_skipped=int(b.skipped.sum()),
        mesh_failed=sum(t.mesh_failed for t in tiles),
        tiles=len(tiles),
        glbs=len(glbs),
    )
    gpath = heights.geoid_path
    index = TwinIndex(
        twin_version=params.twin_version,
        created=_creation_time(),
        working_crs=_crs_label(crs),
        heights=HeightsInfo(
            vertical_datum=heights.vertical_datum,
            input_reference=heights.input_ref,
            in_ecef=heights.in_ecef,
            geoid_model=heights.geoid_model,
            geoid_grid=gpath.name if gpath else None,
            geoid_grid_sha256=sha256_file(gpath) if gpath else None,
        ),
        tile_scheme=TileSchemeInfo(tile_size_m=params.tile_size_m, origin=params.tile_origin),
        buildings_geojson=attrs.fileref(twin, all_path, all_data),
        tileset=attrs.fileref(twin, ts_path, ts_data),
        counts=counts,
        tiles=[t.entry for t in tiles],
    )
    idx_path = twin / "index.json"
    write_bytes_atomic(idx_path, (index.model_dump_json(indent=2) + "\n").encode())
    return ExportResult(
        twin_dir=twin,
        buildings_geojson=all_path,
        tileset=ts_path,
        index=idx_path,
        glbs=glbs,
        tile_geojsons=tile_geojsons,
        counts=counts.model_dump(),
        heights_in_ecef=heights.in_ecef,
        geoid_model=heights.geoid_model,
    )


def _fallback_llh(
    lonlat_bounds: BBox | None,
    ground: np.ndarray,
    crs: str,
    heights: HeightModel,
    extent: SurveyExtent | None,
) -> np.ndarray | None:
    """Points (lon, lat degrees, ellipsoidal h m) spanning a twin without meshes.

    Horizontally the footprints, else the survey; vertically the footprints' ground heights,
    else the survey's DTM range, else 0 m in the input datum.
    """
    if lonlat_bounds is None and extent is not None:
        lonlat_bounds = working_to_lonlat(crs).transform_bounds(
            *extent.bounds, densify_pts=EXTENT_DENSIFY
        )
    if lonlat_bounds is None:
        return None
    ground = ground[np.isfinite(ground)]
    if len(ground):
        z = [float(ground.min()), float(ground.max())]
    elif extent is not None and extent.ground_z is not None:
        z = list(extent.ground_z)
    else:
        z = [0.0]
    w, s, e, n = lonlat_bounds
    lon, lat, zz = (a.ravel() for a in np.meshgrid([w, e], [s, n], z, indexing="ij"))
    return np.column_stack([lon, lat, heights.to_ellipsoidal(lon, lat, zz)])


def _tile_frame(
    footprints: np.ndarray, ground: np.ndarray, crs: str, heights: HeightModel
) -> TileFrame:
    """ENU origin: centre of the tile's footprints, at the lowest ground (ellipsoidal)."""
    b = shapely.total_bounds(footprints)
    lon, lat = lonlat_of(crs, [(b[0] + b[2]) / 2], [(b[1] + b[3]) / 2])
    h = heights.to_ellipsoidal(lon, lat, [float(np.min(ground))])
    return TileFrame(float(lon[0]), float(lat[0]), round(float(h[0]), 3))
