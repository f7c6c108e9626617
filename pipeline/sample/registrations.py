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

from typing import Any

import numpy as np
import shapely
from pyproj import Transformer

from pipeline.sample.scene import Scene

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


def make_registrations(scene: Scene, crs: str) -> dict[str, Any]:
    """Registrations JSON (docs/ar.md) for ``scene`` whose coordinates are in ``crs``."""
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)

    def ll(x: float, y: float) -> dict[str, float]:
        lon, lat = to_ll.transform(x, y)
        return {"lat": round(float(lat), 9), "lon": round(float(lon), 9)}

    spots = _open_ground(scene, 8.0, 4)
    if len(spots) < 4 or not scene.buildings:
        return {"objects": []}  # a tiny survey has no room for the demonstration
    kiosk, balloon, bench, stage = spots
    largest = max(scene.buildings, key=lambda b: b.footprint.polygon.area)
    inside = largest.footprint.polygon.representative_point()
    flat = [b for b in scene.buildings if b.roof.roof_type == "flat"]
    objects: list[dict[str, Any]] = [
        {
            "id": "kiosk-open-ground",
            "kind": "ground",
            "size_m": [2.0, 2.0, 2.5],
            "position": {**ll(*kiosk), "h": 0.0, "height_ref": "ground"},
        },
        {
            "id": "balloon-between-buildings",
            "kind": "airborne",
            "size_m": [3.0, 3.0, 4.0],
            "position": {**ll(*balloon), "h": 20.0, "height_ref": "ground"},
            "viewpoints": [{**ll(balloon[0] + 40.0, balloon[1]), "h": 1.6, "height_ref": "ground"}],
        },
        {
            "id": "signboard-inside-building",
            "kind": "ground",
            "size_m": [2.0, 0.5, 3.0],
            "position": {**ll(inside.x, inside.y), "h": 0.0, "height_ref": "ground"},
        },
        {
            "id": "bench-floating",
            "kind": "ground",
            "size_m": [2.0, 0.6, 0.8],
            "position": {**ll(*bench), "h": 1.5, "height_ref": "ground"},
        },
    ]
    if flat:
        roof = max(flat, key=lambda b: b.footprint.polygon.area)
        top = roof.footprint.polygon.representative_point()
        roof_z = float(roof.ground_z + roof.roof.eave_height)
        objects.append(
            {
                "id": "antenna-on-roof",
                "kind": "roof",
                "size_m": [1.0, 1.0, 3.0],
                "position": {
                    **ll(top.x, top.y),
                    "h": round(roof_z, 3),
                    "height_ref": "orthometric",
                },
            }
        )
    sx, sy = stage
    ground = float(scene.terrain.elevation(np.array(sx), np.array(sy)))
    corners = [(-3.0, -2.0), (3.0, -2.0), (-3.0, 2.0)]  # object frame, yaw 0: x east, y north
    objects.append(
        {
            "id": "stage-three-point",
            "kind": "ground",
            "size_m": [6.0, 4.0, 1.0],
            "three_point": {
                "object_points": [[u, v, 0.0] for u, v in corners],
                "world_points": [
                    {**ll(sx + u, sy + v), "h": round(ground, 3), "height_ref": "orthometric"}
                    for u, v in corners
                ],
            },
        }
    )
    return {"objects": objects}


def expected_outcomes(registrations: dict[str, Any]) -> dict[str, Any]:
    """``truth/registrations.json``: per object id, the check expected to fail or None."""
    ids = [o["id"] for o in registrations["objects"]]
    return {"expected_failing_check": {i: EXPECTED[i] for i in ids}}
