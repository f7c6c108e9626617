"""Tile seams: every building once, whatever the two tiles' outlines of it look like."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from pipeline.segmentation.ids import building_ids
from pipeline.segmentation.seams import in_core, resolve_seams, share_walls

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


# windows of the two tiles: each core plus a 20 m margin
WIN_A = (-20.0, -20.0, 120.0, 120.0)
WIN_B = (80.0, -20.0, 220.0, 120.0)
CORES, WINDOWS = [CORE_A, CORE_B], [WIN_A, WIN_B]


def _stitch(frames: list[gpd.GeoDataFrame], **kw: float) -> gpd.GeoDataFrame:
    return resolve_seams(frames, CORES, WINDOWS, **kw)


def _no_overlaps(out: gpd.GeoDataFrame) -> bool:
    g = out.geometry.to_numpy()
    i, j = shapely.STRtree(g).query(g, predicate="intersects")
    m = i < j
    return bool((shapely.area(shapely.intersection(g[i[m]], g[j[m]])) < 1e-6).all())


def test_a_building_seen_by_both_tiles_comes_out_once_from_each_core() -> None:
    a = _frame([box(95, 10, 103, 30)], CORE_A)
    b = _frame([box(95.2, 10, 103.4, 30)], CORE_B)  # B's outline: 0.2 m / 0.4 m off
    out = _stitch([a, b])
    assert len(out) == 1 and "owned" not in out.columns
    g = out.geometry.iloc[0]
    # west of the seam A's outline, east of it B's
    assert g.bounds == pytest.approx((95.0, 10.0, 103.4, 30.0))
    assert out["area_m2"].iloc[0] == pytest.approx(g.area, abs=0.01)
    assert out["id"].iloc[0] == building_ids([g])[0]


def test_the_result_does_not_depend_on_the_tile_order() -> None:
    a = _frame([box(89.8, 10, 110, 30), box(10, 10, 30, 30)], CORE_A)
    b = _frame([box(90, 10, 110.4, 30)], CORE_B)
    first = _stitch([a, b]).sort_values("id")
    second = resolve_seams([b, a], [CORE_B, CORE_A], [WIN_B, WIN_A]).sort_values("id")
    assert first["id"].tolist() == second["id"].tolist()
    assert shapely.equals(first.geometry.to_numpy(), second.geometry.to_numpy()).all()


def test_u_shape_whose_point_on_surface_jumps_comes_out_once() -> None:
    # the seed-502 regression: neither or both tiles "owned" it by point_on_surface
    for arm_a, arm_b in ((7.8, 8.2), (8.2, 7.8)):
        out = _stitch([_frame([_u(arm_a)], CORE_A), _frame([_u(arm_b)], CORE_B)])
        assert len(out) == 1
        assert out.geometry.iloc[0].geom_type == "Polygon"


def test_a_block_longer_than_both_margins_comes_out_whole() -> None:
    # a terraced row from x = 30 to 190: each window cuts it off, at 120 and at 80 (Alexandria:
    # two tiles each owned a cut-off outline and both were kept, overlapping by 2100 m2)
    a = _frame([box(30, 10, 120, 22)], CORE_A)
    b = _frame([box(80, 10.2, 190, 22)], CORE_B)
    out = _stitch([a, b])
    assert len(out) == 1
    g = out.geometry.iloc[0]
    assert g.geom_type == "Polygon"
    assert g.covers(box(30.5, 10.5, 189.5, 21.5))
    assert g.area == pytest.approx(70 * 12 + 90 * 11.8, abs=0.01)  # A's part, then B's


def test_a_sliver_across_the_seam_is_filled_from_the_neighbour() -> None:
    # B dropped its 1 m x 12 m part of the building (below min_area in its window): A's
    # outline fills B's core there, so the building is not cut at the seam
    a = _frame([box(60, 10, 101, 22)], CORE_A)
    b = _frame([box(150, 10, 170, 30)], CORE_B)  # another building, not this one
    out = _stitch([a, b])
    assert len(out) == 2
    assert out.geometry.iloc[int(np.argmax(out.area))].bounds == pytest.approx((60, 10, 101, 22))


def test_each_core_keeps_its_own_tiles_split_of_touching_buildings() -> None:
    # A sees two touching buildings in its core; B sees them, in its margin, as one blob
    a = _frame([box(40, 10, 60, 30), box(60, 10, 80, 30)], CORE_A)
    b = _frame([box(40, 10, 80, 30)], CORE_B)
    out = _stitch([a, b])
    assert len(out) == 2 and _no_overlaps(out)


def test_a_neighbour_merging_at_its_window_edge_does_not_merge_a_core_building() -> None:
    # sample seed 502 at a 16 m margin: A separates a building crossing the seam (x 90-110)
    # from a touching one in its core (x 82-90); B, seeing the latter at its window's edge,
    # merges the two. B's outline may join the seam-crossing building, not the other one.
    a = _frame([box(90, 10, 110, 30), box(82, 10, 90, 30)], CORE_A)
    b = _frame([box(82, 10, 110.2, 30)], CORE_B)
    out = _stitch([a, b]).sort_values("area_m2")
    assert len(out) == 2 and _no_overlaps(out)
    assert out.geometry.iloc[0].bounds == (82, 10, 90, 30)
    assert out.geometry.iloc[1].bounds == pytest.approx((90, 10, 110.2, 30))


def test_pieces_one_float_gap_apart_become_one_polygon() -> None:
    # cores whose shared border differs by float round-off (3e-14 m): not a MultiPolygon
    core_a = (0.0, 0.0, 99.99999999999997, 100.0)
    a = _frame([box(60, 10, 110, 22)], core_a)
    b = _frame([box(90, 10, 140, 22)], CORE_B)
    out = resolve_seams([a, b], [core_a, CORE_B], WINDOWS)
    assert len(out) == 1 and out.geometry.iloc[0].geom_type == "Polygon"
    assert out.geometry.iloc[0].area == pytest.approx(80 * 12, abs=0.01)


def test_neighbours_and_distinct_buildings_are_kept() -> None:
    a = _frame([box(10, 10, 30, 30), box(95, 50, 99.5, 60)], CORE_A)
    b = _frame([box(100.5, 50, 120, 60), box(150, 10, 170, 30)], CORE_B)  # touching the seam
    out = _stitch([a, b])
    assert len(out) == 4 and _no_overlaps(out)
    # a building inside one core is kept exactly as its tile outlined it
    assert shapely.equals(out.geometry.to_numpy(), np.array([*a.geometry, *b.geometry])).all()
    assert _stitch([a.iloc[:0], b.iloc[:0]]).empty


def test_a_building_only_in_a_margin_belongs_to_the_core_tile() -> None:
    # A sees something in its margin (in B's core) that B, seeing it with full context, rejected
    a = _frame([box(105, 50, 115, 60)], CORE_A)
    out = _stitch([a, _frame([box(150, 10, 170, 30)], CORE_B)])
    assert len(out) == 1 and out.geometry.iloc[0].bounds == (150, 10, 170, 30)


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
    # and nothing twice: no two footprints overlap, not even along a shared wall (before
    # share_walls, touching buildings' regularised outlines overlapped by up to 1.27 m2), and
    # touching footprints share their walls vertex for vertex
    g = gdf.geometry.values
    i, j = shapely.STRtree(g).query(g, predicate="intersects")
    m = i < j
    assert (shapely.area(shapely.intersection(g[i[m]], g[j[m]])) < 1e-6).all()
    assert shapely.coverage_is_valid(g)


def test_share_walls_takes_the_shared_strip_from_the_smaller_footprint() -> None:
    big = shapely.box(0, 0, 20, 10)
    small = shapely.box(19.9, 0, 30, 10)  # its wall landed 0.1 m inside the big one
    apart = shapely.box(40, 0, 50, 10)
    touching = shapely.box(30, 0, 35, 10)  # shares the small one's wall exactly
    out = share_walls(np.array([big, small, apart, touching]), 0.5)
    assert out[0].equals(big) and out[2].equals(apart) and out[3].equals(touching)
    assert (
        abs(out[1].area - 100.0) < 1e-6
        and shapely.area(shapely.intersection(out[0], out[1])) < 1e-9
    )
    assert shapely.coverage_is_valid(out)


def test_share_walls_closes_the_wedge_between_touching_footprints() -> None:
    # regularised one by one, two walls of one party wall meet at the bottom and lie 0.4 m
    # apart at the top: the smaller footprint takes the 2 m2 wedge, the larger keeps its wall
    big = shapely.box(0, 0, 20, 10)
    wedge = shapely.Polygon([(20, 0), (30, 0), (30, 10), (20.4, 10)])
    near = shapely.box(40.3, 0, 50, 10)  # 0.3 m from `apart`, touching nothing: a real gap
    apart = shapely.box(30.5, 0, 40, 10)
    out = share_walls(np.array([big, wedge, apart, near]), 0.5)
    assert out[0].equals(big) and out[2].equals(apart) and out[3].equals(near)
    assert abs(out[1].area - 100.0) < 1e-6
    assert shapely.coverage_is_valid(out[:2], gap_width=0.5)
    assert not shapely.coverage_is_valid(np.array([big, wedge]), gap_width=0.5)
    # where the gap is wider than max_gap_m it stays: of a wedge opening to 1 m, at most the
    # 1.25 m2 below 0.5 m of width is taken
    wide = shapely.Polygon([(20, 0), (30, 0), (30, 10), (21, 10)])
    out = share_walls(np.array([big, wide]), 0.5)[1]
    assert wide.area < out.area < wide.area + 1.25
    assert not out.intersects(shapely.box(20, 6, 20.55, 10))


def test_share_walls_on_pixel_outlines_whose_buffers_meet_along_a_line() -> None:
    # two unregularised 0.5 m staircase outlines (Montpellier, model alone) that touch along
    # one pixel edge: the intersection of their buffers held a line as well as polygons, which
    # GEOS's overlay refused ("mixed-dimension") before the zone was made polygonal
    a = shapely.from_wkt(
        "POLYGON ((5.25 7.25, 5.25 5.75, 4.75 5.75, 4.75 5.25, 4.25 5.25, 4.25 4.25, 4.75 4.25,"
        " 4.75 3.75, 5.25 3.75, 5.25 2.25, 5.75 2.25, 5.75 1.75, 6.25 1.75, 6.25 1.25, 7.25 1.25,"
        " 7.25 1.75, 7.75 1.75, 7.75 2.25, 8.25 2.25, 8.25 3.25, 8.75 3.25, 8.75 3.75, 9.25 3.75,"
        " 9.25 4.25, 9.75 4.25, 9.75 4.75, 9.25 4.75, 9.25 5.25, 7.75 5.25, 7.75 6.25, 7.25 6.25,"
        " 7.25 7.25, 5.25 7.25))"
    )
    b = shapely.from_wkt(
        "POLYGON ((7.25 12.25, 7.25 11.25, 6.75 11.25, 6.75 8.75, 6.25 8.75, 6.25 7.75, 5.75 7.75,"
        " 5.75 7.25, 6.75 7.25, 6.75 7.75, 7.75 7.75, 7.75 7.25, 8.25 7.25, 8.25 6.75, 10.25 6.75,"
        " 10.25 6.25, 11.75 6.25, 11.75 5.75, 12.25 5.75, 12.25 5.25, 12.75 5.25, 12.75 6.75,"
        " 12.25 6.75, 12.25 7.75, 11.75 7.75, 11.75 8.25, 11.25 8.25, 11.25 8.75, 10.75 8.75,"
        " 10.75 9.25, 10.25 9.25, 10.25 9.75, 9.75 9.75, 9.75 10.25, 8.75 10.25, 8.75 10.75,"
        " 8.25 10.75, 8.25 11.75, 7.75 11.75, 7.75 12.25, 7.25 12.25))"
    )
    out = share_walls(np.array([a, b]), 0.5)
    assert shapely.coverage_is_valid(out) and out[1].equals(b)
    assert a.area < out[0].area < a.area + 1.0  # the smaller one took the narrow notches
