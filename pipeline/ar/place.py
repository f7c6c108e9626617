"""``twin ar place``: for each failing object, the nearest position that passes the twin checks.

Search (ENU metres in the twin's frame, see :mod:`pipeline.ar.twin_checks`):

1. The object's height is first fixed for its kind at every candidate: ground objects rest on
   the DTM, roof objects on the roof under their centre, airborne ones keep their height but
   are lifted to 2 m above the highest ground or roof under them, facade ones keep theirs.
2. Candidates: the current horizontal position, then rings of radius 0.25, 0.5, ... m up to
   ``radius_m`` (default 20 m), points 0.25 m apart along each ring. Each ring is screened in
   one vectorised pass (coverage, penetration depth within the pass threshold), then its
   screened candidates are checked fully (:meth:`TwinContext.box_checks`) from the smallest
   3D displacement up; the first with no ``fail`` wins.
3. The winner is refined on a 0.05 m grid within one ring step around it, repeated around
   each improvement (smallest displacement that still passes), so the move is within
   ~0.05 m of the least needed.

4. Other registered objects are obstacles: a candidate must not share volume with any of
   their boxes. Objects are placed in file order, each against the others' positions as
   proposed so far (a moved object's new box replaces its old one), so a failing ``overlap``
   is fixed by moving the later of the two failing objects.

Objects whose failure is not positional (coordinates, units, three-point fit) are reported
as ``not_movable``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.ar.models import Registrations
from pipeline.ar.twin import Twin
from pipeline.ar.twin_checks import (
    AIRBORNE_WARN_CLEARANCE_M,
    FACADE_ALLOWANCE_M,
    PEN_PASS_M,
    TwinContext,
)
from pipeline.ar.validate import (
    Check,
    _base,
    check_coordinates,
    check_three_point,
    validate_registrations,
)
from pipeline.ar.visibility import ObjectBox
from pipeline.errors import UserInputError

RING_STEP_M = 0.25
FINE_STEP_M = 0.05
RADIUS_M = 20.0
_POSITIONAL = {"coverage", "base", "buildings", "overlap"}


def _rings(radius_m: float, step: float) -> list[NDArray[np.float64]]:
    """Horizontal offsets (k, 2): [0, 0], then one array per ring."""
    out = [np.zeros((1, 2))]
    for r in np.arange(step, radius_m + 1e-9, step):
        n = max(8, int(np.ceil(2 * np.pi * r / step)))
        a = np.linspace(0, 2 * np.pi, n, endpoint=False)
        out.append(np.column_stack([r * np.cos(a), r * np.sin(a)]))
    return out


def _heights(ctx: TwinContext, kind: str, box: ObjectBox, xy: NDArray) -> NDArray[np.float64]:
    """Base up (m) for the box moved to horizontal offsets ``xy`` (k, 2); NaN: no position."""
    k = len(xy)
    centres = np.column_stack(
        [box.base[0] + xy[:, 0], box.base[1] + xy[:, 1], np.full(k, box.base[2])]
    )
    if kind == "facade":
        return centres[:, 2]
    if kind == "ground":
        return ctx.terrain_up(centres)
    assert ctx.scene is not None
    if kind == "roof":
        return ctx.scene.surface_below(centres[:, :2])
    # airborne: highest terrain or roof under the footprint + the clearance, if higher
    fp = box.footprint() - box.base  # (5, 3) relative
    pts = centres[:, None, :] + fp[None, :, :]
    terrain = ctx.terrain_up(pts)
    roof = ctx.scene.surface_below(pts[..., :2])
    below = np.nanmax(np.fmax(terrain, roof), axis=1)
    return np.maximum(centres[:, 2], below + AIRBORNE_WARN_CLEARANCE_M)


def _screen(ctx: TwinContext, kind: str, box: ObjectBox, deltas: NDArray) -> NDArray[np.bool_]:
    """Cheap vectorised screen of moved boxes: base centre covered, no deep penetration."""
    assert ctx.scene is not None
    ok = np.isfinite(deltas).all(axis=1)
    if not ok.any():
        return ok
    d = deltas[ok]
    centres = box.base + d
    ll = ctx.lonlat(centres)
    cov = ctx.twin.covers(ll[:, 0], ll[:, 1])
    lattice = box.lattice() - box.base  # (p, 3)
    pts = centres[:, None, :] + lattice[None, :, :]
    sd = ctx.scene.signed_distance(pts).min(axis=1)
    allowance = FACADE_ALLOWANCE_M if kind == "facade" else 0.0
    good = cov & (-sd <= allowance + PEN_PASS_M)
    ok[np.flatnonzero(ok)] = good
    return ok


def _free(box: ObjectBox, others: list[ObjectBox]) -> bool:
    return all(box.overlap_m3(o) <= 0.0 for o in others)


def _passes(
    ctx: TwinContext, kind: str, box: ObjectBox, others: list[ObjectBox]
) -> tuple[bool, list[Check]]:
    if not _free(box, others):
        return False, []
    checks = ctx.box_checks(kind, box)
    return not any(c.status == "fail" for c in checks), checks


def find_position(
    ctx: TwinContext,
    kind: str,
    box: ObjectBox,
    radius_m: float = RADIUS_M,
    others: list[ObjectBox] | None = None,
) -> tuple[NDArray[np.float64] | None, list[Check]]:
    """Smallest ENU displacement (m, 3) that makes ``box`` pass, or None within the radius.

    ``others``: boxes of the other registered objects, which the moved box must not overlap.
    """
    others = others or []
    step = RING_STEP_M
    best = None
    for ring in _rings(radius_m, step):
        z = _heights(ctx, kind, box, ring)
        deltas = np.column_stack([ring, z - box.base[2]])
        ok = _screen(ctx, kind, box, deltas)
        for i in np.flatnonzero(ok)[np.argsort(np.linalg.norm(deltas[ok], axis=1))]:
            passed, checks = _passes(ctx, kind, box.moved(deltas[i]), others)
            if passed:
                best = (deltas[i], checks)
                break
        if best is not None:
            break
    if best is None:
        return None, []
    # Refine on a fine grid within one ring step around the winner, and again around each
    # improvement (the ring's winner is one of many of equal radius): the smallest
    # displacement that still passes, to within FINE_STEP_M.
    g = np.arange(-step, step + 1e-9, FINE_STEP_M)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    for _ in range(20):
        xy = best[0][:2] + grid
        z = _heights(ctx, kind, box, xy)
        deltas = np.column_stack([xy, z - box.base[2]])
        norms = np.linalg.norm(deltas, axis=1)
        ok = _screen(ctx, kind, box, deltas) & (norms < np.linalg.norm(best[0]) - 1e-6)
        better = None
        for i in np.flatnonzero(ok)[np.argsort(norms[ok])]:
            passed, checks = _passes(ctx, kind, box.moved(deltas[i]), others)
            if passed:
                better = (deltas[i], checks)
                break
        if better is None:
            break
        best = better
    return best


def place_registrations(
    reg: Registrations,
    twin: Twin,
    *,
    geoid_grid: str | None = None,
    radius_m: float = RADIUS_M,
) -> dict[str, Any]:
    """Validate, then propose a passing position for each failing object (JSON-ready dict).

    Per object: ``id``, ``status`` (before), ``result`` (``unchanged`` | ``moved`` |
    ``not_found`` | ``not_movable``), ``reason``, and when moved ``moved_enu_m`` [east,
    north, up], ``moved_m`` (3D), ``horizontal_m``, ``proposed`` (lat, lon, ellipsoidal h,
    yaw_deg; three-point objects also their moved ``world_points``) and the ``checks`` there.
    """
    ctx = TwinContext.build(twin, geoid_grid or reg.geoid_grid)
    report = validate_registrations(reg, twin, context=ctx)
    boxes = _boxes(ctx, reg)  # current boxes; a moved object's box is replaced
    out = []
    for obj, rep in zip(reg.objects, report["objects"], strict=True):
        entry: dict[str, Any] = {"id": obj.id, "status": rep["status"]}
        failing = {c["check"] for c in rep["checks"] if c["status"] == "fail"}
        if not failing:
            out.append({**entry, "result": "unchanged", "reason": "does not fail"})
            continue
        if failing - _POSITIONAL:
            why = f"fails {sorted(failing - _POSITIONAL)}: not fixed by moving"
            out.append({**entry, "result": "not_movable", "reason": why})
            continue
        if ctx.scene is None:
            out.append({**entry, "result": "not_found", "reason": "open3d is not installed"})
            continue
        fit = check_three_point(obj)[1] if check_coordinates(obj).status != "fail" else None
        base = _base(obj, fit)
        try:
            box = ctx.object_box(obj, base, fit)
        except UserInputError as exc:
            out.append({**entry, "result": "not_movable", "reason": f"height: {exc}"})
            continue
        if not np.isfinite(box.base).all():
            out.append({**entry, "result": "not_found", "reason": "no height outside the DTM"})
            continue
        others = [b for oid, b in boxes.items() if oid != obj.id]
        if failing == {"overlap"} and _free(box, others):
            why = "its overlap is resolved by the other objects' proposed positions"
            out.append({**entry, "result": "unchanged", "reason": why})
            continue
        delta, checks = find_position(ctx, obj.kind, box, radius_m, others)
        if delta is None:
            why = f"no passing position within {radius_m:g} m"
            out.append({**entry, "result": "not_found", "reason": why})
            continue
        boxes[obj.id] = box.moved(delta)
        out.append({**entry, **_moved(ctx, obj, box, delta, checks)})
    counts = {
        k: sum(o["result"] == k for o in out)
        for k in ("unchanged", "moved", "not_found", "not_movable")
    }
    return {"objects": out, "summary": counts, "search_radius_m": radius_m}


def _boxes(ctx: TwinContext, reg: Registrations) -> dict[str, ObjectBox]:
    """ENU boxes of the objects that have a usable position (the obstacles for placement)."""
    boxes = {}
    for obj in reg.objects:
        if check_coordinates(obj).status == "fail":
            continue
        fit = check_three_point(obj)[1]
        base = _base(obj, fit)
        if base is None:
            continue
        try:
            box = ctx.object_box(obj, base, fit)
        except UserInputError:
            continue
        if np.isfinite(box.base).all():
            boxes[obj.id] = box
    return boxes


def _moved(ctx: TwinContext, obj, box: ObjectBox, delta: NDArray, checks: list[Check]) -> dict:
    lon, lat, h = ctx.frame.to_geodetic(box.base + delta)
    yaw = float(np.degrees(np.arctan2(box.axes[0, 1], box.axes[1, 1])) % 360.0)
    proposed: dict[str, Any] = {
        "lat": float(lat),
        "lon": float(lon),
        "h": float(h),
        "height_ref": "ellipsoid",
        "yaw_deg": yaw,
    }
    if obj.three_point is not None:
        world = []
        for w in obj.three_point.world_points:
            p = ctx.frame.from_geodetic(
                w.lon, w.lat, ctx.ellipsoidal(w.lon, w.lat, w.h, w.height_ref)
            )
            wl, wa, wh = ctx.frame.to_geodetic(p + delta)
            world.append(
                {"lat": float(wa), "lon": float(wl), "h": float(wh), "height_ref": "ellipsoid"}
            )
        proposed["world_points"] = world
    return {
        "result": "moved",
        "reason": f"moved {np.linalg.norm(delta):.2f} m",
        "moved_enu_m": [round(float(v), 4) for v in delta],
        "moved_m": round(float(np.linalg.norm(delta)), 4),
        "horizontal_m": round(float(np.hypot(delta[0], delta[1])), 4),
        "proposed": proposed,
        "checks": [c.to_dict() for c in checks],
    }
