"""Ray casting against the twin's building meshes (open3d ``RaycastingScene``, imported lazily).

All coordinates are ENU metres in the scene's :class:`~pipeline.ar.frames.LocalENU` frame
(x east, y north, z up; ellipsoidal heights through the frame). open3d works in float32, so
the frame should sit within a few km of the queries (the twin's centre): ~1e-4 m resolution.

* :meth:`TwinScene.signed_distance`: metres to the nearest building surface, negative inside
  a building (the meshes are closed solids; inside = odd crossings of a vertical ray).
* :meth:`TwinScene.surface_below`: height of the first building surface hit by a vertical ray
  from above (the roof under a point), NaN where no building is.
* :meth:`TwinScene.visible_fraction`: per viewpoint, the fraction of target points whose
  sight line reaches them without hitting a building first.

The terrain is not in the scene: a hill between a viewpoint and an object does not hide it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.twin import TwinMesh

#: A sight line counts as blocked only when it hits a building this far (m) before its target,
#: so a point lying on a facade or roof is not hidden by the surface it lies on.
SIGHT_EPS_M = 0.05


def open3d_available() -> bool:
    """True when ``open3d`` imports (it is optional: without it the ray checks are skipped)."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class TwinScene:
    """A ray-casting scene of the twin's buildings in one ENU frame."""

    mesh: TwinMesh
    _scene: Any = field(default=None, init=False, repr=False)
    top_m: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        if not self.mesh.empty:
            tm = o3d.t.geometry.TriangleMesh()
            tm.vertex.positions = o3d.core.Tensor(self.mesh.vertices.astype(np.float32))
            tm.triangle.indices = o3d.core.Tensor(self.mesh.triangles.astype(np.int32))
            self._scene.add_triangles(tm)
            self.top_m = float(self.mesh.vertices[:, 2].max())

    def _t(self, a: NDArray) -> Any:
        return self._o3d.core.Tensor(np.ascontiguousarray(a, dtype=np.float32))

    def signed_distance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distance (m) of ``points`` (..., 3) to the buildings; negative inside."""
        p = np.asarray(points, float)
        if self.mesh.empty or p.size == 0:
            return np.full(p.shape[:-1], np.inf)
        flat = p.reshape(-1, 3)
        d = self._scene.compute_distance(self._t(flat)).numpy().astype(np.float64)
        # Inside = odd number of crossings of a vertical ray. open3d's own sign (rays in
        # random directions) flips for ~2 % of points inside LoD1.3 buildings, whose blocks
        # share coincident internal walls; a vertical ray never runs through a wall.
        up = np.column_stack([flat, np.zeros((len(flat), 2)), np.ones(len(flat))])
        crossings = self._scene.count_intersections(self._t(up)).numpy()
        d[crossings % 2 == 1] *= -1.0
        return d.reshape(p.shape[:-1])

    def surface_below(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Up (m) of the highest building surface above ``xy`` (..., 2); NaN where none."""
        a = np.asarray(xy, float)
        flat = a.reshape(-1, 2)
        out = np.full(len(flat), np.nan)
        if self.mesh.empty or len(flat) == 0:
            return out.reshape(a.shape[:-1])
        z0 = self.top_m + 10.0
        rays = np.column_stack(
            [flat, np.full(len(flat), z0), np.zeros((len(flat), 2)), -np.ones(len(flat))]
        )
        t = self._scene.cast_rays(self._t(rays))["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        out[hit] = z0 - t[hit]
        return out.reshape(a.shape[:-1])

    def visible_fraction(self, viewpoints: ArrayLike, targets: ArrayLike) -> NDArray[np.float64]:
        """Fraction (0..1) of ``targets`` (m, 3) seen from each of ``viewpoints`` (k, 3).

        A target is hidden when the segment from the viewpoint hits a building more than
        :data:`SIGHT_EPS_M` before the target.
        """
        v = np.asarray(viewpoints, float).reshape(-1, 3)
        p = np.asarray(targets, float).reshape(-1, 3)
        if len(v) == 0:
            return np.zeros(0)
        if self.mesh.empty or len(p) == 0:
            return np.ones(len(v))
        d = p[None, :, :] - v[:, None, :]
        dist = np.linalg.norm(d, axis=-1)
        unit = d / np.maximum(dist, 1e-9)[..., None]
        rays = np.concatenate([np.broadcast_to(v[:, None, :], d.shape), unit], axis=-1)
        t = self._scene.cast_rays(self._t(rays.reshape(-1, 6)))["t_hit"].numpy()
        t = t.astype(np.float64).reshape(dist.shape)
        seen = ~(t < dist - SIGHT_EPS_M)
        return seen.mean(axis=1)


@dataclass(frozen=True)
class ObjectBox:
    """An object's bounding box in ENU: base centre (m), axes (columns: x right, y forward,
    z up, unit ENU vectors) and size (width, depth, height) m."""

    base: NDArray[np.float64]
    axes: NDArray[np.float64]
    size: tuple[float, float, float]

    def moved(self, delta: ArrayLike) -> ObjectBox:
        return ObjectBox(self.base + np.asarray(delta, float), self.axes, self.size)

    def lattice(self, n: int = 5) -> NDArray[np.float64]:
        """``n**3`` points on a regular lattice over the box (faces and corners included)."""
        u = np.linspace(-0.5, 0.5, n)
        gx, gy, gz = np.meshgrid(u, u, u + 0.5, indexing="ij")
        local = np.stack([gx, gy, gz], axis=-1).reshape(-1, 3) * np.asarray(self.size)
        return self.base + local @ self.axes.T

    def surface(self, n: int = 5) -> NDArray[np.float64]:
        """Lattice points on the box's faces (``n**3 - (n-2)**3`` points)."""
        u = np.arange(n)
        i, j, k = np.meshgrid(u, u, u, indexing="ij")
        on = (np.minimum(np.minimum(i, j), k) == 0) | (np.maximum(np.maximum(i, j), k) == n - 1)
        return self.lattice(n)[on.reshape(-1)]

    def footprint(self, inset: float = 0.0) -> NDArray[np.float64]:
        """Base centre and the four base corners (5, 3), corners pulled in by ``inset`` m."""
        w, d = max(self.size[0] / 2 - inset, 0.0), max(self.size[1] / 2 - inset, 0.0)
        c = np.array([[0, 0], [-w, -d], [w, -d], [w, d], [-w, d]], float)
        return self.base + c @ self.axes[:, :2].T

    def overlap_m3(self, other: ObjectBox) -> float:
        """Volume (m^3) shared with ``other``: footprint intersection x vertical overlap.

        Treats both boxes as upright (their footprints in the horizontal plane), as the
        registration overlap check does; tilted three-point objects are approximated.
        """
        import cv2

        a = self.footprint()[1:, :2].astype(np.float32)
        b = other.footprint()[1:, :2].astype(np.float32)
        area, _ = cv2.intersectConvexConvex(a, b)
        dz = min(self.base[2] + self.size[2], other.base[2] + other.size[2]) - max(
            self.base[2], other.base[2]
        )
        return float(area) * max(float(dz), 0.0)

    def contains_depth(self, points: ArrayLike) -> NDArray[np.float64]:
        """Depth (m) of ``points`` inside the box (distance to its nearest face); <= 0 outside."""
        local = (np.asarray(points, float) - self.base) @ self.axes
        half = np.asarray(self.size) / 2
        dx = half[0] - np.abs(local[..., 0])
        dy = half[1] - np.abs(local[..., 1])
        dz = np.minimum(local[..., 2], self.size[2] - local[..., 2])
        return np.minimum(np.minimum(dx, dy), dz)


def penetration_depth(scene: TwinScene, box: ObjectBox, n: int = 5) -> tuple[float, int]:
    """How deep (m) the object and the buildings interpenetrate, and the building row.

    The larger of (a) the deepest object lattice point inside a building (minus its signed
    distance) and (b) the deepest building vertex inside the object box. Exact for a box
    that overlaps a wall or corner; (b) catches a building smaller than the lattice spacing.
    """
    pts = box.lattice(n)
    sd = scene.signed_distance(pts)
    depth_a = float(max(0.0, -sd.min())) if sd.size else 0.0
    v = scene.mesh.vertices
    depth_b = 0.0
    row = -1
    if len(v):
        inside = box.contains_depth(v)
        k = int(np.argmax(inside))
        depth_b = float(max(0.0, inside[k]))
        if depth_b > 0:
            tri = np.flatnonzero((scene.mesh.triangles == k).any(axis=1))
            row = int(scene.mesh.building_index[tri[0]]) if len(tri) else -1
    if depth_a >= depth_b and depth_a > 0:
        row = _nearest_building(scene, pts[int(np.argmin(sd))])
    return max(depth_a, depth_b), row


def _nearest_building(scene: TwinScene, point: NDArray) -> int:
    res = scene._scene.compute_closest_points(scene._t(point[None, :]))
    tri = int(res["primitive_ids"].numpy()[0])
    return int(scene.mesh.building_index[tri]) if 0 <= tri < len(scene.mesh.building_index) else -1
