"""Correct one Observation: geodetic input -> ENU problem -> estimator -> JSON-ready result."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.ar.camera import Intrinsics, check_rotation, rotation_from_ypr
from pipeline.ar.estimators import Method, estimate
from pipeline.ar.frames import GeoidGrid, LocalENU, ellipsoidal_height
from pipeline.ar.masks import read_mask
from pipeline.ar.models import Observation, OrientationMatrix
from pipeline.ar.render import RayScene
from pipeline.ar.results import PoseEstimate, PoseProblem
from pipeline.ar.silhouette import align_silhouette
from pipeline.errors import UserInputError

if TYPE_CHECKING:
    from pipeline.ar.twin import Twin

# Correspondences further than this from the GPS fix cannot be in view of a phone camera:
# the usual cause is swapped lat/lon or a wrong CRS.
MAX_RANGE_M = 5000.0
# Twin triangles further than this (horizontally) from the GPS fix are not rendered.
MAX_MASK_RANGE_M = 2000.0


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
        Orthometric heights without a geoid grid, or a bad rotation. With ``building_mask``
        input the problem has no correspondences (see :func:`correct_observation`).
    """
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
    cs = obs.correspondences or []
    lon = np.array([c.world.lon for c in cs], float)
    lat = np.array([c.world.lat for c in cs], float)
    h = np.array([c.world.h for c in cs], float)
    refs = [c.world.height_ref for c in cs]
    h_ell = h.copy()
    for ref in set(refs) if len(cs) else ():
        sel = np.array([r == ref for r in refs])
        h_ell[sel] = ellipsoidal_height(
            lon[sel], lat[sel], h[sel], ref, g, field="correspondences.world.h"
        )
    world = enu.from_geodetic(lon, lat, h_ell) if len(cs) else np.zeros((0, 3))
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


def mask_path(obs: Observation, base_dir: Path | None) -> Path:
    """The Observation's ``building_mask`` path, relative paths against ``base_dir``."""
    if obs.building_mask is None:
        raise UserInputError("the observation has no building_mask", field="building_mask")
    p = Path(obs.building_mask)
    return p if p.is_absolute() or base_dir is None else base_dir / p


def correct_observation(
    obs: Observation,
    method: Method = "auto",
    *,
    geoid: str | Path | None = None,
    base_dir: Path | None = None,
    twin: Twin | None = None,
) -> dict[str, Any]:
    """Run the correction and return the JSON-ready result (see docs/ar.md).

    Parameters
    ----------
    obs:
        The Observation: ``correspondences`` or ``building_mask``.
    method:
        Estimator (``auto``, ``paper``, ``known-rotation``, ``4dof``, ``pnp``).
    geoid:
        Geoid grid for orthometric heights (overrides the Observation's ``geoid_grid``).
    base_dir:
        Folder that relative paths of the Observation (mask, geoid grid) are relative to:
        the Observation file's folder.
    twin:
        The twin (:meth:`pipeline.ar.twin.Twin.open`); required with ``building_mask``.

    Raises
    ------
    UserInputError
        A ``building_mask`` without a twin; an unreadable mask or one whose size is not the
        camera's; the errors of :func:`build_problem`.
    """
    if obs.building_mask is not None and twin is None:
        raise UserInputError(
            "building_mask needs the twin to match against: give the pipeline output "
            "(`twin ar correct OBSERVATION --twin OUT`)",
            field="building_mask",
        )
    problem, enu, g = build_problem(obs, geoid=geoid, base_dir=base_dir)
    gps = {"lat": enu.lat0, "lon": enu.lon0, "h": enu.h0, "height_ref": "ellipsoid"}
    if obs.building_mask is not None:
        assert twin is not None
        return _correct_from_mask(obs, problem, enu, g, twin, method, base_dir, gps)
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
    return _finish(out, est, enu, g)


def _finish(out: dict[str, Any], est: PoseEstimate, enu: LocalENU, g) -> dict[str, Any]:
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


def _correct_from_mask(
    obs: Observation,
    problem: PoseProblem,
    enu: LocalENU,
    g,
    twin: Twin,
    method: Method,
    base_dir: Path | None,
    gps: dict[str, Any],
) -> dict[str, Any]:
    path = mask_path(obs, base_dir)
    intr = problem.intrinsics
    mask = read_mask(path, intr.width, intr.height)
    mesh = twin.mesh_enu(enu)
    notes: list[str] = []
    if twin.heights_in_ecef == "orthometric-unconverted":
        notes.append(
            "the twin's meshes are orthometric heights placed as ellipsoidal (off by the geoid "
            "undulation): the corrected height is off by as much"
        )
    tris = mesh.triangles
    if len(tris):
        # Only buildings a phone camera can see: keeps the ray-casting scene small.
        near = np.linalg.norm(mesh.vertices[:, :2], axis=1) < MAX_MASK_RANGE_M
        tris = tris[np.all(near[tris], axis=1)]
    match = align_silhouette(problem, RayScene(mesh.vertices, tris), mask, method=method)
    est = match.estimate
    est.notes = notes + est.notes
    out: dict[str, Any] = {
        "n_correspondences": len(match.pixels),
        "gps": gps,
        "building_mask": str(path),
        "silhouette": match.to_dict(),
    }
    _finish(out, est, enu, g)
    if len(match.pixels):
        lon, lat, h = enu.to_geodetic(match.world).T.reshape(3, -1)
        out["correspondences"] = [
            {
                "pixel": [round(float(u), 2), round(float(v), 2)],
                "world": {
                    "lat": round(float(la), 9),
                    "lon": round(float(lo), 9),
                    "h": round(float(hh), 3),
                    "height_ref": "ellipsoid",
                },
                "kind": str(k),
            }
            for (u, v), la, lo, hh, k in zip(match.pixels, lat, lon, h, match.kind, strict=True)
        ]
    return out
