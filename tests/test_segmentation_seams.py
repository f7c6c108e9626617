"""Tile seams: every building once, whatever the two tiles' outlines of it look like."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from pipeline.segmentation.ids import building_ids
from pipeline.segmentation.seams import in_core, resolve_seams

CORE_A = (0.0, 0.0, 100.0, 100.0)  # tile A: x 0-100
CORE_B = (100.0, 0.0, 200.0, 100.0)  # tile B: x 100-200


def _frame(geoms: list[Polygon], core: tuple[float, float, float, float]) -> gpd.GeoDataFrame:
    c = shapely.get_coordinates(shapely.centroid(np.array(geoms, dtype=object)))
    return gpd.GeoDataFrame(
        {
            "id": building_ids(geoms),
            "area_m2": shapely.area(np.array(geoms, dtype=object)).round(2),
            "owned": in_core(c, core),
        },
        geometry=geoms,
        crs="EPSG:32631",
    )


def _u(right_arm_m: float) -> Polygon:
    """A U across the seam at x = 100: 8 m left arm in tile A, right arm in tile B."""
    r = 112.0 - (right_arm_m - 8.0)
    return Polygon([(80, 10), (120, 10), (120, 40), (r, 40), (r, 15), (88, 15), (88, 40), (80, 40)])


def test_in_core_is_half_open_so_a_border_point_has_one_owner() -> None:
    p = np.array([[100.0, 50.0], [50.0, 100.0], [50.0, 0.0]])
    assert in_core(p, CORE_A).tolist() == [False, True, False]
    assert in_core(p, CORE_B).tolist() == [True, False, False]


def test_point_on_surface_jumps_between_arms_but_the_centroid_does_not() -> None:
    # the regression behind this module (sample seed 502): two tiles' outlines of one building
    # differ by a few pixels, and point_on_surface moved between arms on opposite sides of the
    # seam, so each tile left the building to the other
    a, b = _u(7.8), _u(8.2)  # right arm 0.4 m wider in tile B's outline
    pa, pb = shapely.point_on_surface(a), shapely.point_on_surface(b)
    assert pa.x < 100.0 < pb.x  # A's outline points into A... B's into B: owned twice
    a, b = _u(8.2), _u(7.8)
    assert shapely.point_on_surface(a).x > 100.0 > shapely.point_on_surface(b).x  # by nobody
    shift = shapely.distance(shapely.centroid(a), shapely.centroid(b))
    assert shift < 0.3  # the centroid moves with the outline, continuously


def test_owned_by_one_tile_and_candidate_in_the_other_comes_out_once() -> None:
    a = _frame([box(95, 10, 103, 30)], CORE_A)  # centroid x = 99: A owns it
    b = _frame([box(95.2, 10, 103, 30)], CORE_B)  # B's outline: centroid 99.1, a candidate
    assert a["owned"].tolist() == [True] and b["owned"].tolist() == [False]
    out = resolve_seams([a, b])
    assert len(out) == 1 and out["id"].iloc[0] == a["id"].iloc[0]
    assert "owned" not in out.columns


def test_owned_by_nobody_keeps_one_candidate() -> None:
    # A's outline puts the centroid just east of the seam, B's just west: neither owns it
    a = _frame([box(90, 10, 110.4, 30)], CORE_A)  # centroid 100.2
    b = _frame([box(89.8, 10, 110, 30)], CORE_B)  # centroid 99.9
    assert not a["owned"].any() and not b["owned"].any()
    out = resolve_seams([a, b])
    assert len(out) == 1  # the tile holding most of its area (A's outline is the larger)
    assert out["id"].iloc[0] == a["id"].iloc[0]


def test_owned_by_both_keeps_the_smaller_id_whatever_the_tile_order() -> None:
    a = _frame([box(89.8, 10, 110, 30)], CORE_A)  # centroid 99.9
    b = _frame([box(90, 10, 110.4, 30)], CORE_B)  # centroid 100.2
    assert a["owned"].all() and b["owned"].all()
    first = resolve_seams([a, b])
    second = resolve_seams([b, a])
    assert len(first) == len(second) == 1
    assert first["id"].iloc[0] == second["id"].iloc[0] == min(a["id"].iloc[0], b["id"].iloc[0])


def test_a_block_longer_than_the_margin_keeps_what_the_neighbour_saw() -> None:
    # A owns a terraced row but its window ends at x = 120; B's window sees the row to x = 160
    a = _frame([box(60, 10, 120, 22)], CORE_A)  # centroid 90: owned by A
    b = _frame([box(70, 10.2, 160, 22)], CORE_B)  # centroid 115: owned by B as well
    c = _frame([box(60.3, 10, 120, 22)], CORE_B)  # a third outline, 0.3 m off A's: a sliver
    out = resolve_seams([a, b, c], min_area_m2=15.0)
    covered = shapely.union_all(out.geometry.values)
    assert covered.covers(box(60.5, 10.5, 159.5, 21.5))  # nothing of the row is lost
    assert len(out) == 1  # one outline, grown by what B saw beyond A's window; no sliver
    g = out.geometry.values[0]
    assert g.geom_type == "Polygon" and out["area_m2"].iloc[0] == pytest.approx(g.area, abs=0.01)
    assert out["id"].iloc[0] == building_ids([g])[0]  # the id follows the grown outline


def test_neighbours_and_distinct_buildings_are_kept() -> None:
    a = _frame([box(10, 10, 30, 30), box(95, 50, 99.5, 60)], CORE_A)
    b = _frame([box(100.5, 50, 120, 60), box(150, 10, 170, 30)], CORE_B)  # touching the seam
    out = resolve_seams([a, b])
    assert len(out) == 4
    assert resolve_seams([a.iloc[:0], b.iloc[:0]]).empty


@pytest.mark.slow
def test_sample_seed_502_l_shaped_building_across_a_seam_is_found(tmp_path) -> None:
    from pipeline.sample import generate_sample
    from pipeline.segmentation import load_model
    from pipeline.segmentation.tiles import segment_arrays
    from pipeline.segmentation.train.data import read_survey

    generate_sample(tmp_path, seed=502, extent_m=400.0, gsd_m=0.1)
    rasters, transform, crs = read_survey(tmp_path)
    truth = gpd.read_file(tmp_path / "truth" / "buildings.geojson")
    card, session = load_model()
    gdf, _ = segment_arrays(rasters, transform, crs, card=card, session=session)
    ell = truth.loc[truth["id"] == 43].geometry.iloc[0]  # 855 m2, was lost by both tiles
    covered = shapely.area(shapely.intersection(gdf.geometry.values, ell)).sum() / ell.area
    assert covered > 0.9
    # and nothing twice: no two footprints overlap
    g = gdf.geometry.values
    i, j = shapely.STRtree(g).query(g, predicate="intersects")
    m = i < j
    assert (shapely.area(shapely.intersection(g[i[m]], g[j[m]])) < 1.0).all()
