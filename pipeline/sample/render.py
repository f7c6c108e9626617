"""Render the scene's surfaces on rows of a grid: true DSM, terrain, surface class, object id."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.sample.grid import Grid
from pipeline.sample.layout import CAR_BODY_M, CAR_ROOF_M
from pipeline.sample.roofs import KIND_PARAPET, KIND_SUPER, RoofRaster
from pipeline.sample.scene import Scene

# surface classes of a pixel
GROUND, ROAD, LINE_YELLOW, LINE_WHITE, ROOF, PARAPET, SUPER, TREE, CAR = range(9)


@dataclass
class Surface:
    """Rendered rows ``row0:row0 + h`` (all columns) of a grid.

    ``dsm`` true surface z (m, float32, before blur and noise), ``terrain`` bare-earth z (m),
    ``cls`` surface class, ``obj`` building id / tree index / car index per class,
    ``tex`` roof tile modulation (1 elsewhere).
    """

    row0: int
    dsm: np.ndarray
    terrain: np.ndarray
    cls: np.ndarray
    obj: np.ndarray
    tex: np.ndarray


def _rows_overlap(
    grid: Grid, row0: int, row1: int, ymin: np.ndarray, ymax: np.ndarray
) -> np.ndarray:
    top = grid.y0 - row0 * grid.gsd_m
    bottom = grid.y0 - row1 * grid.gsd_m
    return np.flatnonzero((ymax > bottom) & (ymin < top))


def render_rows(
    scene: Scene, grid: Grid, row0: int, row1: int, roofs: Sequence[RoofRaster]
) -> Surface:
    """Render rows ``row0:row1`` of ``grid``; ``roofs[i]`` is building i's roof on this grid."""
    h, w = row1 - row0, grid.width
    xs = grid.col_x(0, w)
    ys = grid.row_y(row0, row1)
    terrain = scene.terrain.grid(xs, ys)
    dsm = terrain.copy()
    cls = np.zeros((h, w), np.uint8)
    obj = np.zeros((h, w), np.int32)
    tex = np.ones((h, w), np.float32)

    for road in scene.roads:
        # signed distance across the road and distance along it, metres
        across = (xs[None, :] - road.x) * -road.dy + (ys[:, None] - road.y) * road.dx
        a = np.abs(across)
        cls[a < road.width_m / 2] = ROAD
        if road.centre_line:
            cls[(a > 0.06) & (a < 0.21)] = LINE_YELLOW
        if road.lane_lines:
            along = (xs[None, :] - road.x) * road.dx + (ys[:, None] - road.y) * road.dy
            dash = np.mod(along, 9.0) < 3.0
            cls[(np.abs(a - road.width_m / 4) < 0.075) & dash] = LINE_WHITE

    cars = scene.cars
    if len(cars):
        reach = cars.length_m / 2 + 0.5
        for i in _rows_overlap(grid, row0, row1, cars.y - reach, cars.y + reach):
            r0, r1, c0, c1 = grid.pixel_box(
                cars.x[i] - reach[i],
                cars.y[i] - reach[i],
                cars.x[i] + reach[i],
                cars.y[i] + reach[i],
            )
            r0, r1 = max(r0, row0), min(r1, row1)
            if r0 >= r1 or c0 >= c1:
                continue
            dx = grid.col_x(c0, c1)[None, :] - cars.x[i]
            dy = grid.row_y(r0, r1)[:, None] - cars.y[i]
            along = dx * cars.dx[i] + dy * cars.dy[i]
            across = -dx * cars.dy[i] + dy * cars.dx[i]
            half_l, half_w = cars.length_m[i] / 2, cars.width_m[i] / 2
            body = (np.abs(along) < half_l) & (np.abs(across) < half_w)
            cabin = (np.abs(along + 0.1 * half_l) < 0.45 * half_l) & (
                np.abs(across) < 0.85 * half_w
            )
            lift = np.where(cabin, CAR_ROOF_M, np.where(body, CAR_BODY_M, 0.0)).astype(np.float32)
            sub = np.s_[r0 - row0 : r1 - row0, c0:c1]
            dsm[sub] = np.where(body, terrain[sub] + lift, dsm[sub])
            cls[sub][body] = CAR
            obj[sub][body] = i

    for b in scene.buildings:
        rr = roofs[b.id - 1]
        rh, rw = rr.z_rel.shape
        r0, r1 = max(rr.row0, row0), min(rr.row0 + rh, row1)
        if r0 >= r1:
            continue
        src = np.s_[r0 - rr.row0 : r1 - rr.row0, :]
        dst = np.s_[r0 - row0 : r1 - row0, rr.col0 : rr.col0 + rw]
        z = rr.z_rel[src]
        inside = np.isfinite(z)
        dsm[dst] = np.where(inside, np.float32(b.ground_z) + z, dsm[dst])
        kind = rr.kind[src]
        c = np.where(kind == KIND_PARAPET, PARAPET, np.where(kind == KIND_SUPER, SUPER, ROOF))
        cls[dst] = np.where(inside, c, cls[dst])
        obj[dst] = np.where(inside, b.id, obj[dst])
        tex[dst] = np.where(inside, rr.tex[src], tex[dst])

    trees = scene.trees
    if len(trees):
        rad = trees.radius_m * 1.25
        for i in _rows_overlap(grid, row0, row1, trees.y - rad, trees.y + rad):
            r0, r1, c0, c1 = grid.pixel_box(
                trees.x[i] - rad[i], trees.y[i] - rad[i], trees.x[i] + rad[i], trees.y[i] + rad[i]
            )
            r0, r1 = max(r0, row0), min(r1, row1)
            if r0 >= r1 or c0 >= c1:
                continue
            dx = grid.col_x(c0, c1)[None, :] - trees.x[i]
            dy = grid.row_y(r0, r1)[:, None] - trees.y[i]
            ang = np.arctan2(dy, dx)
            a3, p3, a5, p5 = trees.lobes[i]
            r_eff = trees.radius_m[i] * (
                1.0 + a3 * np.sin(3 * ang + p3) + a5 * np.sin(5 * ang + p5)
            )
            rho2 = (dx * dx + dy * dy) / (r_eff * r_eff)
            crown = rho2 < 1.0
            # an ellipsoidal crown: steep sides, rounded top
            z = trees.ground_z[i] + trees.height_m[i] * np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
            sub = np.s_[r0 - row0 : r1 - row0, c0:c1]
            higher = crown & (z > dsm[sub] + 0.05)
            dsm[sub] = np.where(higher, z.astype(np.float32), dsm[sub])
            cls[sub][higher] = TREE
            obj[sub][higher] = i
    return Surface(row0, dsm, terrain, cls, obj, tex)
