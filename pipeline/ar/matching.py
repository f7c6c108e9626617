"""2D-3D correspondences from detected corner pixels and twin building corners (issue item 5).

Given twin building corners (ENU metres), optional occluding triangles (the twin's building
faces), the GPS/compass pose and corner pixels detected in the camera frame:

1. project the corners with the sensor pose, keeping those in front of the camera, inside the
   image and not hidden by an occluder (segment-triangle test, Moller-Trumbore, vectorised);
2. vote for the dominant image shift between projected and detected corners (a GPS or
   compass error moves nearby corners by nearly the same offset), apply it;
3. match projected to detected corners by mutual nearest neighbour within a gate;
4. correct the pose with :func:`pipeline.ar.estimators.estimate` on the matches, re-project
   with the corrected pose and re-match with a tighter gate, until the matches stop changing.

The building-mask path (silhouette alignment) is not implemented.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from pipeline.ar.camera import PinholeCamera
from pipeline.ar.estimators import Method, estimate
from pipeline.ar.results import PoseEstimate, PoseProblem


def visible(
    camera: PinholeCamera, points: ArrayLike, triangles: ArrayLike | None = None
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Which world points (N, 3) the camera sees, and their pixels (N, 2).

    Parameters
    ----------
    camera:
        Posed camera (ENU metres).
    points:
        World points, ENU metres.
    triangles:
        Optional occluders (M, 3, 3), ENU metres: a point is hidden when the segment from the
        camera centre to it crosses a triangle before reaching it (by more than 1 cm).
    """
    P = np.asarray(points, float).reshape(-1, 3)
    uv, z = camera.project(P)
    intr = camera.intrinsics
    ok = (
        (z > 0)
        & np.all(np.isfinite(uv), axis=1)
        & (uv[:, 0] >= -0.5)
        & (uv[:, 0] <= intr.width - 0.5)
        & (uv[:, 1] >= -0.5)
        & (uv[:, 1] <= intr.height - 0.5)
    )
    if triangles is not None and len(triangles) and np.any(ok):
        ok[ok] = ~_occluded(camera.C, P[ok], np.asarray(triangles, float).reshape(-1, 3, 3))
    return ok, uv


def _occluded(C: NDArray, P: NDArray, tri: NDArray) -> NDArray[np.bool_]:
    d = P - C  # (N, 3) segment directions, parameter t in (0, 1)
    length = np.linalg.norm(d, axis=1)
    e1 = tri[:, 1] - tri[:, 0]  # (M, 3)
    e2 = tri[:, 2] - tri[:, 0]
    h = np.cross(d[:, None, :], e2[None, :, :])  # (N, M, 3)
    a = np.einsum("mk,nmk->nm", e1, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = 1.0 / a
        s = C[None, :] - tri[:, 0]  # (M, 3)
        u = f * np.einsum("mk,nmk->nm", s, h)
        q = np.cross(s, e1)  # (M, 3)
        v = f * np.einsum("nk,mk->nm", d, q)
        t = f * np.einsum("mk,mk->m", e2, q)[None, :]
    eps = 0.01 / np.maximum(length, 1e-9)[:, None]  # 1 cm short of the point itself
    hit = (np.abs(a) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1 - eps)
    return np.any(hit, axis=1)


def box_triangles(center: ArrayLike, size: ArrayLike, yaw_deg: float = 0.0) -> NDArray:
    """The 12 triangles (12, 3, 3) of a box on the ground: base centre, [w, d, h] m, heading."""
    cx, cy, cz = np.asarray(center, float)
    w, d, h = np.asarray(size, float)
    a = np.radians(yaw_deg)
    ex, ey = np.array([np.cos(a), -np.sin(a), 0.0]), np.array([np.sin(a), np.cos(a), 0.0])
    V = np.array(
        [
            [cx, cy, cz] + sx * ex * w / 2 + sy * ey * d / 2 + [0, 0, sz * h]
            for sz in (0, 1)
            for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
    )
    quads = [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    tris = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
    return V[np.array(tris)]


def box_corners(center: ArrayLike, size: ArrayLike, yaw_deg: float = 0.0) -> NDArray:
    """The 8 corners (8, 3) of the box of :func:`box_triangles`."""
    tri = box_triangles(center, size, yaw_deg)
    return np.unique(tri.reshape(-1, 3).round(9), axis=0)


@dataclass
class CornerMatch:
    """Matched correspondences and the pose estimated from them."""

    pixel_index: NDArray[np.int64]  # into the detected pixels
    corner_index: NDArray[np.int64]  # into the twin corners
    estimate: PoseEstimate
    iterations: int
    notes: list[str] = field(default_factory=list)


def _dominant_shift(proj: NDArray, det: NDArray, radius: float) -> NDArray:
    shifts = (det[None, :, :] - proj[:, None, :]).reshape(-1, 2)
    tree = cKDTree(shifts)
    counts = np.array([len(c) for c in tree.query_ball_point(shifts, radius)])
    best = shifts[np.argmax(counts)]
    near = np.linalg.norm(shifts - best, axis=1) < radius
    return shifts[near].mean(axis=0)


def _mutual_nn(proj: NDArray, det: NDArray, gate: float) -> tuple[NDArray, NDArray]:
    d_to_p, p_of_d = cKDTree(proj).query(det)
    _, d_of_p = cKDTree(det).query(proj)
    j = np.arange(len(det))
    keep = (d_of_p[p_of_d] == j) & (d_to_p < gate)
    return j[keep], p_of_d[keep]


def match_corners(
    problem_template: PoseProblem,
    corners: ArrayLike,
    detected_px: ArrayLike,
    *,
    triangles: ArrayLike | None = None,
    method: Method = "auto",
    gate_px: float | None = None,
    max_iter: int = 5,
) -> CornerMatch:
    """Match detected corner pixels to twin corners and correct the pose.

    Parameters
    ----------
    problem_template:
        Intrinsics, sensor pose and sigmas; its pixels/world are ignored.
    corners:
        Twin building corners (K, 3), ENU metres.
    detected_px:
        Corner pixels found in the image (D, 2), distorted as observed.
    triangles:
        Optional occluding triangles (M, 3, 3), ENU metres.
    gate_px:
        First matching gate after the shift; default 1/4 of the median spacing of the projected
        corners (so that neighbours are not confused).
    """
    tpl = problem_template
    W = np.asarray(corners, float).reshape(-1, 3)
    det = np.asarray(detected_px, float).reshape(-1, 2)
    det_ideal = tpl.intrinsics.undistort_pixels(det)
    R, C = tpl.R_sensor, tpl.C_gps
    notes: list[str] = []
    prev: tuple | None = None
    est = PoseEstimate(method=method, refusal="underdetermined", detail="no corner matched")
    best = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    it = 0
    for it in range(1, max_iter + 1):
        cam = PinholeCamera(tpl.intrinsics, R, C)
        vis, uv = visible(cam, W, triangles)
        idx = np.flatnonzero(vis)
        if len(idx) < 2 or len(det) < 2:
            notes.append(f"{len(idx)} twin corners visible, {len(det)} detected: too few")
            break
        proj = tpl.intrinsics.undistort_pixels(uv[idx])
        spacing = float(np.median(cKDTree(proj).query(proj, k=2)[0][:, 1]))
        gate = gate_px if gate_px is not None else 0.25 * spacing
        if it == 1:
            shift = _dominant_shift(proj, det_ideal, gate)
            proj = proj + shift
            notes.append(f"initial image shift {np.round(shift, 1).tolist()} px")
        jd, jp = _mutual_nn(proj, det_ideal, gate)
        pi, ci = jd, idx[jp]
        key = (tuple(pi), tuple(ci))
        if key == prev:
            break
        prev = key
        prob = tpl.with_correspondences(det[pi], W[ci])
        est = estimate(prob, method)
        if not est.ok:
            best = (pi, ci)
            break
        R, C = est.R, est.position_enu
        best = (pi[est.inliers], ci[est.inliers])
    pi, ci = best
    return CornerMatch(pi.astype(np.int64), ci.astype(np.int64), est, it, notes)
