"""Ray-cast rendering of a twin mesh from a posed camera (open3d ``RaycastingScene``).

One ray per ``step``-th pixel gives the predicted building mask, the hit 3D points (ENU m) and
the hit triangle ids, with occlusion (the first hit along each ray). Pixel rays go through
:meth:`pipeline.ar.camera.Intrinsics.normalize`, so a distorted camera is rendered as it sees.
Silhouette edges are then located to a fraction of a pixel by marching extra rays across them
(:func:`refine_edges`): the ``step`` quantisation does not bias the pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.camera import Intrinsics
from pipeline.errors import StageError


def _o3d():
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise StageError(
            "open3d is needed to render the twin (pip install 'open3d>=0.18')"
        ) from exc
    return o3d, o3c


class RayScene:
    """A triangle mesh (ENU metres) ready for ray casting.

    Parameters
    ----------
    vertices:
        (N, 3) vertex positions, ENU metres (float64 in, float32 in the BVH: keep the ENU
        origin within a few km of the camera so that float32 stays at mm precision).
    triangles:
        (M, 3) vertex indices.
    """

    def __init__(self, vertices: ArrayLike, triangles: ArrayLike) -> None:
        o3d, o3c = _o3d()
        self.vertices = np.asarray(vertices, float).reshape(-1, 3)
        self.triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
        self._o3c = o3c
        self._scene = o3d.t.geometry.RaycastingScene()
        if len(self.triangles):
            self._scene.add_triangles(
                o3c.Tensor(self.vertices.astype(np.float32)),
                o3c.Tensor(self.triangles.astype(np.uint32)),
            )

    def cast(
        self, origin: ArrayLike, directions: NDArray
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Distance along each unit ray (inf: no hit) and hit triangle id (-1: no hit)."""
        d = np.asarray(directions, np.float32).reshape(-1, 3)
        if not len(self.triangles) or not len(d):
            return np.full(len(d), np.inf), np.full(len(d), -1, np.int64)
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = np.asarray(origin, np.float32).reshape(3)
        rays[:, 3:] = d
        ans = self._scene.cast_rays(self._o3c.Tensor(rays))
        t = ans["t_hit"].numpy().astype(float)
        ids = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        ids[~hit] = -1
        t[~hit] = np.inf
        return t, ids


@dataclass
class Rendering:
    """The twin seen from a pose, sampled every ``step`` pixels.

    Attributes
    ----------
    mask:
        (h, w) bool, building hit; sample (i, j) is pixel ``(u, v) = (j * step, i * step)``.
    points:
        (h, w, 3) hit points, ENU metres (NaN where no hit).
    triangle:
        (h, w) hit triangle ids (-1 where no hit).
    """

    step: int
    mask: NDArray[np.bool_]
    points: NDArray[np.float64]
    triangle: NDArray[np.int64]

    def full_mask(self, width: int, height: int) -> NDArray[np.bool_]:
        """The mask at full resolution (nearest sample), (height, width)."""
        i = np.minimum((np.arange(height) + self.step // 2) // self.step, self.mask.shape[0] - 1)
        j = np.minimum((np.arange(width) + self.step // 2) // self.step, self.mask.shape[1] - 1)
        return self.mask[np.ix_(i, j)]


def pixel_rays(intrinsics: Intrinsics, R: NDArray, uv: ArrayLike) -> NDArray[np.float64]:
    """Unit ENU directions (N, 3) of (observed, distorted) pixels (N, 2) for rotation ``R``."""
    xy = intrinsics.normalize(uv)
    d = np.column_stack((xy, np.ones(len(xy)))) @ np.asarray(R, float)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render(
    scene: RayScene,
    intrinsics: Intrinsics,
    R: ArrayLike,
    C: ArrayLike,
    step: int = 4,
    offset_px: float = 0.0,
) -> Rendering:
    """Cast one ray per ``step``-th pixel from camera centre ``C`` (ENU m), rotation ``R``.

    Sample (i, j) is pixel ``(offset_px + j * step, offset_px + i * step)``; an offset of
    ``(step - 1) / 2`` puts each sample at the centre of its ``step`` x ``step`` block.

    Returns
    -------
    Rendering
        Mask, hit points (ENU m) and triangle ids on the ``step`` grid.
    """
    us = np.arange(offset_px, intrinsics.width, step, dtype=float)
    vs = np.arange(offset_px, intrinsics.height, step, dtype=float)
    uu, vv = np.meshgrid(us, vs)
    uv = np.column_stack((uu.ravel(), vv.ravel()))
    d = pixel_rays(intrinsics, np.asarray(R, float), uv)
    t, ids = scene.cast(C, d)
    hit = np.isfinite(t)
    P = np.full((len(t), 3), np.nan)
    P[hit] = np.asarray(C, float) + d[hit] * t[hit, None]
    shape = (len(vs), len(us))
    return Rendering(step, hit.reshape(shape), P.reshape(shape + (3,)), ids.reshape(shape))


def refine_edges(
    scene: RayScene,
    intrinsics: Intrinsics,
    R: ArrayLike,
    C: ArrayLike,
    uv: ArrayLike,
    normal: ArrayLike,
    span_px: float,
    resolution_px: float = 0.25,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """Locate silhouette edges by marching rays outward along the normal, snapped to the mesh.

    For each building pixel ``uv`` (N, 2) next to the silhouette, rays are cast at
    ``uv + s * normal`` for ``s`` in ``[0, span_px]`` (every ``resolution_px``); the edge lies
    between the last hit and the first miss. The 3D point is then snapped to the edge of the
    last-hit triangle closest to the ray through that midpoint: a face seen at a grazing angle
    would otherwise give a hit point metres behind the silhouette edge, which does not move
    with the silhouette when the pose changes.

    Returns
    -------
    (uv (N, 2), P (N, 3), triangle (N,), ok (N,))
        The pixel where the snapped point projects (observed pixels), the point on the mesh
        edge (ENU m), the triangle id, and whether an edge was found.
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    n = np.asarray(normal, float).reshape(-1, 2)
    R = np.asarray(R, float)
    C = np.asarray(C, float).reshape(3)
    s = np.arange(0.0, span_px + 1e-9, resolution_px)
    pts = uv[:, None, :] + s[None, :, None] * n[:, None, :]  # (N, S, 2)
    d = pixel_rays(intrinsics, R, pts.reshape(-1, 2))
    t, ids = scene.cast(C, d)
    hit = np.isfinite(t).reshape(len(uv), len(s))
    first_miss = np.where(~hit.all(axis=1), np.argmin(hit, axis=1), len(s))
    ok = hit[:, 0] & (first_miss < len(s))
    k = np.clip(first_miss - 1, 0, len(s) - 1)
    rows = np.arange(len(uv))
    tri = ids[rows * len(s) + k]
    mid = pts[rows, k] + 0.5 * resolution_px * n
    ray = pixel_rays(intrinsics, R, mid)
    P = np.full((len(uv), 3), np.nan)
    good = ok & (tri >= 0)
    if np.any(good):
        V = scene.vertices[scene.triangles[tri[good]]]  # (G, 3, 3)
        A = V
        B = np.roll(V, -1, axis=1)
        Q, dist = _closest_on_segments(C, ray[good], A, B)  # (G, 3, 3), (G, 3)
        j = np.argmin(dist, axis=1)
        P[good] = Q[np.arange(len(j)), j]
    ok = good & np.all(np.isfinite(P), axis=1)
    Xc = (P - C) @ R.T
    with np.errstate(invalid="ignore", divide="ignore"):
        xy = Xc[:, :2] / Xc[:, 2:3]
    ok &= Xc[:, 2] > 0
    out_uv = np.full((len(uv), 2), np.nan)
    if np.any(ok):
        out_uv[ok] = intrinsics.distort_normalized(xy[ok])
    return out_uv, P, tri, ok


def _closest_on_segments(C: NDArray, d: NDArray, A: NDArray, B: NDArray) -> tuple[NDArray, NDArray]:
    """Points of segments AB (G, E, 3) closest to rays C + t d (d: (G, 3) unit), and distances."""
    u = B - A  # (G, E, 3)
    w0 = A - C  # (G, E, 3)
    dd = d[:, None, :]
    a = np.einsum("gek,gek->ge", u, u)
    b = np.einsum("gek,gek->ge", u, np.broadcast_to(dd, u.shape))
    c = np.einsum("gek,gek->ge", w0, np.broadcast_to(dd, u.shape))
    e = np.einsum("gek,gek->ge", u, w0)
    den = a - b * b  # |d| = 1
    with np.errstate(invalid="ignore", divide="ignore"):
        sc = np.where(den > 1e-12, (b * c - e) / den, 0.0)
    sc = np.clip(sc, 0.0, 1.0)
    Q = A + sc[..., None] * u
    v = Q - C
    along = np.einsum("gek,gk->ge", v, d)
    perp = v - along[..., None] * dd
    return Q, np.linalg.norm(perp, axis=-1)
