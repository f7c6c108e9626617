"""The whole synthetic site as vectors (CRS metres), independent of the pixel size."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.sample.buildings import Footprint, place_footprints
from pipeline.sample.layout import (
    Cars,
    Coverage,
    Road,
    Trees,
    extent_box_of,
    make_cars,
    make_coverage,
    make_roads,
    make_trees,
)
from pipeline.sample.roofs import Roof, make_roof
from pipeline.sample.terrain import Terrain, make_terrain

# building density: 30-150 per 400 m x 400 m survey; aim inside with margin
DENSITY_PER_M2 = (45.0 / 160_000.0, 130.0 / 160_000.0)

# named random streams, one per concern (adding draws to one leaves the others unchanged)
STREAMS = ("terrain", "layout", "buildings", "roofs", "trees", "cars", "records", "colours", "sun")


@dataclass(frozen=True)
class Building:
    """A building of the site: id (1-based), footprint, roof and ground_z (m)."""

    id: int
    footprint: Footprint
    roof: Roof
    ground_z: float
    colour: tuple[float, float, float]
    super_colour: tuple[float, float, float]


@dataclass(frozen=True)
class Scene:
    """Everything in a sample survey, in CRS metres; rendering only adds pixels."""

    seed: int
    xmin: float
    ymin: float
    extent_m: float
    terrain: Terrain
    coverage: Coverage
    roads: tuple[Road, ...]
    buildings: tuple[Building, ...]
    trees: Trees
    cars: Cars
    sun_azimuth_deg: float
    sun_elevation_deg: float


def streams(seed: int) -> dict[str, np.random.Generator]:
    """One ``Generator(PCG64)`` per named stream, spawned from ``seed``."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {
        name: np.random.Generator(np.random.PCG64(ss))
        for name, ss in zip(STREAMS, children, strict=True)
    }


# roof palettes (sRGB 0-255): tiles, slate, metal (blue/green/red), concrete, green paint
_PITCHED = [(150, 72, 52), (120, 60, 45), (70, 72, 78), (92, 88, 84), (60, 95, 130), (168, 98, 70)]
_METAL = [(62, 104, 150), (70, 130, 110), (170, 170, 172), (150, 60, 55), (210, 210, 205)]
_FLAT = [(165, 165, 160), (140, 140, 138), (96, 140, 104), (185, 180, 170), (120, 118, 112)]


def _roof_colour(roof_type: str, rng: np.random.Generator) -> tuple[float, float, float]:
    palette = {"gable": _PITCHED, "hip": _PITCHED, "shed": _METAL}.get(roof_type, _FLAT)
    base = np.array(palette[int(rng.integers(0, len(palette)))], float)
    base *= rng.uniform(0.85, 1.12)
    base += rng.normal(0.0, 6.0, 3)
    return tuple(float(c) for c in np.clip(base, 20, 235))


def make_scene(seed: int, xmin: float, ymin: float, extent_m: float) -> Scene:
    """Draw a site of ``extent_m`` x ``extent_m`` with lower-left corner ``(xmin, ymin)`` (m)."""
    rng = streams(seed)
    xc, yc = xmin + extent_m / 2, ymin + extent_m / 2
    terrain = make_terrain(rng["terrain"], xc, yc, extent_m)
    coverage = make_coverage(rng["layout"], xmin, ymin, extent_m)
    roads, grid_theta = make_roads(rng["layout"], xmin, ymin, extent_m)
    ext_box = extent_box_of(xmin, ymin, extent_m)
    blocked = shapely.union_all([r.polygon(ext_box, 2.0) for r in roads])
    site = coverage.polygon.buffer(-3.0, join_style="mitre")
    area = extent_m * extent_m
    n_target = max(1, int(round(rng["buildings"].uniform(*DENSITY_PER_M2) * area)))
    orientations = np.array([grid_theta, grid_theta + np.pi / 2])
    road_xy = np.array([[r.x, r.y] for r in roads])
    road_n = np.array([[-r.dy, r.dx] for r in roads])
    road_theta = np.array([r.theta for r in roads])

    def orientation_at(x: float, y: float) -> float:
        dist = np.abs(((np.array([x, y]) - road_xy) * road_n).sum(axis=1))
        return float(road_theta[int(np.argmin(dist))])

    footprints = place_footprints(
        rng["buildings"], n_target, site, blocked, orientations, orientation_at, 80 * n_target
    )
    centroids = np.array([fp.polygon.centroid.coords[0] for fp in footprints]).reshape(-1, 2)
    ground = terrain.elevation(centroids[:, 0], centroids[:, 1])
    buildings = []
    for i, fp in enumerate(footprints):
        roof = make_roof(fp, rng["roofs"])
        colour = _roof_colour(roof.roof_type, rng["colours"])
        sup = tuple(
            float(c) for c in rng["colours"].uniform(150, 215) + rng["colours"].normal(0, 5, 3)
        )
        buildings.append(Building(i + 1, fp, roof, float(ground[i]), colour, sup))
    polys = [fp.polygon for fp in footprints]
    trees = make_trees(rng["trees"], terrain, roads, polys, coverage.polygon, ext_box)
    cars = make_cars(rng["cars"], roads, ext_box)
    return Scene(
        seed=seed,
        xmin=xmin,
        ymin=ymin,
        extent_m=extent_m,
        terrain=terrain,
        coverage=coverage,
        roads=tuple(roads),
        buildings=tuple(buildings),
        trees=trees,
        cars=cars,
        sun_azimuth_deg=float(rng["sun"].uniform(130.0, 230.0)),
        sun_elevation_deg=float(rng["sun"].uniform(38.0, 62.0)),
    )
