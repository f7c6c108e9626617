"""Orthophoto colours: materials with texture, Lambert shading from the DSM and cast shadows."""

from __future__ import annotations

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
    row0, row1 = surf.row0, surf.row0 + surf.dsm.shape[0]
    key = stream_key(scene.seed, 100)
    cls, obj = surf.cls, surf.obj
    h, w = cls.shape
    rgb = np.empty((3, h, w), np.float32)

    # ground: grass / bare soil / paving patches, fine grain
    patch = fbm(grid, row0, row1, 12.0, key + 1, octaves=3)
    paved = value_noise(grid, row0, row1, 25.0, key + 2)
    grain = value_noise(grid, row0, row1, 0.35, key + 3)
    grass = np.array([86, 112, 56], np.float32)
    soil = np.array([146, 128, 102], np.float32)
    paving = np.array([168, 164, 156], np.float32)
    t = np.clip(patch * 1.6 + 0.5, 0.0, 1.0)
    p = np.clip((paved - 0.35) * 3.0, 0.0, 1.0)
    for k in range(3):
        rgb[k] = ((grass[k] * t + soil[k] * (1 - t)) * (1 - p) + paving[k] * p) * (
            1.0 + 0.12 * grain
        )

    road = (cls == ROAD) | (cls == LINE_YELLOW) | (cls == LINE_WHITE)
    if road.any():
        wear = (
            0.92 + 0.1 * fbm(grid, row0, row1, 3.0, key + 4, octaves=2)[road] + 0.05 * grain[road]
        )
        asphalt = np.array([82, 82, 86], np.float32)
        for k in range(3):
            rgb[k][road] = asphalt[k] * wear
        rgb[:, cls == LINE_YELLOW] = np.array([212, 176, 60], np.float32)[:, None]
        rgb[:, cls == LINE_WHITE] = np.array([222, 222, 215], np.float32)[:, None]

    building = (cls == ROOF) | (cls == PARAPET) | (cls == SUPER)
    if building.any():
        colours = np.array([(0, 0, 0)] + [b.colour for b in scene.buildings], np.float32)
        supers = np.array([(0, 0, 0)] + [b.super_colour for b in scene.buildings], np.float32)
        stain = 1.0 + 0.08 * fbm(grid, row0, row1, 2.0, key + 5, octaves=3)[building]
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

    tree = cls == TREE
    if tree.any():
        leaf = value_noise(grid, row0, row1, 0.6, key + 6)[tree]
        tint = (0.85 + 0.3 * np.mod(obj[tree] * 0.61803, 1.0)) * (1.0 + 0.35 * leaf)
        green = np.array([50, 78, 36], np.float32)
        rgb[:, tree] = green[:, None] * tint[None, :]

    car = cls == CAR
    if car.any():
        rgb[:, car] = _CAR_COLOURS[scene.cars.colour[obj[car]]].T

    light = AMBIENT + (1.0 - AMBIENT) * direct * (1.0 - shadow)
    sky = np.array([0.92, 0.97, 1.08], np.float32)  # shade is bluish
    for k in range(3):
        tint = 1.0 + (sky[k] - 1.0) * shadow
        rgb[k] *= light * tint
    rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(2.0)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
