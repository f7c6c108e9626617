"""Stage ``heights``: every building's ground, roof percentiles, height, roof shape and quality.

Per tile (one dask task each) the buildings whose representative point lies in the tile's core
are measured over a window of the DSM/DTM reaching :meth:`HeightsParams.required_overlap_m`
beyond them (so results do not depend on the tiling); every other building in that window is
passed as a neighbour whose pixels never count as ground. When the survey is a point cloud
(``roof_source: auto`` and the cloud has roof-class points, or ``points``) the roof
percentiles come from the roof points inside each footprint, streamed from the LAS/LAZ files
near the tile (:mod:`pipeline.heights.points`). A last task joins the per-tile tables
to the ``buildings`` layer (role ``buildings``) and checks the unmeasurable fraction.
Heights are metres; elevations (``*_z*``) are absolute in the survey's vertical datum.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import rasterio
import shapely
from rasterio.windows import from_bounds

from pipeline.config import Workflow
from pipeline.constants import WORK_DIR
from pipeline.errors import UserInputError
from pipeline.grid import Tile, WorkingGrid, make_tiles
from pipeline.heights import (
    COLUMNS,
    HeightsParams,
    check_unmeasurable,
    measure_buildings,
    summarise,
)
from pipeline.heights.points import roof_point_stats
from pipeline.heights.zonal import ZonalStats
from pipeline.io.atomic import write_bytes_atomic
from pipeline.io.vector import read_layer, write_gpkg
from pipeline.pointcloud import PointCloudSurvey
from pipeline.pointcloud.query import iter_points_in_bbox
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec
from pipeline.types import BBox

BUILDINGS_LAYER = "buildings"
OUTPUT = "stages/heights/buildings.gpkg"


def _window_of(bounds: BBox, grid: WorkingGrid) -> rasterio.windows.Window:
    win = from_bounds(*bounds, transform=grid.transform).round_offsets().round_lengths()
    return win.intersection(rasterio.windows.Window(0, 0, grid.width, grid.height))


def _read(path: str | None, window: rasterio.windows.Window) -> np.ndarray | None:
    if path is None:
        return None
    with rasterio.open(path) as src:
        return src.read(1, window=window)


def use_roof_points(hp: HeightsParams, survey: PointCloudSurvey | None) -> bool:
    """Whether roof percentiles come from the cloud's points (see ``roof_source``).

    Raises
    ------
    UserInputError
        ``roof_source: points`` without a point-cloud survey.
    """
    if hp.roof_source == "dsm":
        return False
    if survey is None:
        if hp.roof_source == "points":
            raise UserInputError(
                "stages.heights.roof_source is 'points' but the survey has no point cloud; "
                "use 'auto' or 'dsm', or give `point_clouds` (LAS/LAZ)",
                field="stages.heights.roof_source",
            )
        return False
    classes = hp.roof_point_classes
    return hp.roof_source == "points" or not classes or survey.has_class(classes)


def _roof_points(own: Any, survey: PointCloudSurvey, hp: HeightsParams, crs: str) -> ZonalStats:
    """Roof-point statistics of the tile's own buildings, streaming only files near them."""
    pad = hp.roof_point_vertex_radius_m + 1.0
    x0, y0, x1, y1 = own.total_bounds
    chunks = iter_points_in_bbox(survey, (x0 - pad, y0 - pad, x1 + pad, y1 + pad), crs=crs)
    return roof_point_stats(
        own.geometry.values,
        chunks,
        classes=hp.roof_point_classes,
        vertex_radius_m=hp.roof_point_vertex_radius_m,
        percentiles=sorted({50.0, 70.0, 90.0, float(hp.height_percentile)}),
    )


def heights_tile(
    *,
    buildings: str,
    core_bounds: BBox,
    grid: Mapping[str, Any],
    rasters: Mapping[str, str | None],
    params: Mapping[str, Any],
    out_path: str,
    point_cloud: PointCloudSurvey | None = None,
) -> dict[str, Any]:
    """Task: measure the buildings of one tile; writes their rows as JSON.

    With ``point_cloud`` (a survey whose roof percentiles come from points, see
    :func:`use_roof_points`) the roof statistics are taken over the cloud's roof points.
    """
    wg = WorkingGrid.from_dict(dict(grid))
    hp = HeightsParams.model_validate(dict(params))
    margin = hp.required_overlap_m(wg.resolution_m)
    left, bottom, right, top = core_bounds
    near = read_layer(buildings, BUILDINGS_LAYER, bbox=core_bounds)
    rep = shapely.point_on_surface(near.geometry.values)
    x, y = shapely.get_x(rep), shapely.get_y(rep)
    # Half-open core: a point on a shared edge belongs to exactly one tile.
    own = near[(x >= left) & (x < right) & (y > bottom) & (y <= top)]
    rows: list[dict[str, Any]] = []
    if len(own):
        bx0, by0, bx1, by1 = own.total_bounds
        box = (bx0 - margin, by0 - margin, bx1 + margin, by1 + margin)
        window = _window_of(box, wg)
        around = read_layer(buildings, BUILDINGS_LAYER, bbox=box)
        others = around[~around["id"].isin(own["id"])]
        interp = _read(rasters.get("dtm_interpolated"), window)
        own = own.reset_index(drop=True)
        pts = None if point_cloud is None else _roof_points(own, point_cloud, hp, wg.crs)
        table = measure_buildings(
            own,
            _read(rasters["dsm"], window),
            _read(rasters["dtm"], window),
            rasterio.windows.transform(window, wg.transform),
            params=hp,
            ground_interpolated=None if interp is None else interp == 1,
            other_footprints=others.geometry.values if len(others) else None,
            roof_points=pts,
        )
        rows = json.loads(table.to_json(orient="records"))
    text = json.dumps(rows, sort_keys=True, separators=(",", ":"))
    write_bytes_atomic(out_path, text.encode())
    return {"buildings": len(rows)}


def heights_join(
    *,
    buildings: str,
    tables: list[str],
    params: Mapping[str, Any],
    out_path: str,
) -> dict[str, Any]:
    """Task: join the per-tile tables to the buildings layer; check what could be measured."""
    frame = read_layer(buildings, BUILDINGS_LAYER)
    rows = [row for t in tables for row in json.loads(Path(t).read_text())]
    # the columns named: a survey without buildings has no rows to name them
    table = pd.DataFrame(rows, columns=list(COLUMNS))
    if len(frame) != len(table) or set(frame["id"]) != set(table["id"]):
        raise RuntimeError(
            f"tiles measured {len(table)} buildings of {len(frame)}: the tile assignment lost "
            "or duplicated some"
        )
    check_unmeasurable(table, HeightsParams.model_validate(dict(params)), source=buildings)
    keep = [c for c in frame.columns if c == "id" or c not in table.columns]
    merged = frame[keep].merge(table, on="id", how="left", validate="one_to_one")
    merged = merged.sort_values("id").reset_index(drop=True)
    write_gpkg({BUILDINGS_LAYER: merged.set_geometry("geometry")}, out_path)
    return {"summary": summarise(table)}


@dataclass(frozen=True)
class _Sources:
    """What the tile tasks read: the buildings layer, the elevation rasters and, when the roof
    percentiles come from points (:func:`use_roof_points`), the point-cloud survey."""

    buildings: Path
    #: ``dsm``, ``dtm`` and ``dtm_interpolated`` -> absolute path; None where the run has none.
    rasters: dict[str, str | None]
    point_cloud: PointCloudSurvey | None
    #: The buildings layer, the rasters the run has and the point-cloud files: their content
    #: keys a tile task's cache.
    files: tuple[Path, ...]

    @classmethod
    def of(cls, ctx: StageContext) -> _Sources:
        buildings = ctx.path("buildings")
        rasters = {
            role: str(ctx.path(role)) if role in ctx.artifacts else None
            for role in ("dsm", "dtm", "dtm_interpolated")
        }
        hp = ctx.workflow.stages.heights
        survey = ctx.survey.point_cloud if use_roof_points(hp, ctx.survey.point_cloud) else None
        files = (buildings, *(Path(p) for p in rasters.values() if p))
        if survey is not None:
            files = (*files, *(Path(f.path) for f in survey.files))
        return cls(buildings=buildings, rasters=rasters, point_cloud=survey, files=files)


def _tile_table(tile: Tile) -> str:
    """Where a tile task writes its buildings' rows (JSON), relative to the run folder."""
    return f"{WORK_DIR}/heights/{tile.id}.json"


def _tile_task(
    ctx: StageContext,
    sources: _Sources,
    tile: Tile,
    table: str,
    params: dict[str, Any],
) -> TaskSpec:
    """Measure the buildings whose representative point lies in the tile's core
    (:func:`heights_tile`)."""
    grid = ctx.survey.grid
    return TaskSpec(
        name=f"tile-{tile.id}",
        func=heights_tile,
        kwargs={
            "buildings": str(sources.buildings),
            "core_bounds": tile.core_bounds(grid),
            "grid": grid.to_dict(),
            "rasters": sources.rasters,
            "params": params,
            "out_path": str(ctx.out_dir / table),
            "point_cloud": sources.point_cloud,
        },
        outputs=(table,),
        inputs=sources.files,
        params={
            "core": tile.core_bounds(grid),
            "grid": grid.to_dict(),
            "roof_points": sources.point_cloud is not None,
        },
    )


def _join_task(
    ctx: StageContext, buildings: Path, tables: Sequence[str], params: dict[str, Any]
) -> TaskSpec:
    """Join the tiles' rows to the buildings layer (:func:`heights_join`)."""
    return TaskSpec(
        name="join",
        func=heights_join,
        kwargs={
            "buildings": str(buildings),
            "tables": [str(ctx.out_dir / t) for t in tables],
            "params": params,
            "out_path": str(ctx.out_dir / OUTPUT),
        },
        outputs=(OUTPUT,),
        inputs=(buildings, *(ctx.out_dir / t for t in tables)),
    )


class HeightsStage:
    """``buildings`` layer + DSM/DTM -> heights columns (role ``buildings``)."""

    name = "heights"
    depends_on: tuple[str, ...] = ("segment",)

    def params(self, workflow: Workflow) -> dict[str, Any]:
        return {
            "heights": workflow.stages.heights.model_dump(mode="json"),
            "tiling": workflow.tiling.model_dump(mode="json"),
        }

    def check(self, ctx: StageContext) -> None:
        """Before any stage: ``roof_source: points`` needs a point-cloud survey."""
        use_roof_points(ctx.workflow.stages.heights, ctx.survey.point_cloud)

    def plan(self, ctx: StageContext) -> StagePlan:
        """One task a tile (no overlap: each building is measured by the tile its
        representative point falls in), then the join."""
        sources = _Sources.of(ctx)
        # one dump, shared by every task's kwargs
        params = ctx.workflow.stages.heights.model_dump(mode="json")
        tiles = make_tiles(
            ctx.survey.grid, tile_size_m=ctx.workflow.tiling.tile_size_m, overlap_m=0.0
        )
        tables = {t.id: _tile_table(t) for t in tiles}
        yield [_tile_task(ctx, sources, t, tables[t.id], params) for t in tiles]
        results = yield [_join_task(ctx, sources.buildings, list(tables.values()), params)]
        return StageOutput(
            artifacts={"buildings": OUTPUT},
            summary=results[0].payload.get("summary", {}),
        )
