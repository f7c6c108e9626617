"""Stage ``tile``: the tile grid (core + overlap) that every per-tile stage after it uses.

Writes ``tiles.json`` (role ``tiles``): the working grid and, per tile, its id, core and padded
windows (working-grid pixels) and bounds (working CRS, metres). The manifest lists the tiles.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pipeline.config import Workflow
from pipeline.grid import Tile, WorkingGrid, make_tiles, window_tuple
from pipeline.io.atomic import write_json_atomic
from pipeline.manifest import TileRecord
from pipeline.runner.stage import StageContext, StageOutput, StagePlan
from pipeline.runner.tasks import TaskSpec

TILES_PATH = "tiles.json"


def tile_records(grid: WorkingGrid, tiles: list[Tile]) -> list[TileRecord]:
    return [
        TileRecord(
            id=t.id,
            row=t.row,
            col=t.col,
            core_bounds=t.core_bounds(grid),
            padded_bounds=t.padded_bounds(grid),
            core_window=window_tuple(t.core),
        )
        for t in tiles
    ]


def write_tile_index(
    *, grid: Mapping[str, Any], tile_size_m: float, overlap_m: float, out_path: str
) -> dict[str, Any]:
    """Write the tile index JSON; returns the tile count."""
    wg = WorkingGrid.from_dict(dict(grid))
    tiles = make_tiles(wg, tile_size_m=tile_size_m, overlap_m=overlap_m)
    doc = {
        "grid": wg.to_dict(),
        "tile_size_m": tile_size_m,
        "overlap_m": overlap_m,
        "tiles": [
            {**rec.model_dump(mode="json"), "padded_window": window_tuple(t.padded)}
            for rec, t in zip(tile_records(wg, tiles), tiles, strict=True)
        ],
    }
    write_json_atomic(out_path, doc)
    return {"tiles": len(tiles)}


class TileStage:
    """Working grid -> tile grid (role ``tiles``)."""

    name = "tile"
    depends_on: tuple[str, ...] = ("ingest",)

    def params(self, workflow: Workflow) -> dict[str, Any]:
        return workflow.tiling.model_dump(mode="json")

    def plan(self, ctx: StageContext) -> StagePlan:
        grid = ctx.survey.grid
        tiling = ctx.workflow.tiling
        yield [
            TaskSpec(
                name="tile-index",
                func=write_tile_index,
                kwargs={
                    "grid": grid.to_dict(),
                    "tile_size_m": tiling.tile_size_m,
                    "overlap_m": tiling.overlap_m,
                    "out_path": str(ctx.out_dir / TILES_PATH),
                },
                outputs=(TILES_PATH,),
                params={"grid": grid.to_dict()},
            )
        ]
        tiles = make_tiles(grid, tile_size_m=tiling.tile_size_m, overlap_m=tiling.overlap_m)
        return StageOutput(
            artifacts={"tiles": TILES_PATH},
            manifest_updates={"tiles": tile_records(grid, tiles)},
        )
