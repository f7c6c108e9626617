"""Roof planes (RANSAC) and roof type, per building, from its DSM roof points.

Planes are found one after another (largest first): RANSAC on the remaining points, then a
least-squares refit on the inliers. Backends: a vectorised numpy RANSAC (default; seeded from
the building id, so results are identical across runs, processes, thread counts and tilings)
or open3d's ``segment_plane`` (opt-in). open3d 0.20's sampling is NOT reproducible:
``o3d.utility.random.seed`` does not fix it, and planes differed between runs and between
``OMP_NUM_THREADS`` settings on the same points (measured), so ``auto`` means numpy.

Classification (``classify_roof``), with ``flat`` = slope below ``flat_slope_deg``:

* no plane explains ``vegetation_inlier_fraction`` of the points -> ``complex``;
* only flat planes -> their heights clustered into levels ``level_step_m`` apart; levels of at
  least ``min_level_area_m2`` count, smaller ones when ``tall_level_step_m`` from all of
  those: one -> ``flat``, more -> ``multi-level``;
* flat and pitched planes both covering > 25 % of the plane area -> ``complex``;
* one pitched plane holding ``shed_plane_fraction`` of the pitched area -> ``shed``;
* otherwise ``gable`` when more than ``gable_outline_fraction`` of the outline band is above
  mid-roof height (gable walls reach the ridge), else ``hip`` (eaves all round).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field

import numpy as np

from pipeline.heights.params import HeightsParams

HAVE_OPEN3D = importlib.util.find_spec("open3d") is not None


@dataclass(slots=True)
class Plane:
    """One roof plane: ``z = a x + b y + c`` (local metres), its inliers and orientation."""

    a: float
    b: float
    c: float
    inliers: np.ndarray  # indices into the building's points
    area_m2: float
    z_median: float
    z_low: float  # 2nd percentile of inlier z
    z_high: float  # 98th percentile of inlier z

    @property
    def slope_deg(self) -> float:
        return float(np.degrees(np.arctan(np.hypot(self.a, self.b))))

    @property
    def azimuth_deg(self) -> float:
        """Downslope direction, degrees clockwise from grid north (+y)."""
        return float(np.degrees(np.arctan2(-self.a, -self.b)) % 360.0)


@dataclass(slots=True)
class RoofShape:
    roof_type: str
    planes: list[Plane] = field(default_factory=list)
    levels: list[float] = field(default_factory=list)  # absolute z of flat levels, ascending
    # per level, the smallest area it counts with (m2): min_level_area_m2, or
    # min_plane_area_m2 for a level far from every full-size one (tall_level_step_m)
    level_min_area_m2: list[float] = field(default_factory=list)
    eave_z: float = float("nan")
    ridge_z: float = float("nan")
    inlier_fraction: float = 0.0


def _refit(pts: np.ndarray, idx: np.ndarray) -> tuple[float, float, float]:
    """Least-squares ``z = a x + b y + c`` through ``pts[idx]``."""
    p = pts[idx]
    design = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    (a, b, c), *_ = np.linalg.lstsq(design, p[:, 2], rcond=None)
    return float(a), float(b), float(c)


def _ransac_numpy(
    pts: np.ndarray, distance_m: float, iterations: int, rng: np.random.Generator
) -> np.ndarray | None:
    """Normal (unit, 4-vector with offset) of the plane with most inliers, or None."""
    n = len(pts)
    tri = rng.integers(0, n, size=(iterations, 3))
    p0, p1, p2 = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    normal = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(normal, axis=1)
    good = norm > 1e-9
    if not good.any():
        return None
    normal = normal[good] / norm[good, None]
    d = -np.einsum("ij,ij->i", normal, p0[good])
    # Chunk the hypotheses so the distance matrix stays small (<= ~4 M floats).
    best, best_count = None, -1
    step = max(1, 4_000_000 // max(n, 1))
    for s in range(0, len(normal), step):
        dist = np.abs(pts @ normal[s : s + step].T + d[s : s + step])
        counts = (dist <= distance_m).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count = int(counts[k])
            best = np.append(normal[s + k], d[s + k])
    return best


def _ransac_open3d(
    pts: np.ndarray, distance_m: float, iterations: int, seed: int
) -> np.ndarray | None:
    import open3d as o3d

    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    model, _ = pcd.segment_plane(
        distance_threshold=distance_m, ransac_n=3, num_iterations=iterations
    )
    return np.asarray(model, dtype=np.float64)


def resolve_backend(backend: str) -> str:
    """``auto`` -> ``numpy`` (reproducible); ``open3d`` needs the package."""
    if backend == "open3d" and not HAVE_OPEN3D:
        raise ImportError("plane_backend 'open3d' needs the open3d package (pip install open3d)")
    return "numpy" if backend == "auto" else backend


def fit_planes(
    pts: np.ndarray, *, pixel_area_m2: float, params: HeightsParams, seed: int
) -> list[Plane]:
    """Planes of a building's roof points ``pts`` (N x 3, metres, x/y centred on the roof).

    ``pixel_area_m2`` is the ground area one point stands for (after subsampling).
    """
    backend = resolve_backend(params.plane_backend)
    rng = np.random.default_rng(seed)
    n_all = len(pts)
    remaining = np.arange(n_all)
    min_pts = max(
        3,
        int(np.ceil(params.min_plane_area_m2 / pixel_area_m2)),
        int(params.min_plane_fraction * n_all),
    )
    planes: list[Plane] = []
    for k in range(params.max_planes):
        if len(remaining) < min_pts:
            break
        sub = pts[remaining]
        if backend == "open3d":
            model = _ransac_open3d(sub, params.plane_distance_m, params.ransac_iterations, seed + k)
        else:
            model = _ransac_numpy(sub, params.plane_distance_m, params.ransac_iterations, rng)
        if model is None or abs(model[2]) < 1e-6:  # vertical plane: a wall, not a roof
            break
        a, b, c = -model[0] / model[2], -model[1] / model[2], -model[3] / model[2]
        inl = np.abs(sub[:, 2] - (a * sub[:, 0] + b * sub[:, 1] + c)) <= params.plane_distance_m
        if inl.sum() < min_pts:
            break
        # Two least-squares refits on the inliers (robust to RANSAC's sampling noise).
        for _ in range(2):
            a, b, c = _refit(sub, np.flatnonzero(inl))
            resid = np.abs(sub[:, 2] - (a * sub[:, 0] + b * sub[:, 1] + c))
            inl = resid <= params.plane_distance_m * np.sqrt(1.0 + a * a + b * b)
        if inl.sum() < min_pts:
            break
        idx = remaining[inl]
        z = pts[idx, 2]
        lo, med, hi = np.percentile(z, [2.0, 50.0, 98.0])
        planes.append(
            Plane(a, b, c, idx, float(len(idx) * pixel_area_m2), float(med), float(lo), float(hi))
        )
        remaining = remaining[~inl]
    return planes


def classify_roof(
    planes: list[Plane],
    n_points: int,
    outline_z: np.ndarray,
    roof_z: np.ndarray,
    *,
    params: HeightsParams,
    z_offset: float = 0.0,
) -> RoofShape:
    """Roof type, eave and ridge (absolute z) from the fitted planes.

    ``roof_z`` are all roof point heights and ``outline_z`` the heights of the roof's outline
    band (absolute); plane heights are relative to ``z_offset``.
    """
    inliers = sum(len(p.inliers) for p in planes)
    frac = inliers / n_points if n_points else 0.0
    shape = RoofShape("complex", planes, inlier_fraction=frac)
    if not planes or frac < params.vegetation_inlier_fraction:
        if roof_z.size:
            shape.eave_z, shape.ridge_z = (float(v) for v in np.percentile(roof_z, [5.0, 95.0]))
        return shape
    flat = [p for p in planes if p.slope_deg < params.flat_slope_deg]
    pitched = [p for p in planes if p.slope_deg >= params.flat_slope_deg]
    flat_area = sum(p.area_m2 for p in flat)
    pitched_area = sum(p.area_m2 for p in pitched)
    total = flat_area + pitched_area
    if not pitched or pitched_area < 0.1 * total:
        levels, shape.level_min_area_m2 = _levels(flat, params)
        shape.levels = [z + z_offset for z in levels]
        shape.roof_type = "multi-level" if len(levels) > 1 else "flat"
        deck = min(levels) + z_offset if levels else flat[0].z_median + z_offset
        top = max(levels) + z_offset if levels else deck
        shape.eave_z = deck
        band = float(np.percentile(outline_z, 90.0)) if outline_z.size else top
        # A parapet shows up as an outline band above the deck of a one-level roof.
        shape.ridge_z = max(top, band) if shape.roof_type == "flat" else top
        return shape
    shape.eave_z = min(p.z_low for p in pitched) + z_offset
    shape.ridge_z = max(p.z_high for p in pitched) + z_offset
    if flat_area > 0.25 * total and pitched_area > 0.25 * total:
        return shape
    largest = max(p.area_m2 for p in pitched)
    if largest >= params.shed_plane_fraction * pitched_area:
        shape.roof_type = "shed"
        return shape
    mid = 0.5 * (shape.eave_z + shape.ridge_z)
    high = float(np.mean(outline_z > mid)) if outline_z.size else 0.0
    shape.roof_type = "gable" if high > params.gable_outline_fraction else "hip"
    return shape


def _levels(flat: list[Plane], params: HeightsParams) -> tuple[list[float], list[float]]:
    """Heights (relative) of flat levels: planes clustered by height, big enough to count;
    and per level the smallest area (m2) it counts with (see :class:`RoofShape`)."""
    order = sorted(flat, key=lambda p: p.z_median)
    groups: list[list[Plane]] = []
    for p in order:
        if groups and p.z_median - groups[-1][-1].z_median < params.level_step_m:
            groups[-1].append(p)
        else:
            groups.append([p])
    area = np.array([sum(p.area_m2 for p in g) for g in groups])
    z = np.array(
        [np.average([p.z_median for p in g], weights=[p.area_m2 for p in g]) for g in groups]
    )
    big = area >= params.min_level_area_m2
    keep = big.copy()
    if params.tall_level_step_m is not None and big.any():
        # a small part far above or below every large level is a tower or a low wing, not a
        # rooftop unit (planes below min_plane_area_m2 never reach here)
        gap = np.abs(z[:, None] - z[None, big]).min(axis=1)
        keep |= gap >= params.tall_level_step_m
    min_area = np.where(big, params.min_level_area_m2, params.min_plane_area_m2)
    return [float(v) for v in z[keep]], [float(a) for a in min_area[keep]]
