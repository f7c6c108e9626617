"""Render the scene's surfaces on rows of a grid: true DSM, terrain, surface class, object id."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.sample.grid import Grid
from pipeline.sample.layout import CAR_BODY_M, CAR_ROOF_M, Cars, Road, Trees
from pipeline.sample.roofs import KIND_PARAPET, KIND_SUPER, RoofRaster
from pipeline.sample.scene import Building, Scene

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


def _bare_ground(terrain: np.ndarray, row0: int, shape: tuple[int, int]) -> Surface:
    """Rows from ``row0`` of ``shape`` (rows, cols) that are bare earth only: dsm = terrain,
    class GROUND, object 0, no roof texture."""
    return Surface(
        row0,
        terrain.copy(),
        terrain,
        np.zeros(shape, np.uint8),
        np.zeros(shape, np.int32),
        np.ones(shape, np.float32),
    )


def _rows_overlap(
    grid: Grid, row0: int, row1: int, ymin: np.ndarray, ymax: np.ndarray
) -> np.ndarray:
    top = grid.y0 - row0 * grid.gsd_m
    bottom = grid.y0 - row1 * grid.gsd_m
    return np.flatnonzero((ymax > bottom) & (ymin < top))


@dataclass(frozen=True, slots=True)
class _Window:
    """The pixels near one small object (a car, a tree) inside the rendered rows.

    ``sub`` indexes the :class:`Surface` arrays; ``dx`` (1, w) and ``dy`` (h, 1) are the
    offsets east and north of the pixel centres from the object's centre, metres.
    """

    sub: tuple[slice, slice]
    dx: np.ndarray
    dy: np.ndarray


def _object_windows(
    grid: Grid, row0: int, row1: int, x: np.ndarray, y: np.ndarray, reach: np.ndarray
) -> Iterator[tuple[int, _Window]]:
    """Index and window of every object centred at ``(x, y)`` (CRS m) whose square of
    half-side ``reach`` (m) covers pixels of rows ``row0:row1``."""
    for i in _rows_overlap(grid, row0, row1, y - reach, y + reach):
        r0, r1, c0, c1 = grid.pixel_box(
            x[i] - reach[i], y[i] - reach[i], x[i] + reach[i], y[i] + reach[i]
        )
        r0, r1 = max(r0, row0), min(r1, row1)
        if r0 >= r1 or c0 >= c1:
            continue
        dx = grid.col_x(c0, c1)[None, :] - x[i]
        dy = grid.row_y(r0, r1)[:, None] - y[i]
        yield i, _Window(np.s_[r0 - row0 : r1 - row0, c0:c1], dx, dy)


def _paint_road(cls: np.ndarray, road: Road, xs: np.ndarray, ys: np.ndarray) -> None:
    """Class the asphalt of ``road`` and its painted lines on pixel centres ``xs``, ``ys`` (m)."""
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


def _car_shape(cars: Cars, i: int, win: _Window) -> tuple[np.ndarray, np.ndarray]:
    """Car ``i``'s body mask on ``win`` and its height above the terrain (m, float32):
    the cabin at roof height, the rest of the body at bonnet height."""
    along = win.dx * cars.dx[i] + win.dy * cars.dy[i]
    across = -win.dx * cars.dy[i] + win.dy * cars.dx[i]
    half_l, half_w = cars.length_m[i] / 2, cars.width_m[i] / 2
    body = (np.abs(along) < half_l) & (np.abs(across) < half_w)
    # the cabin sits a little behind the middle and is narrower than the body
    cabin = (np.abs(along + 0.1 * half_l) < 0.45 * half_l) & (np.abs(across) < 0.85 * half_w)
    lift = np.where(cabin, CAR_ROOF_M, np.where(body, CAR_BODY_M, 0.0)).astype(np.float32)
    return body, lift


def _draw_cars(surf: Surface, cars: Cars, grid: Grid, row1: int) -> None:
    """Stand the cars on the terrain (they cover roads and ground, not what is drawn later)."""
    if not len(cars):
        return
    reach = cars.length_m / 2 + 0.5
    for i, win in _object_windows(grid, surf.row0, row1, cars.x, cars.y, reach):
        body, lift = _car_shape(cars, i, win)
        sub = win.sub
        surf.dsm[sub] = np.where(body, surf.terrain[sub] + lift, surf.dsm[sub])
        surf.cls[sub][body] = CAR
        surf.obj[sub][body] = i


def _roof_classes(kind: np.ndarray) -> np.ndarray:
    """Surface class of each roof pixel from its roof raster kind."""
    return np.where(kind == KIND_PARAPET, PARAPET, np.where(kind == KIND_SUPER, SUPER, ROOF))


def _paste_roof(surf: Surface, b: Building, rr: RoofRaster, row1: int) -> None:
    """Copy building ``b``'s roof raster over the rows it shares with ``surf``; the roof
    replaces whatever was below it, cars included."""
    rh, rw = rr.z_rel.shape
    r0, r1 = max(rr.row0, surf.row0), min(rr.row0 + rh, row1)
    if r0 >= r1:
        return
    src = np.s_[r0 - rr.row0 : r1 - rr.row0, :]
    dst = np.s_[r0 - surf.row0 : r1 - surf.row0, rr.col0 : rr.col0 + rw]
    z = rr.z_rel[src]
    inside = np.isfinite(z)  # NaN outside the footprint
    surf.dsm[dst] = np.where(inside, np.float32(b.ground_z) + z, surf.dsm[dst])
    surf.cls[dst] = np.where(inside, _roof_classes(rr.kind[src]), surf.cls[dst])
    surf.obj[dst] = np.where(inside, b.id, surf.obj[dst])
    surf.tex[dst] = np.where(inside, rr.tex[src], surf.tex[dst])


def _tree_crown(trees: Trees, i: int, win: _Window) -> tuple[np.ndarray, np.ndarray]:
    """Tree ``i``'s crown mask on ``win`` and the crown's top z (m, float64)."""
    ang = np.arctan2(win.dy, win.dx)
    a3, p3, a5, p5 = trees.lobes[i]
    # a lobed outline: the radius wobbles with 3 and 5 bumps around the trunk
    r_eff = trees.radius_m[i] * (1.0 + a3 * np.sin(3 * ang + p3) + a5 * np.sin(5 * ang + p5))
    rho2 = (win.dx * win.dx + win.dy * win.dy) / (r_eff * r_eff)
    crown = rho2 < 1.0
    # an ellipsoidal crown: steep sides, rounded top
    z = trees.ground_z[i] + trees.height_m[i] * np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
    return crown, z


def _draw_trees(surf: Surface, trees: Trees, grid: Grid, row1: int) -> None:
    """Grow the tree crowns; a crown shows only where it rises 5 cm above what is drawn."""
    if not len(trees):
        return
    rad = trees.radius_m * 1.25  # the lobes reach past the nominal radius
    for i, win in _object_windows(grid, surf.row0, row1, trees.x, trees.y, rad):
        crown, z = _tree_crown(trees, i, win)
        sub = win.sub
        higher = crown & (z > surf.dsm[sub] + 0.05)
        surf.dsm[sub] = np.where(higher, z.astype(np.float32), surf.dsm[sub])
        surf.cls[sub][higher] = TREE
        surf.obj[sub][higher] = i


def render_rows(
    scene: Scene, grid: Grid, row0: int, row1: int, roofs: Sequence[RoofRaster]
) -> Surface:
    """Render rows ``row0:row1`` (all columns) of ``grid``, in the scene's CRS metres.

    ``roofs[i]`` is building ``i + 1``'s roof rasterised on this grid. Layers are drawn in
    order, each over the last: ground, road paint, cars, roofs, then trees where a crown is
    higher than what is below it.
    """
    xs = grid.col_x(0, grid.width)
    ys = grid.row_y(row0, row1)
    surf = _bare_ground(scene.terrain.grid(xs, ys), row0, (row1 - row0, grid.width))
    for road in scene.roads:
        _paint_road(surf.cls, road, xs, ys)
    _draw_cars(surf, scene.cars, grid, row1)
    for b in scene.buildings:
        _paste_roof(surf, b, roofs[b.id - 1], row1)
    _draw_trees(surf, scene.trees, grid, row1)
    return surf
