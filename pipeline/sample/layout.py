"""Site layout: survey coverage, roads, trees and cars (vector objects in CRS metres)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from pipeline.sample.terrain import Terrain


@dataclass(frozen=True)
class Coverage:
    """Survey coverage: the square grid with cut corners (no data beyond, like ODM edges).

    ``cuts_m`` are the leg lengths (m) of the triangles cut at the NW, NE, SE, SW corners.
    """

    xmin: float
    ymin: float
    xmax: float
    ymax: float
    cuts_m: tuple[float, float, float, float]

    @property
    def polygon(self) -> Polygon:
        nw, ne, se, sw = self.cuts_m
        x0, y0, x1, y1 = self.xmin, self.ymin, self.xmax, self.ymax
        pts = [
            (x0, y1 - nw), (x0 + nw, y1), (x1 - ne, y1), (x1, y1 - ne),
            (x1, y0 + se), (x1 - se, y0), (x0 + sw, y0), (x0, y0 + sw),
        ]  # fmt: skip
        return shapely.orient_polygons(Polygon(pts).buffer(0))

    def mask(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """True where pixel centres (outer product of ``ys`` rows, ``xs`` cols) are covered."""
        nw, ne, se, sw = self.cuts_m
        left = (xs - self.xmin)[None, :]
        right = (self.xmax - xs)[None, :]
        top = (self.ymax - ys)[:, None]
        bottom = (ys - self.ymin)[:, None]
        return (
            (left + top >= nw)
            & (right + top >= ne)
            & (right + bottom >= se)
            & (left + bottom >= sw)
        )


@dataclass(frozen=True, slots=True)
class Road:
    """A straight road: a point on its centreline, unit direction, width (m), markings."""

    x: float
    y: float
    dx: float
    dy: float
    width_m: float
    centre_line: bool
    lane_lines: bool

    def polygon(self, extent_box: Polygon, extra_m: float = 0.0) -> Polygon:
        """The carriageway (plus ``extra_m`` each side) clipped to ``extent_box``."""
        far = 1e4
        line = LineString(
            [
                (self.x - far * self.dx, self.y - far * self.dy),
                (self.x + far * self.dx, self.y + far * self.dy),
            ]
        )
        return line.buffer(self.width_m / 2 + extra_m, cap_style="flat").intersection(extent_box)

    @property
    def theta(self) -> float:
        return float(np.arctan2(self.dy, self.dx))


@dataclass(frozen=True)
class Trees:
    """Tree crowns (arrays of equal length): trunk position, crown radius, top height.

    ``x, y`` CRS m; ``radius_m`` crown radius; ``height_m`` top above ``ground_z`` (m);
    ``lobes`` (n, 4) amplitudes and phases of the crown outline's 3- and 5-fold lobes.
    """

    x: np.ndarray
    y: np.ndarray
    radius_m: np.ndarray
    height_m: np.ndarray
    ground_z: np.ndarray
    lobes: np.ndarray

    def __len__(self) -> int:
        return int(self.x.size)


@dataclass(frozen=True)
class Cars:
    """Cars (arrays): centre (CRS m), heading unit vector, length/width (m), colour index."""

    x: np.ndarray
    y: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    colour: np.ndarray

    def __len__(self) -> int:
        return int(self.x.size)


CAR_BODY_M = 0.95
CAR_ROOF_M = 1.5


def make_coverage(rng: np.random.Generator, xmin: float, ymin: float, extent_m: float) -> Coverage:
    """Cut 0-4 corners by 3-9 % of the extent each."""
    cuts = np.where(rng.random(4) < 0.6, rng.uniform(0.03, 0.09, 4) * extent_m, 0.0)
    return Coverage(xmin, ymin, xmin + extent_m, ymin + extent_m, tuple(float(c) for c in cuts))


def make_roads(
    rng: np.random.Generator, xmin: float, ymin: float, extent_m: float
) -> tuple[list[Road], float]:
    """A loose street grid: 1-5 straight roads (scaled with extent) along two orientations.

    Returns the roads and the grid orientation (rad, never axis-aligned).
    """
    theta = float(rng.uniform(np.radians(12), np.radians(78)))
    n = max(1, int(round(extent_m / 400.0 * rng.uniform(2.5, 4.5))))
    roads: list[Road] = []
    for i in range(n):
        t = theta + (np.pi / 2 if i % 2 else 0.0) + rng.normal(0.0, 0.05)
        width = float(rng.choice([4.0, 6.0, 7.5, 10.0, 13.0], p=[0.2, 0.25, 0.25, 0.2, 0.1]))
        x = xmin + extent_m * rng.uniform(0.2, 0.8)
        y = ymin + extent_m * rng.uniform(0.2, 0.8)
        roads.append(
            Road(x, y, float(np.cos(t)), float(np.sin(t)), width, width >= 7.0, width >= 10.0)
        )
    return roads, theta


def make_trees(
    rng: np.random.Generator,
    terrain: Terrain,
    roads: list[Road],
    footprints: list[Polygon],
    coverage: Polygon,
    extent_box: Polygon,
) -> Trees:
    """Street trees, park clumps and garden trees (some crowns overhang roofs).

    Trunks avoid roads and buildings; crowns 1.5-5 m radius, 4-16 m high.
    """
    xmin, ymin, xmax, ymax = extent_box.bounds
    extent = xmax - xmin
    pts: list[np.ndarray] = []
    for road in roads:
        if rng.random() < 0.55:
            step = rng.uniform(7.0, 12.0)
            t = np.arange(-1.5 * extent, 1.5 * extent, step) + rng.uniform(0, step)
            for side in (-1.0, 1.0):
                off = side * (road.width_m / 2 + rng.uniform(1.2, 2.0))
                x = road.x + t * road.dx - off * road.dy
                y = road.y + t * road.dy + off * road.dx
                keep = rng.random(t.size) < 0.8
                pts.append(np.column_stack([x, y])[keep])
    n_parks = max(1, int(round(rng.uniform(1.5, 4.0) * (extent / 400.0) ** 2)))
    for _ in range(n_parks):
        c = rng.uniform([xmin, ymin], [xmax, ymax])
        k = int(rng.integers(8, 35))
        pts.append(c + rng.normal(0.0, rng.uniform(6.0, 15.0), (k, 2)))
    for fp in footprints:
        if rng.random() < 0.3:
            # a garden tree 1.5-3 m outside a random wall: its crown overhangs the roof
            ring = fp.exterior
            p = ring.interpolate(rng.uniform(0, ring.length))
            c = np.array(fp.centroid.coords[0])
            d = np.array(p.coords[0]) - c
            d /= max(np.hypot(*d), 1e-6)
            pts.append((np.array(p.coords[0]) + d * rng.uniform(1.5, 3.0))[None, :])
    xy = np.concatenate(pts) if pts else np.empty((0, 2))
    geoms = shapely.points(xy)
    blocked = shapely.union_all(
        [r.polygon(extent_box, 0.8) for r in roads] + [f.buffer(0.8) for f in footprints]
    )
    shapely.prepare(blocked)
    keep = shapely.contains_xy(extent_box, xy[:, 0], xy[:, 1]) & ~shapely.intersects(blocked, geoms)
    xy = xy[keep]
    n = xy.shape[0]
    height = rng.uniform(4.0, 16.0, n)
    radius = np.clip(height * rng.uniform(0.22, 0.38, n), 1.5, 5.0)
    lobes = np.column_stack(
        [rng.uniform(0.0, 0.12, n), rng.uniform(0, 2 * np.pi, n),
         rng.uniform(0.0, 0.08, n), rng.uniform(0, 2 * np.pi, n)]
    )  # fmt: skip
    ground = terrain.elevation(xy[:, 0], xy[:, 1])
    return Trees(xy[:, 0], xy[:, 1], radius, height, ground, lobes)


def make_cars(rng: np.random.Generator, roads: list[Road], extent_box: Polygon) -> Cars:
    """Cars in the lanes of roads at least 6 m wide, 6-40 m apart, along the road."""
    xmin, ymin, xmax, ymax = extent_box.bounds
    extent = xmax - xmin
    rows: list[np.ndarray] = []
    for road in roads:
        if road.width_m < 6.0:
            continue
        for side in (-1.0, 1.0):
            gaps = rng.uniform(6.0, 40.0, int(3 * extent / 6.0))
            t = -1.5 * extent + np.cumsum(gaps)
            t = t[t < 1.5 * extent]
            off = side * road.width_m / 4
            x = road.x + t * road.dx - off * road.dy
            y = road.y + t * road.dy + off * road.dx
            inside = (x > xmin) & (x < xmax) & (y > ymin) & (y < ymax)
            x, y = x[inside], y[inside]
            h = np.full(x.size, side)
            rows.append(np.column_stack([x, y, h * road.dx, h * road.dy]))
    a = np.concatenate(rows) if rows else np.empty((0, 4))
    n = a.shape[0]
    jitter = rng.normal(0.0, 0.03, n)
    c, s = np.cos(jitter), np.sin(jitter)
    return Cars(
        a[:, 0],
        a[:, 1],
        a[:, 2] * c - a[:, 3] * s,
        a[:, 2] * s + a[:, 3] * c,
        rng.uniform(4.0, 5.0, n),
        rng.uniform(1.7, 1.9, n),
        rng.integers(0, 8, n),
    )


def extent_box_of(xmin: float, ymin: float, extent_m: float) -> Polygon:
    """The survey square (CRS metres)."""
    return box(xmin, ymin, xmin + extent_m, ymin + extent_m)
