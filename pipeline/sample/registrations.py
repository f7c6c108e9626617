"""AR object registrations for a sample survey: some placed well, some deliberately wrong.

The sample's ``registrations.json`` exercises the ``validate-registrations`` stage against the
twin the pipeline builds from the same survey. Each object's ``id`` says what it is meant to
show, and ``truth/registrations.json`` lists the expected failing check per object, so tests
and demos can tell a right verdict from a wrong one:

* ``kiosk-open-ground``: a ground object on open ground (expected not to fail);
* ``balloon-between-buildings``: airborne, 20 m above the ground in a gap between buildings,
  seen from a viewpoint 40 m away at eye height (expected not to fail);
* ``antenna-on-roof``: roof-mounted on a flat roof, its base at the true roof height
  (orthometric, the survey's datum; expected not to fail);
* ``signboard-inside-building``: a ground object at a building's representative point
  (expected to fail: ``buildings``, penetration);
* ``bench-floating``: a ground object 1.5 m above the terrain (expected to fail: ``base``);
* ``stage-three-point``: a ground object registered by three point pairs on open ground
  (expected not to fail).

Positions come from the scene's exact geometry (CRS metres), converted to WGS 84 degrees.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import shapely
from pyproj import Transformer

from pipeline.sample.scene import Building, Scene
from pipeline.sample.terrain import Terrain

#: Object ids and the check expected to fail (None: expected not to fail; a warning, e.g.
#: hidden from a viewpoint, is allowed).
EXPECTED: dict[str, str | None] = {
    "kiosk-open-ground": None,
    "balloon-between-buildings": None,
    "antenna-on-roof": None,
    "signboard-inside-building": "buildings",
    "bench-floating": "base",
    "stage-three-point": None,
}


def _open_ground(scene: Scene, clearance_m: float, n: int) -> list[tuple[float, float]]:
    """``n`` points (CRS m) at least ``clearance_m`` from buildings, trees and the edge.

    Candidates on a 5 m lattice, ordered by distance from the survey centre so the choice is
    deterministic and near the middle.
    """
    footprints = shapely.union_all([b.footprint.polygon for b in scene.buildings])
    coverage = scene.coverage.polygon.buffer(-(clearance_m + 10.0))
    trees = shapely.points(np.c_[scene.trees.x, scene.trees.y]) if len(scene.trees) else None
    step = 5.0
    xs = np.arange(scene.xmin + step, scene.xmin + scene.extent_m, step)
    gx, gy = np.meshgrid(xs, xs - scene.xmin + scene.ymin)
    cx, cy = scene.xmin + scene.extent_m / 2, scene.ymin + scene.extent_m / 2
    order = np.argsort(np.hypot(gx - cx, gy - cy).ravel(), kind="stable")
    pts = shapely.points(gx.ravel()[order], gy.ravel()[order])
    ok = shapely.contains_xy(coverage, gx.ravel()[order], gy.ravel()[order])
    ok &= shapely.distance(pts, footprints) >= clearance_m
    if trees is not None:
        ok &= shapely.distance(pts, shapely.multipoints(trees)) >= clearance_m
    chosen: list[tuple[float, float]] = []
    for p in pts[ok]:
        if all(np.hypot(p.x - x, p.y - y) >= 3 * clearance_m for x, y in chosen):
            chosen.append((p.x, p.y))
        if len(chosen) == n:
            break
    return chosen


#: WGS 84 ``lat`` and ``lon`` (degrees) of a CRS point ``(x, y)`` (m).
_LatLon = Callable[[float, float], dict[str, float]]


def _wgs84(crs: str) -> _LatLon:
    """CRS metres to WGS 84 degrees, rounded to 9 decimals (about 0.1 mm)."""
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)

    def ll(x: float, y: float) -> dict[str, float]:
        lon, lat = to_ll.transform(x, y)
        return {"lat": round(float(lat), 9), "lon": round(float(lon), 9)}

    return ll


def _position(ll: _LatLon, x: float, y: float, h: float, height_ref: str) -> dict[str, Any]:
    """A registration position: CRS point ``(x, y)`` (m) in degrees, ``h`` (m) above
    ``height_ref`` (``ground`` or ``orthometric``)."""
    return {**ll(x, y), "h": h, "height_ref": height_ref}


def _placed(
    obj_id: str, kind: str, size_m: list[float], position: dict[str, Any]
) -> dict[str, Any]:
    """An object registered by one position; ``size_m`` is its box (m, x y z)."""
    return {"id": obj_id, "kind": kind, "size_m": size_m, "position": position}


def _balloon_between_buildings(ll: _LatLon, xy: tuple[float, float]) -> dict[str, Any]:
    """Airborne, 20 m above the ground at ``xy`` (CRS m), seen from 40 m east at eye height."""
    x, y = xy
    return {
        **_placed(
            "balloon-between-buildings",
            "airborne",
            [3.0, 3.0, 4.0],
            _position(ll, x, y, 20.0, "ground"),
        ),
        "viewpoints": [_position(ll, x + 40.0, y, 1.6, "ground")],
    }


def _signboard_inside_building(ll: _LatLon, buildings: tuple[Building, ...]) -> dict[str, Any]:
    """A ground object at the largest building's representative point (inside its walls)."""
    largest = max(buildings, key=lambda b: b.footprint.polygon.area)
    inside = largest.footprint.polygon.representative_point()
    return _placed(
        "signboard-inside-building",
        "ground",
        [2.0, 0.5, 3.0],
        _position(ll, inside.x, inside.y, 0.0, "ground"),
    )


def _antenna_on_roof(ll: _LatLon, buildings: tuple[Building, ...]) -> dict[str, Any] | None:
    """Roof-mounted on the largest flat roof, its base at the eave height (orthometric, m);
    None when no roof is flat."""
    flat = [b for b in buildings if b.roof.roof_type == "flat"]
    if not flat:
        return None
    roof = max(flat, key=lambda b: b.footprint.polygon.area)
    top = roof.footprint.polygon.representative_point()
    roof_z = float(roof.ground_z + roof.roof.eave_height)
    return _placed(
        "antenna-on-roof",
        "roof",
        [1.0, 1.0, 3.0],
        _position(ll, top.x, top.y, round(roof_z, 3), "orthometric"),
    )


def _stage_three_point(ll: _LatLon, terrain: Terrain, xy: tuple[float, float]) -> dict[str, Any]:
    """A 6 m x 4 m ground object registered by three of its corners on the terrain at ``xy``."""
    sx, sy = xy
    ground = float(terrain.elevation(np.array(sx), np.array(sy)))
    corners = [(-3.0, -2.0), (3.0, -2.0), (-3.0, 2.0)]  # object frame, yaw 0: x east, y north
    return {
        "id": "stage-three-point",
        "kind": "ground",
        "size_m": [6.0, 4.0, 1.0],
        "three_point": {
            "object_points": [[u, v, 0.0] for u, v in corners],
            "world_points": [
                _position(ll, sx + u, sy + v, round(ground, 3), "orthometric") for u, v in corners
            ],
        },
    }


def make_registrations(scene: Scene, crs: str) -> dict[str, Any]:
    """Registrations JSON (docs/ar.md) for ``scene`` whose coordinates are in ``crs``.

    Positions are WGS 84 degrees; ``h`` is metres above the ground or orthometric. A survey
    too small for four open-ground spots, or without buildings, gets no objects.
    """
    ll = _wgs84(crs)
    spots = _open_ground(scene, 8.0, 4)
    if len(spots) < 4 or not scene.buildings:
        return {"objects": []}  # a tiny survey has no room for the demonstration
    kiosk, balloon, bench, stage = spots
    objects: list[dict[str, Any]] = [
        _placed(
            "kiosk-open-ground", "ground", [2.0, 2.0, 2.5], _position(ll, *kiosk, 0.0, "ground")
        ),
        _balloon_between_buildings(ll, balloon),
        _signboard_inside_building(ll, scene.buildings),
        _placed("bench-floating", "ground", [2.0, 0.6, 0.8], _position(ll, *bench, 1.5, "ground")),
    ]
    antenna = _antenna_on_roof(ll, scene.buildings)
    if antenna is not None:
        objects.append(antenna)
    objects.append(_stage_three_point(ll, scene.terrain, stage))
    return {"objects": objects}


def expected_outcomes(registrations: dict[str, Any]) -> dict[str, Any]:
    """``truth/registrations.json``: per object id, the check expected to fail or None."""
    ids = [o["id"] for o in registrations["objects"]]
    return {"expected_failing_check": {i: EXPECTED[i] for i in ids}}
