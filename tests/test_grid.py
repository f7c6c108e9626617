from __future__ import annotations

import numpy as np
from affine import Affine
from rasterio.windows import Window

from pipeline.grid import WorkingGrid, covering_window, make_tiles


def test_grid_snaps_outwards_to_origin_multiples() -> None:
    g = WorkingGrid.from_bounds("EPSG:32633", (10.2, 20.1, 30.0, 40.26), 0.5)
    assert g.bounds == (10.0, 20.0, 30.0, 40.5)
    assert (g.width, g.height) == (40, 41)
    g2 = WorkingGrid.from_bounds(
        "EPSG:32633", (10.2, 20.1, 30.0, 40.26), 0.5, origin_m=(0.25, 0.25)
    )
    assert g2.bounds == (9.75, 19.75, 30.25, 40.75)


def test_tiles_partition_the_grid_and_pad_inside_it() -> None:
    g = WorkingGrid.from_bounds("EPSG:32633", (0, 0, 105, 67), 1.0)
    tiles = make_tiles(g, tile_size_m=25, overlap_m=3)
    cover = np.zeros((g.height, g.width), dtype=int)
    for t in tiles:
        c = t.core
        cover[c.row_off : c.row_off + c.height, c.col_off : c.col_off + c.width] += 1
        p = t.padded
        assert p.col_off >= 0 and p.row_off >= 0
        assert p.col_off + p.width <= g.width and p.row_off + p.height <= g.height
        inner = t.core_in_padded
        assert inner.col_off == c.col_off - p.col_off
    assert (cover == 1).all()
    assert len({t.id for t in tiles}) == len(tiles) == 5 * 3
    assert tiles[0].padded.width == 28 and tiles[6].padded.width == 31


def test_grid_roundtrips_through_dict() -> None:
    g = WorkingGrid.from_bounds("EPSG:32633", (0, 0, 10, 10), 0.1)
    assert WorkingGrid.from_dict(g.to_dict()) == g


def test_covering_window_holds_the_far_edge() -> None:
    t = Affine(0.5, 0, 100.0, 0, -0.5, 200.0)  # 0.5 m pixels, origin (100, 200)
    # columns 10.7 .. 20.2 and rows 4.2 .. 9.9: rounding offset and length separately would
    # give width ceil(9.5) = 10 from column 10, losing column 20 where the box ends
    win = covering_window((105.35, 195.05, 110.1, 197.9), t)
    assert win == Window(10, 4, 11, 6)
    assert covering_window((105.0, 195.0, 110.0, 198.0), t) == Window(10, 4, 10, 6)
