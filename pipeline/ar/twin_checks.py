"""Registration checks against the twin: coverage, base, building penetration, visibility.

Everything is computed in one local ENU frame at the twin's centre (``LocalENU`` at the first
tile origin; metres, x east, y north, z up; ellipsoidal heights), where the twin's meshes are
placed exactly (:meth:`Twin.mesh_enu`) and the DTM goes through the export's height model
(:meth:`Twin.ground_h`). An object is its bounding box: base centre, axes from ``yaw_deg`` (or
the three-point rotation), ``size_m``.

Thresholds (metres unless stated):

* ``base`` (ground objects): gap = base - DTM at the base centre; pass ``|gap| <= 0.15 +
  r/2``, warn ``<= 0.50 + r/2``, else fail ("floating" / "underground"), with r the terrain
  relief under the footprint (centre and corners), so a box on a slope is not failed for the
  slope. Roof objects: the same against the highest building surface under the base centre
  (fail when there is none; warn when a footprint corner overhangs the roof). Airborne:
  clearance = base - highest terrain or roof under the footprint; fail < 0, warn < 2.0.
  Facade objects: distance from the box to the nearest building surface; pass <= 1.0, else
  warn ("not at a facade").
* ``buildings``: penetration depth (see :func:`~pipeline.ar.visibility.penetration_depth`);
  pass <= 0.05, warn <= 0.25, else fail; facade-mounted objects get 0.30 of allowance first
  (fixings go into the wall; the LoD1 wall is not the real facade plane).
* ``visibility``: percent of the box's surface sample points (98 points) whose sight line
  from a viewpoint is not blocked by a building. Given viewpoints: the worst viewpoint;
  without: the mean over up to 8 viewpoints sampled on a ring (radius ``max(10, 2 x the
  object's larger side)``) at 1.6 m above the DTM, outside buildings. Warn below 50 %.
  Without open3d: ``skipped``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.frames import GEOID_HOWTO, GeoidGrid, LocalENU, ecef_to_enu_rotation
from pipeline.ar.models import RegisteredObject, Viewpoint
from pipeline.ar.twin import Twin
from pipeline.ar.validate import Check, Status
from pipeline.ar.visibility import ObjectBox, TwinScene, open3d_available, penetration_depth
from pipeline.errors import UserInputError

GAP_PASS_M, GAP_WARN_M = 0.15, 0.50
AIRBORNE_WARN_CLEARANCE_M = 2.0
PEN_PASS_M, PEN_WARN_M = 0.05, 0.25
FACADE_ALLOWANCE_M = 0.30
FACADE_NEAR_M = 1.0
VISIBLE_WARN_PERCENT = 50.0
EYE_HEIGHT_M = 1.6
RING_VIEWPOINTS = 8


def _grade(value: float, ok: float, warn: float) -> Status:
    return "pass" if value <= ok else ("warn" if value <= warn else "fail")


@dataclass
class TwinContext:
    """A twin prepared for checks: frame, ray-casting scene (None without open3d), geoid."""

    twin: Twin
    frame: LocalENU
    scene: TwinScene | None
    geoid: GeoidGrid | None
    geoid_why: str = ""

    @classmethod
    def build(cls, twin: Twin, geoid_grid: str | Path | None = None) -> TwinContext:
        """Frame at the twin's centre; the registrations' geoid grid, else the twin's."""
        lon, lat, h = twin.center()
        frame = LocalENU(lon, lat, h)
        scene = TwinScene(twin.mesh_enu(frame)) if open3d_available() else None
        why = ""
        if geoid_grid is not None:
            geoid = GeoidGrid(Path(geoid_grid))
        else:
            try:
                geoid = twin.geoid
            except UserInputError as exc:
                geoid, why = None, str(exc)
            if geoid is None and not why:
                why = GEOID_HOWTO
        return cls(twin, frame, scene, geoid, why)

    # -- conversions --------------------------------------------------------------------

    def ellipsoidal(self, lon: float, lat: float, h: float, ref: str) -> float:
        """A registration height (m, ``ref``) -> ellipsoidal (m); NaN outside the DTM.

        Raises
        ------
        UserInputError
            Orthometric height and no geoid grid.
        """
        if ref == "ellipsoid":
            return float(h)
        if ref == "orthometric":
            if self.geoid is None:
                raise UserInputError(self.geoid_why or GEOID_HOWTO, field="height_ref")
            return float(self.geoid.to_ellipsoidal(lon, lat, h))
        return float(self.twin.ground_h(lon, lat)) + float(h)

    def ellipsoidal_base(self, base: tuple | None) -> tuple | None:
        """A ``(lon, lat, h, height_ref, yaw)`` base with h made ellipsoidal when possible
        (unchanged when it cannot be: no geoid, or outside the DTM)."""
        if base is None or base[3] == "ellipsoid":
            return base
        try:
            h = self.ellipsoidal(base[0], base[1], base[2], base[3])
        except UserInputError:
            return base
        return base if not np.isfinite(h) else (base[0], base[1], h, "ellipsoid", base[4])

    def lonlat(self, enu: ArrayLike) -> NDArray[np.float64]:
        """ENU (..., 3) -> (lon, lat) degrees (..., 2)."""
        return self.frame.to_geodetic(enu)[..., :2]

    def terrain_up(self, enu: ArrayLike) -> NDArray[np.float64]:
        """ENU up (m) of the DTM surface below ENU points (..., 3); NaN outside the DTM."""
        p = np.asarray(enu, float)
        ll = self.lonlat(p)
        h = self.twin.ground_h(ll[..., 0], ll[..., 1])
        return self.frame.from_geodetic(ll[..., 0], ll[..., 1], h)[..., 2]

    def object_box(self, obj: RegisteredObject, base: tuple, fit: tuple | None) -> ObjectBox:
        """The object's bounding box in the frame (raises UserInputError: no geoid)."""
        lon, lat, h, ref, yaw = base
        centre = self.frame.from_geodetic(lon, lat, self.ellipsoidal(lon, lat, h, ref))
        if fit is not None:
            enu_obj, R = fit[0], fit[1]
            to_frame = self.frame.rotation @ enu_obj.rotation.T
            axes = to_frame @ np.asarray(R, float)
        else:
            a = np.radians(yaw)  # heading of +y, clockwise from north
            local = np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]])
            to_frame = self.frame.rotation @ ecef_to_enu_rotation(lon, lat).T
            axes = to_frame @ local
        return ObjectBox(np.asarray(centre, float), axes, tuple(float(s) for s in obj.size_m))

    def viewpoints_enu(self, viewpoints: list[Viewpoint]) -> NDArray[np.float64]:
        """Given viewpoints -> ENU (k, 3); ``height_ref="ground"`` is metres above the DTM."""
        return np.array(
            [
                self.frame.from_geodetic(
                    v.lon, v.lat, self.ellipsoidal(v.lon, v.lat, v.h, v.height_ref)
                )
                for v in viewpoints
            ]
        ).reshape(-1, 3)

    # -- checks ---------------------------------------------------------------------------

    def object_checks(self, obj: RegisteredObject, base: tuple, fit: tuple | None) -> list[Check]:
        """coverage, base, buildings, visibility for one object."""
        try:
            box = self.object_box(obj, base, fit)
            views = self.viewpoints_enu(obj.viewpoints) if obj.viewpoints else None
        except UserInputError as exc:
            why = f"height conversion: {exc}"
            return [Check("coverage", "fail", None, why)] + [
                Check(c, "skipped", None, "no ellipsoidal height") for c in _AFTER_COVERAGE
            ]
        if not np.isfinite(box.base).all():
            return [Check("coverage", "fail", 0.0, "height_ref 'ground' outside the DTM")] + [
                Check(c, "skipped", None, "outside the twin") for c in _AFTER_COVERAGE
            ]
        return self.box_checks(obj.kind, box, views)

    def box_checks(
        self, kind: str, box: ObjectBox, viewpoints: NDArray | None = None
    ) -> list[Check]:
        """The twin checks of a box of ``kind`` (ground, airborne, facade, roof)."""
        cov = self.check_coverage(box)
        if cov.status == "fail":
            return [cov] + [Check(c, "skipped", None, "outside the twin") for c in _AFTER_COVERAGE]
        checks = [cov, self.check_base(kind, box)]
        if self.scene is None:
            why = "open3d is not installed (pip install open3d)"
            return checks + [Check(c, "skipped", None, why) for c in ("buildings", "visibility")]
        return checks + [self.check_buildings(kind, box), self.check_visibility(box, viewpoints)]

    def check_coverage(self, box: ObjectBox) -> Check:
        ll = self.lonlat(box.footprint())
        inside = self.twin.covers(ll[:, 0], ll[:, 1])
        pct = 100.0 * float(inside.mean())
        if not inside[0]:
            return Check("coverage", "fail", pct, "base centre outside the twin's coverage")
        if not inside.all():
            return Check("coverage", "warn", pct, "part of the footprint outside the coverage")
        return Check("coverage", "pass", pct, "inside the twin's coverage")

    def check_base(self, kind: str, box: ObjectBox) -> Check:
        fp = box.footprint()
        terrain = self.terrain_up(fp)
        z = float(box.base[2])
        if kind == "facade":
            if self.scene is None:
                return Check("base", "skipped", None, "facade distance needs open3d")
            # 0 when the box touches or enters a building (the lattice may straddle the wall).
            dist = max(float(self.scene.signed_distance(box.surface()).min()), 0.0)
            st: Status = "pass" if dist <= FACADE_NEAR_M else "warn"
            return Check("base", st, dist, f"nearest building surface {dist:.2f} m away")
        if kind == "roof":
            if self.scene is None:
                return Check("base", "skipped", None, "roof surface needs open3d")
            roof = self.scene.surface_below(fp[:, :2])
            if not np.isfinite(roof[0]):
                return Check("base", "fail", None, "no building roof under the base centre")
            gap = z - float(roof[0])
            st = _grade(abs(gap), GAP_PASS_M, GAP_WARN_M)
            why = _gap_words(gap, "the roof")
            if st == "pass" and not np.isfinite(roof[1:]).all():
                st, why = "warn", why + "; a footprint corner overhangs the roof edge"
            return Check("base", st, gap, why)
        if kind == "airborne":
            roof = self.scene.surface_below(fp[:, :2]) if self.scene is not None else terrain
            below = float(np.nanmax(np.fmax(terrain, roof)))
            clearance = z - below
            if clearance < 0:
                st, why = "fail", f"{-clearance:.2f} m below the ground or roof under it"
            elif clearance < AIRBORNE_WARN_CLEARANCE_M:
                st, why = "warn", f"only {clearance:.2f} m above the ground or roof under it"
            else:
                st, why = "pass", f"{clearance:.2f} m above the ground and roofs under it"
            return Check("base", st, clearance, why)
        if not np.isfinite(terrain[0]):
            return Check("base", "skipped", None, "no DTM value under the base centre")
        gap = z - float(terrain[0])
        relief = float(np.nanmax(terrain) - np.nanmin(terrain))
        st = _grade(abs(gap), GAP_PASS_M + relief / 2, GAP_WARN_M + relief / 2)
        return Check("base", st, gap, _gap_words(gap, "the DTM") + f" (relief {relief:.2f} m)")

    def check_buildings(self, kind: str, box: ObjectBox) -> Check:
        assert self.scene is not None
        depth, row = penetration_depth(self.scene, box)
        allowance = FACADE_ALLOWANCE_M if kind == "facade" else 0.0
        st = _grade(max(depth - allowance, 0.0), PEN_PASS_M, PEN_WARN_M)
        if depth <= 0:
            return Check("buildings", "pass", 0.0, "clear of building volumes")
        name = self.twin.buildings.ids[row] if row >= 0 else "?"
        why = f"penetrates building {name} by {depth:.2f} m"
        if allowance:
            why += f" (facade allowance {allowance:.2f} m)"
        return Check("buildings", st, depth, why)

    def check_visibility(self, box: ObjectBox, viewpoints: NDArray | None) -> Check:
        assert self.scene is not None
        given = viewpoints is not None
        vps = viewpoints if given else self.sampled_viewpoints(box)
        if len(vps) == 0:
            return Check("visibility", "skipped", None, "no viewpoint outside buildings")
        pct = 100.0 * self.scene.visible_fraction(vps, box.surface())
        value = float(pct.min() if given else pct.mean())
        how = "from the worst given viewpoint" if given else f"mean of {len(vps)} sampled"
        st: Status = "warn" if value < VISIBLE_WARN_PERCENT else "pass"
        word = "mostly hidden" if st == "warn" else "visible"
        detail = [
            {
                "viewpoint_enu_m": [round(float(c), 3) for c in v],
                "visible_percent": round(float(p), 1),
            }
            for v, p in zip(vps, pct, strict=True)
        ]
        return Check("visibility", st, value, f"{word}: {value:.0f} % {how}", detail)

    def sampled_viewpoints(self, box: ObjectBox) -> NDArray[np.float64]:
        """Up to 8 eye points on a ring around the object, 1.6 m above the DTM, outside
        buildings (ENU, (k, 3)). The ring radius starts at ``max(10, 2 x the larger side)``
        and doubles (up to 3 times) while no point of the ring is usable."""
        assert self.scene is not None
        r = max(10.0, 2.0 * max(box.size[0], box.size[1]))
        a = np.linspace(0.0, 2 * np.pi, RING_VIEWPOINTS, endpoint=False)
        for _ in range(4):
            pts = box.base + np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)])
            pts[:, 2] = self.terrain_up(pts) + EYE_HEIGHT_M
            ok = np.isfinite(pts[:, 2])
            ok[ok] = self.scene.signed_distance(pts[ok]) > 0.2
            if ok.any():
                return pts[ok]
            r *= 2.0
        return pts[ok]


_AFTER_COVERAGE = ("base", "buildings", "visibility")


def _gap_words(gap: float, what: str) -> str:
    if abs(gap) < 0.005:
        return f"on {what}"
    if gap > 0:
        return f"floating {gap:.2f} m above {what}"
    under = " (underground)" if what == "the DTM" else ""
    return f"{-gap:.2f} m below {what}{under}"


def check_dict(checks: list[Check]) -> dict[str, Any]:
    """Check name -> dict, for callers that look checks up by name."""
    return {c.check: c.to_dict() for c in checks}
