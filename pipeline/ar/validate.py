"""Validation of AR object registrations (``twin ar validate``).

Per object, a list of checks, each ``{"check", "status": pass|warn|fail|skipped, "value",
"reason"}`` (some add ``"detail"``); the object's status is the worst of them (``skipped``
does not count).

Without a twin: coordinates (range, swapped lat/lon, radians), units of ``size_m`` and of the
three-point object points, three-point registration (residuals, scale, tilt, collinear,
mirror, redundancy), distance to the other objects (swapped lat/lon that stays in range), and
overlap with the other objects (oriented boxes).

With a twin (:class:`~pipeline.ar.twin.Twin`): ``coverage``, ``base`` (against the DTM for
ground objects; the roof under it for roof objects; clearance above ground and roofs for
airborne ones; distance to the nearest facade for facade ones), ``buildings`` (penetration
depth into building volumes) and ``visibility`` (ray casting). They are in
:mod:`pipeline.ar.twin_checks` (thresholds there, documented in docs/ar.md).

Heights for three-point residuals and overlaps are compared within one ``height_ref``: the
geoid undulation is constant to well below a millimetre over an object, so orthometric heights
need no grid for these relative checks. The twin checks work on ellipsoidal heights (the
twin's height model; orthometric registrations need the registrations' ``geoid_grid`` or the
grid the twin was exported with).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from pipeline.ar.frames import LocalENU
from pipeline.ar.models import RegisteredObject, Registrations
from pipeline.ar.three_point import RegistrationError, register_points

if TYPE_CHECKING:
    from pipeline.ar.twin import Twin
    from pipeline.ar.twin_checks import TwinContext

Status = Literal["pass", "warn", "fail", "skipped"]
_RANK = {"skipped": -1, "pass": 0, "warn": 1, "fail": 2}

RESIDUAL_WARN_M, RESIDUAL_FAIL_M = 0.05, 0.20
SCALE_WARN, SCALE_FAIL = 0.01, 0.05
TILT_WARN_DEG, TILT_FAIL_DEG = 2.0, 10.0
SIZE_MAX_M, SIZE_MIN_M = 500.0, 0.05
FAR_FROM_OTHERS_M = 50_000.0
TWIN_CHECKS = ("coverage", "base", "buildings", "visibility")


@dataclass
class Check:
    """One check's outcome."""

    check: str
    status: Status
    value: Any = None
    reason: str = ""
    detail: Any = None

    def to_dict(self) -> dict[str, Any]:
        v = self.value
        if isinstance(v, float | np.floating):
            v = round(float(v), 6)
        out = {"check": self.check, "status": self.status, "value": v, "reason": self.reason}
        if self.detail is not None:
            out["detail"] = self.detail
        return out


def _points(obj: RegisteredObject) -> list[tuple[float, float]]:
    """(lon, lat) of every geodetic point of the object."""
    if obj.position is not None:
        pts = [(obj.position.lon, obj.position.lat)]
    else:
        pts = [(w.lon, w.lat) for w in obj.three_point.world_points]
    pts += [(v.lon, v.lat) for v in obj.viewpoints or []]
    return pts


def check_coordinates(obj: RegisteredObject) -> Check:
    """Latitude/longitude in range, not swapped, not radians."""
    lonlat = np.array(_points(obj), float)
    lon, lat = lonlat[:, 0], lonlat[:, 1]
    if not np.all(np.isfinite(lonlat)):
        return Check("coordinates", "fail", None, "non-finite latitude or longitude")
    if np.any(np.abs(lat) > 90.0):
        worst = float(lat[np.argmax(np.abs(lat))])
        swapped = bool(np.all(np.abs(lon) <= 90.0))
        why = "lat/lon swapped?" if swapped else "out of range"
        return Check("coordinates", "fail", worst, f"latitude {worst:g} outside [-90, 90]: {why}")
    if np.any(lon < -180.0) or np.any(lon > 360.0):
        return Check("coordinates", "fail", float(np.max(np.abs(lon))), "longitude out of range")
    if np.all(np.abs(lonlat) <= np.pi) and np.any(np.abs(lonlat) > 1e-3):
        return Check(
            "coordinates", "warn", None, "all coordinates within +-pi: radians given as degrees?"
        )
    return Check("coordinates", "pass", None, "in range")


def check_units(obj: RegisteredObject) -> Check:
    """``size_m`` plausible in metres; three-point object points in the same unit as size."""
    size = np.array(obj.size_m, float)
    if np.any(size > SIZE_MAX_M):
        return Check(
            "units", "fail", float(size.max()), f"size_m above {SIZE_MAX_M:g} m: cm or mm?"
        )
    if obj.three_point is not None:
        ext = np.ptp(np.array(obj.three_point.object_points, float), axis=0)
        if np.max(ext) > 3.0 * np.max(size) + 0.5:
            return Check(
                "units",
                "fail",
                float(np.max(ext)),
                "object_points span much more than size_m: different units?",
            )
    if np.any(size < SIZE_MIN_M):
        return Check("units", "warn", float(size.min()), f"size_m below {SIZE_MIN_M:g} m")
    return Check("units", "pass", float(size.max()), "plausible size in metres")


def _grade(value: float, warn: float, fail: float) -> Status:
    return "pass" if value <= warn else ("warn" if value <= fail else "fail")


def check_three_point(obj: RegisteredObject) -> tuple[list[Check], tuple | None]:
    """Registration residuals, scale, tilt; returns the checks and (enu, R, t) on success."""
    tp = obj.three_point
    if tp is None:
        return [], None
    refs = {w.height_ref for w in tp.world_points}
    if len(refs) > 1:
        return [Check("three_point", "fail", None, f"mixed height_ref {sorted(refs)}")], None
    w0 = tp.world_points[0]
    enu = LocalENU(w0.lon, w0.lat, 0.0)
    world = enu.from_geodetic(
        [w.lon for w in tp.world_points],
        [w.lat for w in tp.world_points],
        [w.h for w in tp.world_points],
    )
    try:
        reg = register_points(tp.object_points, world, field_name=f"{obj.id}.three_point")
    except RegistrationError as exc:
        return [Check("three_point", "fail", None, exc.detail)], None
    checks = [
        Check(
            "three_point_residual",
            _grade(reg.max_m, RESIDUAL_WARN_M, RESIDUAL_FAIL_M),
            reg.max_m,
            f"max residual {reg.max_m:.3f} m, RMS {reg.rms_m:.3f} m",
        ),
        Check(
            "three_point_scale",
            _grade(abs(reg.scale - 1.0), SCALE_WARN, SCALE_FAIL),
            reg.scale,
            f"scale {reg.scale:.4f} (object points are metres: expected 1)",
        ),
    ]
    if obj.kind in ("ground", "roof"):
        st = _grade(reg.tilt_deg, TILT_WARN_DEG, TILT_FAIL_DEG)
        checks.append(Check("three_point_tilt", st, reg.tilt_deg, f"{obj.kind} object tilted"))
    else:
        checks.append(Check("three_point_tilt", "pass", reg.tilt_deg, f"{obj.kind}: any tilt"))
    if reg.warnings:
        checks.append(Check("three_point_redundancy", "warn", reg.redundancy, reg.warnings[0]))
    return checks, (enu, reg.R, reg.t, w0.height_ref)


def _base(obj: RegisteredObject, tp_fit: tuple | None):
    """(lon, lat, h, height_ref, yaw_deg) of the base centre, or None."""
    if obj.position is not None:
        p = obj.position
        return p.lon, p.lat, p.h, p.height_ref, obj.yaw_deg
    if tp_fit is None:
        return None
    enu, R, t, ref = tp_fit
    lon, lat, h = enu.to_geodetic(t)
    yaw = float(np.degrees(np.arctan2(R[0, 1], R[1, 1])) % 360.0)
    return float(lon), float(lat), float(h), ref, yaw


def _footprint(center: NDArray, size: tuple, yaw_deg: float) -> NDArray[np.float32]:
    w, d = size[0], size[1]
    a = np.radians(yaw_deg)  # heading of +y, clockwise from north
    ey = np.array([np.sin(a), np.cos(a)])
    ex = np.array([np.cos(a), -np.sin(a)])
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    pts = [center[:2] + sx * ex * w / 2 + sy * ey * d / 2 for sx, sy in corners]
    return np.array(pts, np.float32)


def check_overlaps(objects: list[RegisteredObject], bases: list) -> dict[str, list[Check]]:
    """Pairwise box overlap and distance to the other objects, per object id."""
    out: dict[str, list[Check]] = {o.id: [] for o in objects}
    ok = [i for i, b in enumerate(bases) if b is not None]
    if not ok:
        return out
    ref0 = bases[ok[0]]
    enu = LocalENU(ref0[0], ref0[1], 0.0)
    xyz = {i: enu.from_geodetic(bases[i][0], bases[i][1], bases[i][2]) for i in ok}
    if len(ok) >= 3:
        cen = np.array([xyz[i] for i in ok])
        med = np.median(cen[:, :2], axis=0)
        dist = np.linalg.norm(cen[:, :2] - med, axis=1)
        for i, dd in zip(ok, dist, strict=True):
            if dd > FAR_FROM_OTHERS_M:
                out[objects[i].id].append(
                    Check(
                        "near_others",
                        "warn",
                        float(dd),
                        f"{dd / 1000:.0f} km from the other objects: lat/lon swapped?",
                    )
                )
    radius = {i: 0.5 * float(np.hypot(*objects[i].size_m[:2])) for i in ok}
    for a_i, i in enumerate(ok):
        for j in ok[a_i + 1 :]:
            if bases[i][3] != bases[j][3]:
                continue  # different height references: not comparable without the twin
            if np.linalg.norm(xyz[i][:2] - xyz[j][:2]) > radius[i] + radius[j]:
                continue
            area, _ = cv2.intersectConvexConvex(
                _footprint(xyz[i], objects[i].size_m, bases[i][4]),
                _footprint(xyz[j], objects[j].size_m, bases[j][4]),
            )
            zi = (xyz[i][2], xyz[i][2] + objects[i].size_m[2])
            zj = (xyz[j][2], xyz[j][2] + objects[j].size_m[2])
            dz = min(zi[1], zj[1]) - max(zi[0], zj[0])
            vol = float(area) * max(dz, 0.0)
            if vol <= 0.0:
                continue
            small = min(float(np.prod(objects[k].size_m)) for k in (i, j))
            st: Status = "fail" if vol > 0.1 * small else "warn"
            for k, other in ((i, j), (j, i)):
                out[objects[k].id].append(
                    Check("overlap", st, vol, f"overlaps {objects[other].id} by {vol:.2f} m^3")
                )
    return out


def validate_registrations(
    reg: Registrations,
    twin: Twin | None = None,
    *,
    geoid_grid: str | Path | None = None,
    context: TwinContext | None = None,
) -> dict[str, Any]:
    """Run the checks; returns the JSON-ready report ``{"objects": [...], "summary": {...}}``.

    Parameters
    ----------
    reg:
        The registrations.
    twin:
        The exported twin (:meth:`Twin.open`); without it the twin checks are ``skipped``.
    geoid_grid:
        Geoid grid for orthometric registration heights (default: ``reg.geoid_grid``, else
        the grid the twin was exported with).
    context:
        An already built :class:`~pipeline.ar.twin_checks.TwinContext` of the twin (its
        ray-casting scene is the expensive part); used instead of building one from ``twin``.
    """
    per: dict[str, list[Check]] = {}
    bases = []
    fits = []
    for obj in reg.objects:
        checks = [check_coordinates(obj), check_units(obj)]
        fit = None
        if checks[0].status != "fail":
            tp_checks, fit = check_three_point(obj)
            checks += tp_checks
        bases.append(_base(obj, fit) if checks[0].status != "fail" else None)
        fits.append(fit)
        per[obj.id] = checks
    ctx = context
    overlap_bases = bases
    if ctx is None and twin is not None:
        from pipeline.ar.twin_checks import TwinContext

        ctx = TwinContext.build(twin, geoid_grid or reg.geoid_grid)
    if ctx is not None:
        # With the twin every height can be made ellipsoidal, so objects given with
        # different height_ref values are compared too.
        overlap_bases = [ctx.ellipsoidal_base(b) for b in bases]
    for oid, extra in check_overlaps(reg.objects, overlap_bases).items():
        per[oid] += extra
    objs = []
    for obj, base, fit in zip(reg.objects, bases, fits, strict=True):
        checks = per[obj.id]
        if ctx is None:
            why = "needs the twin: give --twin OUT"
            checks += [Check(c, "skipped", None, why) for c in TWIN_CHECKS]
        elif base is None or (obj.three_point is not None and fit is None):
            why = "no usable position (see the checks above)"
            checks += [Check(c, "skipped", None, why) for c in TWIN_CHECKS]
        else:
            checks += ctx.object_checks(obj, base, fit)
        if not any(c.check == "overlap" for c in checks):
            checks.append(Check("overlap", "pass", 0.0, "no overlap with other objects"))
        objs.append(_object_report(obj.id, checks))
    return {"objects": objs, "summary": summarise(objs)}


def _object_report(oid: str, checks: list[Check]) -> dict[str, Any]:
    status = max((c.status for c in checks), key=lambda s: _RANK[s])
    return {"id": oid, "status": status, "checks": [c.to_dict() for c in checks]}


def summarise(objs: list[dict[str, Any]]) -> dict[str, int]:
    """Pass/warn/fail counts of object reports."""
    return {s: sum(o["status"] == s for o in objs) for s in ("pass", "warn", "fail")}


def finite(o: object) -> object:
    """NaN/inf -> None (recursively), so a report is strict JSON."""
    if isinstance(o, float):
        return o if o == o and abs(o) != float("inf") else None
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [finite(v) for v in o]
    return o
