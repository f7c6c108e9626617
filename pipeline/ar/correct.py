"""Correct one Observation: geodetic input -> ENU problem -> estimator -> JSON-ready result."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.ar.camera import Intrinsics, check_rotation, rotation_from_ypr
from pipeline.ar.estimators import Method, estimate
from pipeline.ar.frames import GeoidGrid, LocalENU, ellipsoidal_height
from pipeline.ar.models import Observation, OrientationMatrix
from pipeline.ar.results import PoseProblem
from pipeline.errors import UserInputError

# Correspondences further than this from the GPS fix cannot be in view of a phone camera:
# the usual cause is swapped lat/lon or a wrong CRS.
MAX_RANGE_M = 5000.0


def _geoid(obs: Observation, geoid: str | Path | None, base: Path | None) -> GeoidGrid | None:
    path = geoid if geoid is not None else obs.geoid_grid
    if path is None:
        return None
    p = Path(path)
    if not p.is_absolute() and base is not None:
        p = base / p
    return GeoidGrid(p)


def build_problem(
    obs: Observation, *, geoid: str | Path | None = None, base_dir: Path | None = None
) -> tuple[PoseProblem, LocalENU, GeoidGrid | None]:
    """ENU problem (origin at the GPS fix, ellipsoidal heights) from an Observation.

    Raises
    ------
    UserInputError
        Orthometric heights without a geoid grid, a bad rotation, or ``building_mask`` input
        (not implemented yet).
    """
    if obs.correspondences is None:
        raise UserInputError(
            "building_mask input is not implemented yet (issue 8 item 5): give 'correspondences'",
            field="building_mask",
        )
    g = _geoid(obs, geoid, base_dir)
    gps = obs.gps
    h0 = float(ellipsoidal_height(gps.lon, gps.lat, gps.h, gps.height_ref, g, field="gps.h"))
    enu = LocalENU(gps.lon, gps.lat, h0)
    cam = obs.camera
    intr = Intrinsics(
        cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, tuple(cam.distortion or ())
    )
    o = obs.orientation
    if isinstance(o, OrientationMatrix):
        R = check_rotation(o.R_enu_to_camera, field="orientation.R_enu_to_camera")
    else:
        R = rotation_from_ypr(o.yaw_deg, o.pitch_deg, o.roll_deg)
    cs = obs.correspondences
    lon = np.array([c.world.lon for c in cs], float)
    lat = np.array([c.world.lat for c in cs], float)
    h = np.array([c.world.h for c in cs], float)
    refs = [c.world.height_ref for c in cs]
    h_ell = h.copy()
    for ref in set(refs):
        sel = np.array([r == ref for r in refs])
        h_ell[sel] = ellipsoidal_height(
            lon[sel], lat[sel], h[sel], ref, g, field="correspondences.world.h"
        )
    world = enu.from_geodetic(lon, lat, h_ell) if cs else np.zeros((0, 3))
    pixels = np.array([c.pixel for c in cs], float).reshape(-1, 2)
    cam_up = None
    cam_up_sigma = 0.2
    if obs.camera_height is not None:
        ch = obs.camera_height
        hc = ellipsoidal_height(gps.lon, gps.lat, ch.h, ch.height_ref, g, field="camera_height")
        cam_up = float(hc) - h0
        cam_up_sigma = ch.sigma_m
    problem = PoseProblem(
        intr,
        pixels,
        world,
        R,
        C_gps=np.zeros(3),
        pixel_sigma_px=obs.pixel_sigma_px,
        horizontal_sigma_m=gps.horizontal_sigma_m,
        vertical_sigma_m=gps.vertical_sigma_m,
        heading_sigma_deg=o.heading_sigma_deg,
        tilt_sigma_deg=o.tilt_sigma_deg,
        camera_up_m=cam_up,
        camera_up_sigma_m=cam_up_sigma,
    )
    return problem, enu, g


def correct_observation(
    obs: Observation,
    method: Method = "auto",
    *,
    geoid: str | Path | None = None,
    base_dir: Path | None = None,
) -> dict[str, Any]:
    """Run the correction and return the JSON-ready result (see docs/ar.md)."""
    problem, enu, g = build_problem(obs, geoid=geoid, base_dir=base_dir)
    gps = {"lat": enu.lat0, "lon": enu.lon0, "h": enu.h0, "height_ref": "ellipsoid"}
    out: dict[str, Any] = {"n_correspondences": problem.n, "gps": gps}
    far = np.linalg.norm(problem.world[:, :2], axis=1) > MAX_RANGE_M
    if np.any(far):
        d = float(np.max(np.linalg.norm(problem.world[:, :2], axis=1)))
        out.update(
            status="refused",
            method=method,
            refusal="inconsistent with GPS prior",
            detail=f"correspondences {np.flatnonzero(far).tolist()} are up to {d / 1000:.1f} km "
            "from the GPS fix: lat/lon swapped, or a wrong datum?",
        )
        return out
    est = estimate(problem, method)
    res = est.to_dict()
    out.update(res)
    if est.position_enu is not None and est.ok:
        lon, lat, h = enu.to_geodetic(est.position_enu)
        corrected: dict[str, Any] = {
            "lat": round(float(lat), 9),
            "lon": round(float(lon), 9),
            "h": round(float(h), 4),
            "height_ref": "ellipsoid",
        }
        if g is not None:
            corrected["h_orthometric"] = round(float(g.to_orthometric(lon, lat, h)), 4)
        out["corrected"] = corrected
        out["horizontal_correction_m"] = round(float(np.linalg.norm(est.correction_enu[:2])), 4)
        out["uncertainty"] = {
            "sigma_enu_m": res.pop("sigma_enu_m"),
            "horizontal_sigma_m": None
            if est.horizontal_sigma_m is None
            else round(est.horizontal_sigma_m, 4),
            "covariance_enu_m2": res.pop("covariance_enu_m2"),
        }
        out.pop("sigma_enu_m", None)
        out.pop("covariance_enu_m2", None)
    else:
        # A refusal carries no corrected position: never a confident wrong answer.
        for k in ("position_enu_m", "correction_enu_m", "covariance_enu_m2", "sigma_enu_m"):
            out[k] = None
    return out
