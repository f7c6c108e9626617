"""Roof shapes of a building and their rasterisation (true roof surface above ground).

Each wing (rectangle of the footprint) carries a roof part: ``flat``, ``gable`` (ridge along
the wing's long side), ``hip`` (equal slopes from every eave) or ``shed`` (one plane across the
whole building). Heights are metres above the building's ground_z. The roof surface of a pixel
is the highest part covering its centre, so wings of an L meet in valleys as real roofs do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.sample.buildings import Footprint, Rect
from pipeline.sample.grid import Grid

ROOF_TYPES = ("flat", "gable", "hip", "shed", "multi-level")
_ROOF_P = (0.28, 0.24, 0.18, 0.12, 0.18)
STOREY_M = 3.0

# roof raster kinds
KIND_ROOF = 1
KIND_PARAPET = 2
KIND_SUPER = 3


@dataclass(frozen=True, slots=True)
class RoofPart:
    """Roof over one wing: kind, eave and ridge heights (m above ground_z)."""

    rect: Rect
    kind: str  # flat | gable | hip | shed
    eave: float
    ridge: float
    along_u: bool  # gable ridge direction
    shed_v0: float  # shed plane: eave at v = shed_v0, ridge at v = shed_v1
    shed_v1: float


@dataclass(frozen=True, slots=True)
class Box:
    """A chimney or rooftop unit: local rectangle and top height (m above ground_z)."""

    rect: Rect
    top: float


@dataclass(frozen=True)
class Roof:
    """The roof of one building."""

    roof_type: str
    parts: tuple[RoofPart, ...]
    parapet_h: float
    parapet_w: float
    boxes: tuple[Box, ...]
    storeys: int
    eave_height: float
    ridge_height: float


@dataclass(frozen=True)
class RoofRaster:
    """A building's true roof on a grid window: rows/cols of the top-left pixel and arrays.

    ``z_rel`` is the roof height above ground_z (m, float32, NaN outside the footprint),
    ``kind`` the surface kind (0 outside, ``KIND_*``), ``tex`` a tile/rib modulation (about 1).
    """

    row0: int
    col0: int
    z_rel: np.ndarray
    kind: np.ndarray
    tex: np.ndarray


def _storeys(rng: np.random.Generator, pitched: bool) -> int:
    if pitched:
        return int(rng.choice([1, 2, 3, 4], p=[0.3, 0.4, 0.2, 0.1]))
    return int(rng.choice(np.arange(1, 10), p=[0.12, 0.2, 0.2, 0.16, 0.12, 0.08, 0.05, 0.04, 0.03]))


def _eave(storeys: int, rng: np.random.Generator) -> float:
    return storeys * STOREY_M + float(rng.uniform(0.2, 0.9))


def _split_rects(r: Rect, n: int, rng: np.random.Generator) -> tuple[Rect, ...]:
    cuts = np.sort(rng.uniform(0.3, 0.7, n - 1)) if n == 2 else np.array([0.33, 0.66])
    cuts = cuts + rng.uniform(-0.05, 0.05, cuts.size)
    edges = np.concatenate([[r.u0], r.u0 + cuts * r.length, [r.u1]])
    return tuple(Rect(edges[i], edges[i + 1], r.v0, r.v1) for i in range(n))


def _slope(p: RoofPart) -> float:
    """Rise per metre of a pitched part (m/m)."""
    r = p.rect
    if p.kind == "shed":
        run = abs(p.shed_v1 - p.shed_v0)
    elif p.kind == "gable":
        run = (r.width if p.along_u else r.length) / 2
    else:
        run = min(r.length, r.width) / 2
    return max((p.ridge - p.eave) / max(run, 1e-6), 1e-6)


def part_height(p: RoofPart, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Roof height (m above ground_z) of part ``p`` at frame coordinates ``u, v`` (m)."""
    r = p.rect
    if p.kind == "flat":
        return np.full(np.broadcast(u, v).shape, p.eave)
    if p.kind == "shed":
        t = np.clip((v - p.shed_v0) / (p.shed_v1 - p.shed_v0), 0.0, 1.0)
        return p.eave + (p.ridge - p.eave) * t
    du = r.length / 2 - np.abs(u - (r.u0 + r.u1) / 2)
    dv = r.width / 2 - np.abs(v - (r.v0 + r.v1) / 2)
    if p.kind == "gable":
        half = (r.width if p.along_u else r.length) / 2
        d = dv if p.along_u else du
        return p.eave + (p.ridge - p.eave) * np.clip(d / half, 0.0, 1.0)
    # hip: equal slope from every eave, capped by the ridge
    half = min(r.length, r.width) / 2
    slope = (p.ridge - p.eave) / half
    return np.minimum(p.eave + slope * np.clip(np.minimum(du, dv), 0.0, None), p.ridge)


@dataclass(frozen=True, slots=True)
class _Parts:
    """The drawn roof parts of a building with its storey count and parapet (m)."""

    parts: list[RoofPart]
    storeys: int
    parapet_h: float = 0.0
    parapet_w: float = 0.0


def make_roof(fp: Footprint, rng: np.random.Generator) -> Roof:
    """Draw a roof for a footprint: type, heights (3-30 m), parapet, chimneys and units."""
    roof_type = str(rng.choice(ROOF_TYPES, p=_ROOF_P))
    rects = fp.rects
    storeys = _storeys(rng, roof_type in ("gable", "hip", "shed"))
    eave = _eave(storeys, rng)
    # the building's extent across the frame (m); taken here so that a footprint without
    # wings fails before any part is drawn
    v_extent = (min(r.v0 for r in rects), max(r.v1 for r in rects))
    if roof_type == "flat":
        drawn = _flat_parts(rects, storeys, eave, rng)
    elif roof_type in ("gable", "hip"):
        drawn = _Parts(_pitched_parts(rects, roof_type, eave, rng), storeys)
    elif roof_type == "shed":
        drawn = _Parts(_shed_parts(rects, v_extent, eave, rng), storeys)
    else:
        drawn = _multi_level_parts(rects, storeys, rng)
    parts = drawn.parts
    boxes = _superstructures(parts, roof_type, rng)
    eave_height = float(min(p.eave for p in parts))
    # a parapet stands above the flat roof's surface
    ridge_height = float(max(p.ridge for p in parts)) + (
        drawn.parapet_h if roof_type == "flat" else 0.0
    )
    return Roof(
        roof_type,
        tuple(parts),
        drawn.parapet_h,
        drawn.parapet_w,
        tuple(boxes),
        drawn.storeys,
        eave_height,
        ridge_height,
    )


def _flat_parts(
    rects: tuple[Rect, ...], storeys: int, eave: float, rng: np.random.Generator
) -> _Parts:
    """Every wing flat at the eave, behind a parapet of 0.4-1.1 m height, 0.25-0.4 m width."""
    parts = [RoofPart(r, "flat", eave, eave, True, 0.0, 1.0) for r in rects]
    parapet_h = float(rng.uniform(0.4, 1.1))
    parapet_w = float(rng.uniform(0.25, 0.4))
    return _Parts(parts, storeys, parapet_h, parapet_w)


def _pitched_parts(
    rects: tuple[Rect, ...], roof_type: str, eave: float, rng: np.random.Generator
) -> list[RoofPart]:
    """Gable or hip parts of one pitch (20-40 degrees) over every wing."""
    pitch = np.tan(np.radians(rng.uniform(20.0, 40.0)))
    parts: list[RoofPart] = []
    for r in rects:
        along_u = r.length >= r.width  # the ridge runs along the wing's long side
        half = (r.width if along_u else r.length) / 2
        if roof_type == "hip":
            half = min(r.length, r.width) / 2
        parts.append(RoofPart(r, roof_type, eave, eave + pitch * half, along_u, 0.0, 1.0))
    return parts


def _shed_parts(
    rects: tuple[Rect, ...],
    v_extent: tuple[float, float],
    eave: float,
    rng: np.random.Generator,
) -> list[RoofPart]:
    """One plane of 6-15 degrees across the whole building's ``v_extent`` (m), rising to
    either side."""
    v_all0, v_all1 = v_extent
    rise = np.tan(np.radians(rng.uniform(6.0, 15.0))) * (v_all1 - v_all0)
    flip = rng.random() < 0.5
    s0, s1 = (v_all1, v_all0) if flip else (v_all0, v_all1)
    return [RoofPart(r, "shed", eave, eave + rise, True, s0, s1) for r in rects]


def _multi_level_parts(rects: tuple[Rect, ...], storeys: int, rng: np.random.Generator) -> _Parts:
    """2-3 flat levels of different storey counts over the wings (a single wing is cut in
    2-3 first); the storey count becomes the highest level's."""
    if len(rects) == 1:
        rects = _split_rects(rects[0], int(rng.integers(2, 4)), rng)
    n_levels = min(len(rects), int(rng.integers(2, 4)))
    base = min(max(1, storeys - 1), 6)
    offsets = rng.choice(np.arange(1, 5), size=n_levels - 1, replace=False)
    levels = [base] + [min(base + int(o), 10) for o in offsets]
    # every level on at least one wing, the other wings on random levels
    assign = np.concatenate([np.arange(n_levels), rng.integers(0, n_levels, len(rects))])
    assign = rng.permutation(assign[: len(rects)])
    parts = []
    for r, a in zip(rects, assign, strict=True):
        z = levels[a] * STOREY_M + 0.5
        parts.append(RoofPart(r, "flat", z, z, True, 0.0, 1.0))
    return _Parts(parts, max(levels))


def _superstructures(parts: list[RoofPart], roof_type: str, rng: np.random.Generator) -> list[Box]:
    """Chimneys on pitched roofs, rooftop units / stair houses on flat ones."""
    boxes: list[Box] = []
    flat = roof_type in ("flat", "multi-level")
    if rng.random() > (0.6 if flat else 0.4):
        return boxes
    n = int(rng.integers(1, 4 if flat else 3))
    for _ in range(n):
        p = parts[int(rng.integers(0, len(parts)))]
        r = p.rect
        size = rng.uniform(1.0, 3.2, 2) if flat else rng.uniform(0.5, 0.9, 2)
        margin = 0.8
        if r.length < size[0] + 2 * margin or r.width < size[1] + 2 * margin:
            continue
        cu = rng.uniform(r.u0 + margin + size[0] / 2, r.u1 - margin - size[0] / 2)
        cv = rng.uniform(r.v0 + margin + size[1] / 2, r.v1 - margin - size[1] / 2)
        base = float(part_height(p, np.array(cu), np.array(cv)))
        top = base + float(rng.uniform(1.0, 2.2) if flat else rng.uniform(0.8, 1.5))
        rect = Rect(cu - size[0] / 2, cu + size[0] / 2, cv - size[1] / 2, cv + size[1] / 2)
        boxes.append(Box(rect, top))
    return boxes


def rasterise_roof(fp: Footprint, roof: Roof, grid: Grid) -> RoofRaster:
    """The true roof of one building on ``grid`` (pixel centre inside a wing = roof pixel).

    Returns
    -------
    RoofRaster
        Arrays over the footprint's bounding box (clipped to the grid).
    """
    row0, row1, col0, col1 = grid.pixel_box(*fp.polygon.bounds)
    xs = grid.col_x(col0, col1) - fp.cx
    ys = grid.row_y(row0, row1) - fp.cy
    c, s = np.cos(fp.theta), np.sin(fp.theta)
    u = xs[None, :] * c + ys[:, None] * s
    v = -xs[None, :] * s + ys[:, None] * c
    shape = u.shape
    z = np.full(shape, -np.inf)
    eave_dist = np.zeros(shape)
    pitched = np.zeros(shape, bool)
    for p in roof.parts:
        r = p.rect
        inside = (u >= r.u0) & (u < r.u1) & (v >= r.v0) & (v < r.v1)
        zp = part_height(p, u, v)
        win = inside & (zp > z)
        z = np.where(win, zp, z)
        if p.kind != "flat":
            eave_dist = np.where(win, (zp - p.eave) / _slope(p), eave_dist)
            pitched |= win
    mask = np.isfinite(z)
    kind = np.where(mask, KIND_ROOF, 0).astype(np.uint8)
    if roof.parapet_h > 0:
        k = max(1, int(round(roof.parapet_w / grid.gsd_m)))
        inner = ndimage.binary_erosion(mask, structure=np.ones((3, 3), bool), iterations=k)
        ring = mask & ~inner
        z = np.where(ring, z + roof.parapet_h, z)
        kind[ring] = KIND_PARAPET
    for b in roof.boxes:
        r = b.rect
        inside = mask & (u >= r.u0) & (u < r.u1) & (v >= r.v0) & (v < r.v1) & (z < b.top)
        z = np.where(inside, b.top, z)
        kind[inside] = KIND_SUPER
    period = 0.45 if roof.roof_type != "shed" else 0.35
    tex = np.ones(shape, np.float32)
    if grid.gsd_m <= period / 3:  # stripes only where the grid resolves them
        stripes = 1.0 + 0.07 * np.sin(2 * np.pi * eave_dist / period)
        tex = np.where(pitched & (kind == KIND_ROOF), stripes, 1.0).astype(np.float32)
    z_rel = np.where(mask, z, np.nan).astype(np.float32)
    return RoofRaster(row0, col0, z_rel, kind, tex)
