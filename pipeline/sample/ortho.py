"""Orthophoto colours: materials with texture, Lambert shading from the DSM and cast shadows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sample.grid import Grid
from pipeline.sample.noise import fbm, stream_key, value_noise
from pipeline.sample.render import (
    CAR,
    LINE_WHITE,
    LINE_YELLOW,
    PARAPET,
    ROAD,
    ROOF,
    SUPER,
    TREE,
    Surface,
)
from pipeline.sample.scene import Scene

AMBIENT = 0.38  # share of light in shadow (sky light)
_CAR_COLOURS = np.array(
    [(235, 235, 232), (30, 30, 33), (170, 172, 175), (110, 112, 116),
     (150, 30, 32), (35, 60, 120), (225, 225, 222), (60, 60, 64)], np.float32
)  # fmt: skip


def sun_vector(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector toward the sun (east, north, up)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])


def lambert(dsm_halo: np.ndarray, gsd_m: float, sun: np.ndarray) -> np.ndarray:
    """Direct-light factor (1 on flat ground) from DSM rows with a 1-row halo on each side."""
    dzdr, dzdc = np.gradient(dsm_halo.astype(np.float32), gsd_m)
    dzdr, dzdc = dzdr[1:-1], dzdc[1:-1]
    # normal of z(x, y): (-dz/dx, -dz/dy, 1); rows run south, so dz/dy = -dz/drow
    nx, ny = -dzdc, dzdr
    norm = np.sqrt(nx * nx + ny * ny + 1.0)
    cos_i = (nx * sun[0] + ny * sun[1] + sun[2]) / norm
    return np.clip(cos_i / np.float32(sun[2]), 0.0, 1.6)


@dataclass(frozen=True, slots=True)
class _Strip:
    """Rows ``row0:row1`` of ``grid`` being coloured, and the orthophoto's noise key.

    Every texture is a noise field over these rows drawn from its own stream of the key, so a
    strip's colours do not depend on how the orthophoto is cut into strips.
    """

    grid: Grid
    row0: int
    row1: int
    key: int

    def value(self, cell_m: float, stream: int) -> np.ndarray:
        """Value noise of lattice cell ``cell_m`` (m) from noise stream ``stream``."""
        return value_noise(self.grid, self.row0, self.row1, cell_m, self.key + stream)

    def fbm(self, cell_m: float, stream: int, octaves: int) -> np.ndarray:
        """Fractal noise of base cell ``cell_m`` (m) from noise stream ``stream``."""
        return fbm(self.grid, self.row0, self.row1, cell_m, self.key + stream, octaves=octaves)


def colourise(
    scene: Scene,
    grid: Grid,
    surf: Surface,
    direct: np.ndarray,
    shadow: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """RGB (3, h, w) uint8 of surface rows ``surf.row0:`` of ``grid``.

    ``direct`` is the Lambert factor, ``shadow`` the cast-shadow fraction (0..1).
    """
    strip = _Strip(grid, surf.row0, surf.row0 + surf.dsm.shape[0], stream_key(scene.seed, 100))
    cls, obj = surf.cls, surf.obj
    grain = strip.value(0.35, 3)  # fine grain of ground, asphalt and roofs alike
    rgb = _ground(strip, grain, cls.shape)
    _paint_roads(rgb, strip, cls, grain)
    _paint_buildings(rgb, strip, scene, surf, grain)
    _paint_trees(rgb, strip, cls, obj)
    _paint_cars(rgb, scene, cls, obj)
    _shade(rgb, direct, shadow)
    rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(2.0)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _ground(strip: _Strip, grain: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Unlit RGB (3, h, w) float32 of bare ground: grass / bare soil / paving patches."""
    h, w = shape
    rgb = np.empty((3, h, w), np.float32)
    patch = strip.fbm(12.0, 1, octaves=3)
    paved = strip.value(25.0, 2)
    grass = np.array([86, 112, 56], np.float32)
    soil = np.array([146, 128, 102], np.float32)
    paving = np.array([168, 164, 156], np.float32)
    t = np.clip(patch * 1.6 + 0.5, 0.0, 1.0)
    p = np.clip((paved - 0.35) * 3.0, 0.0, 1.0)
    for k in range(3):
        rgb[k] = ((grass[k] * t + soil[k] * (1 - t)) * (1 - p) + paving[k] * p) * (
            1.0 + 0.12 * grain
        )
    return rgb


def _paint_roads(rgb: np.ndarray, strip: _Strip, cls: np.ndarray, grain: np.ndarray) -> None:
    """Worn asphalt under road pixels, then the yellow and white lines on it."""
    road = (cls == ROAD) | (cls == LINE_YELLOW) | (cls == LINE_WHITE)
    if not road.any():
        return
    wear = 0.92 + 0.1 * strip.fbm(3.0, 4, octaves=2)[road] + 0.05 * grain[road]
    asphalt = np.array([82, 82, 86], np.float32)
    for k in range(3):
        rgb[k][road] = asphalt[k] * wear
    rgb[:, cls == LINE_YELLOW] = np.array([212, 176, 60], np.float32)[:, None]
    rgb[:, cls == LINE_WHITE] = np.array([222, 222, 215], np.float32)[:, None]


def _paint_buildings(
    rgb: np.ndarray, strip: _Strip, scene: Scene, surf: Surface, grain: np.ndarray
) -> None:
    """Roofs in their building's colour (stained, with the roof raster's tile texture),
    parapets lighter, superstructures in their own colour."""
    cls, obj = surf.cls, surf.obj
    building = (cls == ROOF) | (cls == PARAPET) | (cls == SUPER)
    if not building.any():
        return
    # object id 0 is no building: row 0 of the tables
    colours = np.array([(0, 0, 0)] + [b.colour for b in scene.buildings], np.float32)
    supers = np.array([(0, 0, 0)] + [b.super_colour for b in scene.buildings], np.float32)
    stain = 1.0 + 0.08 * strip.fbm(2.0, 5, octaves=3)[building]
    stain += 0.04 * grain[building]
    ids = obj[building]
    c = cls[building]
    base = colours[ids]  # (n, 3)
    roof = base * (surf.tex[building] * stain)[:, None]
    par = c == PARAPET
    roof[par] = np.minimum(base[par] * 1.18 + 12, 240)
    sup = c == SUPER
    roof[sup] = supers[ids[sup]]
    rgb[:, building] = roof.T


def _paint_trees(rgb: np.ndarray, strip: _Strip, cls: np.ndarray, obj: np.ndarray) -> None:
    """Crowns in a green whose shade varies from tree to tree and leaf to leaf."""
    tree = cls == TREE
    if not tree.any():
        return
    leaf = strip.value(0.6, 6)[tree]
    # golden-ratio steps spread consecutive tree ids over the shades
    tint = (0.85 + 0.3 * np.mod(obj[tree] * 0.61803, 1.0)) * (1.0 + 0.35 * leaf)
    green = np.array([50, 78, 36], np.float32)
    rgb[:, tree] = green[:, None] * tint[None, :]


def _paint_cars(rgb: np.ndarray, scene: Scene, cls: np.ndarray, obj: np.ndarray) -> None:
    """Each car in its drawn paint colour."""
    car = cls == CAR
    if car.any():
        rgb[:, car] = _CAR_COLOURS[scene.cars.colour[obj[car]]].T


def _shade(rgb: np.ndarray, direct: np.ndarray, shadow: np.ndarray) -> None:
    """Light ``rgb`` in place: sky light everywhere, direct sun where not cast in shadow."""
    light = AMBIENT + (1.0 - AMBIENT) * direct * (1.0 - shadow)
    sky = np.array([0.92, 0.97, 1.08], np.float32)  # shade is bluish
    for k in range(3):
        tint = 1.0 + (sky[k] - 1.0) * shadow
        rgb[k] *= light * tint
