"""Building footprints: shapes as unions of rectangles in a local frame, and their placement.

A building is described in its own frame: ``u`` along its main axis, ``v`` across it, both in
metres from its centre, rotated by ``theta`` (radians, counter-clockwise from east). Every shape
is a union of axis-aligned rectangles of that frame (an L is two, a courtyard four), which gives
exact footprints, exact raster masks (pixel centre inside a rectangle) and per-wing roofs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Polygon

SHAPES = ("rectangle", "L", "T", "U", "courtyard")
_SHAPE_P = (0.42, 0.2, 0.13, 0.13, 0.12)
MIN_AREA_M2 = 60.0
MAX_AREA_M2 = 1500.0
GAP_M = 2.0  # minimum clearance between buildings that do not share a wall


@dataclass(frozen=True, slots=True)
class Rect:
    """Axis-aligned rectangle of a building frame, metres."""

    u0: float
    u1: float
    v0: float
    v1: float

    @property
    def length(self) -> float:
        return self.u1 - self.u0

    @property
    def width(self) -> float:
        return self.v1 - self.v0


@dataclass(frozen=True)
class Footprint:
    """A placed footprint: shape name, local rectangles, centre and rotation (CRS metres)."""

    shape: str
    rects: tuple[Rect, ...]
    cx: float
    cy: float
    theta: float
    polygon: Polygon

    def to_world(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Building-frame coordinates to CRS x, y (m)."""
        c, s = np.cos(self.theta), np.sin(self.theta)
        return self.cx + u * c - v * s, self.cy + u * s + v * c


def _rect_polygon(r: Rect, cx: float, cy: float, theta: float) -> Polygon:
    u = np.array([r.u0, r.u1, r.u1, r.u0])
    v = np.array([r.v0, r.v0, r.v1, r.v1])
    c, s = np.cos(theta), np.sin(theta)
    return Polygon(np.column_stack([cx + u * c - v * s, cy + u * s + v * c]))


def footprint_polygon(rects: tuple[Rect, ...], cx: float, cy: float, theta: float) -> Polygon:
    """Union of the rectangles in CRS metres, snapped to a 1 mm grid (exact shared walls)."""
    polys = [_rect_polygon(r, cx, cy, theta) for r in rects]
    geom = shapely.union_all(polys, grid_size=0.001)
    if geom.geom_type != "Polygon":  # parts always overlap or touch along an edge
        geom = max(shapely.get_parts(geom), key=lambda g: g.area)
    return shapely.orient_polygons(geom)


def _shape_rects(shape: str, rng: np.random.Generator) -> tuple[Rect, ...]:
    """Rectangles of one shape at unit depth (the main bar is 1 wide), before scaling."""
    if shape == "rectangle":
        length = rng.uniform(1.0, 2.6)
        return (Rect(-length / 2, length / 2, -0.5, 0.5),)
    length = rng.uniform(2.0, 3.6)
    wing_w = rng.uniform(0.7, 1.0)
    wing_d = rng.uniform(0.7, 1.8)
    bar = Rect(-length / 2, length / 2, -0.5, 0.5)
    if shape == "L":
        return (bar, Rect(length / 2 - wing_w, length / 2, 0.5 - 1e-9, 0.5 + wing_d))
    if shape == "T":
        off = rng.uniform(-0.15, 0.15) * length
        return (bar, Rect(off - wing_w / 2, off + wing_w / 2, 0.5 - 1e-9, 0.5 + wing_d))
    if shape == "U":
        return (
            bar,
            Rect(-length / 2, -length / 2 + wing_w, 0.5 - 1e-9, 0.5 + wing_d),
            Rect(length / 2 - wing_w, length / 2, 0.5 - 1e-9, 0.5 + wing_d),
        )
    # courtyard: a ring of four bars of depth 1 around a hole at least 1 x 1
    outer_l = rng.uniform(3.0, 4.5)
    outer_w = rng.uniform(3.0, min(outer_l, 4.0))
    hl, hw = outer_l / 2, outer_w / 2
    return (
        Rect(-hl, hl, -hw, -hw + 1.0),
        Rect(-hl, hl, hw - 1.0, hw),
        Rect(-hl, -hl + 1.0, -hw, hw),
        Rect(hl - 1.0, hl, -hw, hw),
    )


def _centre_and_scale(rects: tuple[Rect, ...], scale: float) -> tuple[Rect, ...]:
    u0 = min(r.u0 for r in rects)
    u1 = max(r.u1 for r in rects)
    v0 = min(r.v0 for r in rects)
    v1 = max(r.v1 for r in rects)
    du, dv = (u0 + u1) / 2, (v0 + v1) / 2
    return tuple(
        Rect((r.u0 - du) * scale, (r.u1 - du) * scale, (r.v0 - dv) * scale, (r.v1 - dv) * scale)
        for r in rects
    )


def draw_shape(rng: np.random.Generator) -> tuple[str, tuple[Rect, ...]]:
    """Draw a shape and its rectangles (metres, centred on the bounding box) of 60-1500 m2."""
    shape = str(rng.choice(SHAPES, p=_SHAPE_P))
    area = float(np.clip(np.exp(rng.normal(np.log(200.0), 0.75)), MIN_AREA_M2, MAX_AREA_M2))
    if shape in ("U", "T"):
        area = max(area, rng.uniform(180.0, 500.0))
    elif shape == "courtyard":
        area = max(area, rng.uniform(450.0, 1400.0))
    rects = _shape_rects(shape, rng)
    unit_area = footprint_polygon(rects, 0.0, 0.0, 0.0).area
    scale = float(np.sqrt(area / unit_area))
    return shape, _centre_and_scale(rects, scale)


@dataclass
class _Placed:
    """The footprints placed so far, with what the clearance test needs of each (CRS metres).

    ``buffered[i]`` is footprint ``i`` grown by ``GAP_M`` (mitred corners); ``boxes[i]`` its
    bounds ``(minx, miny, maxx, maxy)``, a cheap first filter before the exact tests.
    """

    site: Polygon
    blocked: Polygon
    footprints: list[Footprint] = field(default_factory=list)
    buffered: list[Polygon] = field(default_factory=list)
    boxes: np.ndarray = field(default_factory=lambda: np.empty((0, 4)))

    def _near(self, poly: Polygon) -> np.ndarray:
        """Indices of the placed footprints whose bounds come within ``GAP_M`` of ``poly``'s."""
        b = poly.bounds
        boxes = self.boxes
        return np.flatnonzero(
            (boxes[:, 0] < b[2] + GAP_M)
            & (boxes[:, 2] > b[0] - GAP_M)
            & (boxes[:, 1] < b[3] + GAP_M)
            & (boxes[:, 3] > b[1] - GAP_M)
        )

    def fits(self, poly: Polygon, partner: int | None) -> bool:
        """Whether ``poly`` lies in the site, off the blocked areas and ``GAP_M`` clear of every
        placed footprint but ``partner``, which it may touch along a wall (overlap <= 1e-3 m2)."""
        if not self.site.contains(poly) or self.blocked.intersects(poly):
            return False
        if self.boxes.shape[0] == 0:
            return True
        for i in self._near(poly):
            if i == partner:
                if self.footprints[i].polygon.intersection(poly).area > 1e-3:
                    return False
            elif self.buffered[i].intersects(poly):
                return False
        return True

    def add(self, fp: Footprint) -> None:
        self.footprints.append(fp)
        self.buffered.append(fp.polygon.buffer(GAP_M, join_style="mitre"))
        self.boxes = np.vstack([self.boxes, np.array(fp.polygon.bounds)])


def _terraced_neighbour(rng: np.random.Generator, prev: Footprint) -> Footprint:
    """A rectangle wall-to-wall with the rectangle ``prev`` at one end of its main axis,
    0.8 to 1.1 times as deep, one long side in line with one of ``prev``'s, and at least
    ``MIN_AREA_M2``; same rotation as ``prev``."""
    bar = prev.rects[0]
    depth = bar.width * rng.uniform(0.8, 1.1)
    length = float(np.clip(depth * rng.uniform(1.0, 2.2), 6.0, 40.0))
    if length * depth < MIN_AREA_M2:
        length = MIN_AREA_M2 / depth
    rects = (Rect(-length / 2, length / 2, -depth / 2, depth / 2),)
    side = 1.0 if rng.random() < 0.5 else -1.0
    # centre offset in prev's frame: the two ends touch, one long side of each in line
    du = side * (bar.length + length) / 2
    dv = (bar.width - depth) / 2 * rng.choice([-1.0, 1.0])
    cx, cy = prev.to_world(np.array(du), np.array(dv))
    return Footprint(
        "rectangle",
        rects,
        float(cx),
        float(cy),
        prev.theta,
        footprint_polygon(rects, float(cx), float(cy), prev.theta),
    )


def _draw_theta(
    rng: np.random.Generator,
    cx: float,
    cy: float,
    orientations: np.ndarray,
    orientation_at: Callable[[float, float], float],
) -> float:
    """Rotation (rad, in [0, pi)) of a building centred at ``(cx, cy)`` (CRS m): 80 % follow
    the nearest street (along it or square to it, jittered by a normal of 0.04 rad), the rest one of
    the street-grid ``orientations`` give or take 0.6 rad."""
    if rng.random() < 0.8:
        theta = orientation_at(cx, cy) + rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.04)
    else:
        theta = float(rng.choice(orientations)) + rng.uniform(-0.6, 0.6)
    return float(np.mod(theta, np.pi))


def _free_standing(
    rng: np.random.Generator,
    bounds: tuple[float, float, float, float],
    orientations: np.ndarray,
    orientation_at: Callable[[float, float], float],
) -> Footprint:
    """A footprint of a random shape, centred uniformly in ``bounds`` (CRS m)."""
    minx, miny, maxx, maxy = bounds
    shape, rects = draw_shape(rng)
    cx = float(rng.uniform(minx, maxx))
    cy = float(rng.uniform(miny, maxy))
    theta = _draw_theta(rng, cx, cy, orientations, orientation_at)
    return Footprint(shape, rects, cx, cy, theta, footprint_polygon(rects, cx, cy, theta))


def place_footprints(
    rng: np.random.Generator,
    n_target: int,
    site: Polygon,
    blocked: Polygon,
    orientations: np.ndarray,
    orientation_at: Callable[[float, float], float],
    max_attempts: int,
) -> list[Footprint]:
    """Place up to ``n_target`` non-overlapping footprints inside ``site``, avoiding ``blocked``.

    Parameters
    ----------
    rng:
        The buildings' random stream (the draws, in order, fix the layout).
    site:
        Where footprints may lie (CRS metres).
    blocked:
        Areas footprints must not touch (roads with their verges).
    orientations, orientation_at:
        ``orientation_at(x, y)`` gives the street orientation (rad) near a point; most
        buildings follow it (plus 0 or 90 degrees and a few degrees of jitter).
    max_attempts:
        Candidate draws before giving up (the count may then fall short of ``n_target``).

    Returns
    -------
    list of Footprint
        About 15 % are placed wall-to-wall against the previous one (terraced pairs).
    """
    placed = _Placed(site, blocked)
    bounds = site.bounds
    shapely.prepare(site)
    shapely.prepare(blocked)
    attempts = 0
    while len(placed.footprints) < n_target and attempts < max_attempts:
        attempts += 1
        prev = placed.footprints[-1] if placed.footprints else None
        # a terraced neighbour only after a rectangle, and only 30 % of the time
        partner: int | None
        if prev is not None and prev.shape == "rectangle" and rng.random() < 0.3:
            fp, partner = _terraced_neighbour(rng, prev), len(placed.footprints) - 1
        else:
            fp, partner = _free_standing(rng, bounds, orientations, orientation_at), None
        if placed.fits(fp.polygon, partner):
            placed.add(fp)
    return placed.footprints
