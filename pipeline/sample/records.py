"""Public building records with injected, book-kept errors (like a real register).

Errors, each building getting at most one: ``missing`` (no record), ``demolished`` (a record
over empty ground), ``offset`` (footprint moved 1-3 m), ``wrong_height`` (height off by more
than 3 m), ``split`` (one building, two records), ``merged`` (two touching buildings, one
record). Correct records keep the true footprint moved by a digitising jitter of at most
0.3 m and a height within 0.5 m (or ``building:levels`` = storeys).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from pyproj import Transformer
from shapely import affinity
from shapely.geometry import Polygon

from pipeline.sample.buildings import Footprint, Rect, footprint_polygon
from pipeline.sample.scene import Scene
from pipeline.sample.writer import clean_float, geometry_json

KINDS = ("missing", "demolished", "offset", "wrong_height", "split", "merged")
LEVEL_M = 3.0  # metres per level when a record gives building:levels


@dataclass(frozen=True)
class Record:
    """One record before id assignment: footprint (survey CRS m) and its height attribute."""

    geometry: Polygon
    height: float | None
    levels: int | None


def _touching_pairs(polys: list[Polygon]) -> list[tuple[int, int]]:
    if len(polys) < 2:
        return []
    tree = shapely.STRtree(polys)
    a, b = tree.query(polys, predicate="intersects")
    keep = a < b
    pairs = [(int(i), int(j)) for i, j in zip(a[keep], b[keep], strict=True)]
    # a shared wall of at least 2 m, not a corner contact
    return [p for p in pairs if polys[p[0]].intersection(polys[p[1]]).length >= 2.0]


def _split(fp: Footprint, rng: np.random.Generator) -> list[Polygon]:
    """Cut a footprint in two across its main axis."""
    u_all0 = min(r.u0 for r in fp.rects)
    u_all1 = max(r.u1 for r in fp.rects)
    big = 1e3
    cut = (u_all0 + u_all1) / 2 + rng.uniform(-0.15, 0.15) * (u_all1 - u_all0)
    halves = []
    for lo, hi in ((-big, cut), (cut, big)):
        half = footprint_polygon((Rect(lo, hi, -big, big),), fp.cx, fp.cy, fp.theta)
        piece = shapely.intersection(fp.polygon, half, grid_size=0.001)
        halves.append(shapely.orient_polygons(piece))
    return halves


def _height_attr(
    true_h: float, storeys: int, rng: np.random.Generator, allow_levels: bool
) -> tuple[float | None, int | None]:
    if allow_levels and abs(storeys * LEVEL_M - true_h) <= 2.0 and rng.random() < 0.3:
        return None, int(storeys)
    return round(true_h + float(np.clip(rng.normal(0.0, 0.2), -0.5, 0.5)), 1), None


def _free_lots(scene: Scene, rng: np.random.Generator, n: int, blocked: Any) -> list[Polygon]:
    """Rectangles on empty ground for demolished buildings."""
    site = scene.coverage.polygon.buffer(-4.0)
    minx, miny, maxx, maxy = site.bounds
    lots: list[Polygon] = []
    for _ in range(200 * max(n, 1)):
        if len(lots) >= n:
            break
        cx, cy = rng.uniform(minx, maxx), rng.uniform(miny, maxy)
        length, width = rng.uniform(9.0, 22.0), rng.uniform(7.0, 12.0)
        theta = scene.roads[0].theta + rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.05)
        poly = footprint_polygon(
            (Rect(-length / 2, length / 2, -width / 2, width / 2),), cx, cy, theta
        )
        if site.contains(poly) and not blocked.intersects(poly):
            lots.append(poly)
            blocked = blocked.union(poly.buffer(3.0))
    return lots


def _assign_kinds(
    polys: list[Polygon], rng: np.random.Generator
) -> tuple[dict[int, str], dict[int, int]]:
    """The discrepancy kind of each building (index) that gets one, and the partner of the
    first building of each ``merged`` pair (touching neighbours, one record for both)."""
    n = len(polys)
    kind_of: dict[int, str] = {}
    partner: dict[int, int] = {}
    pairs = _touching_pairs(polys)
    order = rng.permutation(len(pairs)) if pairs else np.array([], int)
    n_merged = min(len(pairs), max(1, round(0.04 * n))) if pairs else 0
    for k in order:
        if sum(1 for v in kind_of.values() if v == "merged") >= 2 * n_merged:
            break
        i, j = pairs[int(k)]
        if i in kind_of or j in kind_of:
            continue
        kind_of[i] = kind_of[j] = "merged"
        partner[i] = j
    free = [i for i in rng.permutation(n) if int(i) not in kind_of]
    quota = {
        "missing": round(0.10 * n),
        "offset": round(0.08 * n),
        "wrong_height": round(0.08 * n),
        "split": max(1 if n >= 8 else 0, round(0.04 * n)),
    }
    for kind, q in quota.items():
        for _ in range(q):
            if free:
                kind_of[int(free.pop())] = kind
    return kind_of, partner


_Raw = list[tuple[Record, dict[str, Any] | None]]


def _entry(heights: dict[int, float], kind: str, ids: list[int], **details: Any) -> dict[str, Any]:
    """A discrepancy entry (``record_id`` set once the records are numbered)."""
    e = {"record_id": None, "building_ids": ids, "kind": kind, "offset_m": None}
    e.update({"true_height": [clean_float(heights[i]) for i in ids]})
    e.update({"record_height": None, "record_levels": None})
    e.update(details)
    return e


def _building_records(
    scene: Scene,
    heights: dict[int, float],
    kind_of: dict[int, str],
    partner: dict[int, int],
    rng: np.random.Generator,
) -> tuple[_Raw, list[dict[str, Any]]]:
    """Each building's record(s) as its kind makes them, with their discrepancy entries,
    and the entries of the ``missing`` buildings (no record)."""
    raw: _Raw = []
    disc: list[dict[str, Any]] = []
    buildings = scene.buildings
    for idx, b in enumerate(buildings):
        kind = kind_of.get(idx)
        h = heights[b.id]
        storeys = b.roof.storeys
        jitter = np.clip(rng.normal(0.0, 0.1, 2), -0.3, 0.3)
        geom = affinity.translate(b.footprint.polygon, *jitter)
        if kind == "missing":
            disc.append(_entry(heights, "missing", [b.id]))
        elif kind == "merged":
            if idx not in partner:
                continue
            other = buildings[partner[idx]]
            ho = heights[other.id]
            a1, a2 = b.footprint.polygon.area, other.footprint.polygon.area
            union = shapely.union(b.footprint.polygon, other.footprint.polygon, grid_size=0.001)
            rec_h = round((h * a1 + ho * a2) / (a1 + a2), 1)
            rec = Record(shapely.orient_polygons(affinity.translate(union, *jitter)), rec_h, None)
            raw.append((rec, _entry(heights, "merged", [b.id, other.id], record_height=rec_h)))
        elif kind == "offset":
            ang, mag = rng.uniform(0, 2 * np.pi), rng.uniform(1.0, 3.0)
            off = [clean_float(mag * np.cos(ang)), clean_float(mag * np.sin(ang))]
            rh, rl = _height_attr(h, storeys, rng, True)
            rec = Record(affinity.translate(b.footprint.polygon, *off), rh, rl)
            e = _entry(heights, "offset", [b.id], offset_m=off, record_height=rh, record_levels=rl)
            raw.append((rec, e))
        elif kind == "wrong_height":
            delta = rng.uniform(3.5, 9.0)
            rec_h = h + delta if (rng.random() < 0.5 or h - delta < 2.5) else h - delta
            rec_h = round(rec_h, 1)
            e = _entry(heights, "wrong_height", [b.id], record_height=rec_h)
            raw.append((Record(geom, rec_h, None), e))
        elif kind == "split":
            for piece in _split(b.footprint, rng):
                rh, rl = _height_attr(h, storeys, rng, False)
                piece = affinity.translate(piece, *jitter)
                e = _entry(heights, "split", [b.id], record_height=rh)
                raw.append((Record(piece, rh, rl), e))
        else:
            rh, rl = _height_attr(h, storeys, rng, True)
            raw.append((Record(geom, rh, rl), None))
    return raw, disc


def _demolished_records(
    scene: Scene, polys: list[Polygon], heights: dict[int, float], rng: np.random.Generator
) -> _Raw:
    """Records of buildings that are gone: empty lots clear of the buildings (``polys``) and
    the roads."""
    blocked = shapely.union_all(
        [p.buffer(3.0) for p in polys]
        + [r.polygon(scene.coverage.polygon, 2.0) for r in scene.roads]
    )
    raw: _Raw = []
    for lot in _free_lots(scene, rng, max(1, round(0.03 * len(polys))), blocked):
        rec_h = round(float(rng.uniform(3.5, 12.0)), 1)
        e = _entry(heights, "demolished", [], record_height=rec_h)
        raw.append((Record(shapely.orient_polygons(lot), rec_h, None), e))
    return raw


def make_records(
    scene: Scene, heights: dict[int, float], rng: np.random.Generator
) -> tuple[list[tuple[str, Record]], list[dict[str, Any]]]:
    """Records (with ids, in survey CRS, before the global shift) and their discrepancy list.

    Parameters
    ----------
    heights:
        Truth LoD1.2 height (m above ground) per building id.

    Returns
    -------
    records, discrepancies
        ``records`` as (record_id, Record) sorted by id; ``discrepancies`` entries as
        documented in docs/sample.md (offsets in survey CRS metres).
    """
    polys = [b.footprint.polygon for b in scene.buildings]
    kind_of, partner = _assign_kinds(polys, rng)
    raw, disc = _building_records(scene, heights, kind_of, partner, rng)
    raw += _demolished_records(scene, polys, heights, rng)
    # record ids in random order, so that they say nothing of the kind or the building
    ids = rng.permutation(len(raw))
    records: list[tuple[str, Record]] = []
    for (rec, e), k in zip(raw, ids, strict=True):
        rid = f"R{int(k) + 1:06d}"
        records.append((rid, rec))
        if e is not None:
            e["record_id"] = rid
            disc.append(e)
    records.sort(key=lambda t: t[0])
    disc.sort(key=lambda e: (KINDS.index(e["kind"]), e["record_id"] or "", e["building_ids"]))
    return records, disc


def record_features(
    records: list[tuple[str, Record]],
    crs: str,
    shift_m: tuple[float, float],
) -> list[dict[str, Any]]:
    """RFC 7946 features (EPSG:4326 lon/lat, 8 decimals) of records moved by ``shift_m`` (m)."""
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    feats = []
    for rid, rec in records:
        g = affinity.translate(rec.geometry, *shift_m)
        g = shapely.transform(g, lambda xy: np.column_stack(to_ll.transform(xy[:, 0], xy[:, 1])))
        g = shapely.orient_polygons(g)
        props: dict[str, Any] = {"record_id": rid}
        if rec.levels is not None:
            props["building:levels"] = int(rec.levels)
        else:
            props["height"] = float(rec.height)
        feats.append({"type": "Feature", "properties": props, "geometry": geometry_json(g, 8)})
    return feats
