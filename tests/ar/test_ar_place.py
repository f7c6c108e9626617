"""``ar place``: the nearest passing position of failing objects, on the hand-made twin."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from ar.ar_twin_factory import EGM96, obj

from pipeline.ar.cli import register
from pipeline.ar.models import Registrations
from pipeline.ar.place import place_registrations
from pipeline.ar.validate import validate_registrations

pytestmark = pytest.mark.skipif(not EGM96.is_file(), reason="apt-get install -y proj-data")
pytest.importorskip("open3d")


def _place(twin, objects, **kw):
    reg = Registrations.model_validate({"objects": objects})
    rep = place_registrations(reg, twin, **kw)
    return {o["id"]: o for o in rep["objects"]}, rep


def _revalidate(twin, original: dict, placed: dict) -> dict:
    moved = json.loads(json.dumps(original))
    p = placed["proposed"]
    moved["position"] = {k: p[k] for k in ("lat", "lon", "h", "height_ref")}
    rep = validate_registrations(Registrations.model_validate({"objects": [moved]}), twin)
    return rep["objects"][0]


def test_penetrating_object_moves_out_by_the_overlap(twin):
    # 1 m into building A's south wall (y = 50): the nearest fix is ~0.95-1.0 m south.
    wall = obj("wall", 60, 49, size=(2.0, 4.0, 2.0))
    res, rep = _place(twin, [wall, obj("ok", 30, 30)])
    p = res["wall"]
    assert p["status"] == "fail" and p["result"] == "moved", p
    assert 0.9 <= p["horizontal_m"] <= 1.1
    east, north, _ = p["moved_enu_m"]
    assert north < -0.85 and abs(east) < 0.3  # out through the wall it entered, not sideways
    assert res["ok"]["result"] == "unchanged"
    assert rep["summary"] == {"unchanged": 1, "moved": 1, "not_found": 0, "not_movable": 0}
    after = _revalidate(twin, wall, p)
    assert after["status"] != "fail", after
    assert {c["check"]: c for c in after["checks"]}["buildings"]["value"] <= 0.05


def test_floating_object_is_lowered_onto_the_dtm(twin):
    res, _ = _place(twin, [obj("float", 30, 30, above=1.5)])
    p = res["float"]
    assert p["result"] == "moved"
    assert p["horizontal_m"] == 0.0
    assert p["moved_enu_m"][2] == pytest.approx(-1.5, abs=0.01)
    assert _revalidate(twin, obj("float", 30, 30, above=1.5), p)["status"] == "pass"


def test_object_inside_a_building_needs_a_long_move(twin):
    # Centre of A (20 x 20 m): the nearest outside position is ~11 m away (10 m + half of 2 m).
    res, _ = _place(twin, [obj("inside", 60, 60)])
    p = res["inside"]
    assert p["result"] == "moved"
    assert 10.9 <= p["horizontal_m"] <= 11.2
    res, _ = _place(twin, [obj("inside", 60, 60)], radius_m=5.0)
    assert res["inside"]["result"] == "not_found"
    assert "5 m" in res["inside"]["reason"]


def test_outside_coverage_is_moved_back_in(twin):
    # DTM nodata from x = 180: an object centred at 181 moves ~1 m west.
    res, _ = _place(twin, [obj("edge", 181, 30, H=401.8)])
    p = res["edge"]
    assert p["result"] == "moved"
    assert 1.0 <= p["horizontal_m"] <= 1.1
    assert p["moved_enu_m"][0] < 0


def test_place_cli(out, tmp_path, capsys):
    path = tmp_path / "reg.json"
    path.write_text(json.dumps({"objects": [obj("wall", 60, 49, size=(2.0, 4.0, 2.0))]}))
    parser = argparse.ArgumentParser(prog="twin")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["ar", "place", str(path), "--twin", str(out)])
    assert args.func(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["objects"][0]["result"] == "moved"
    args = parser.parse_args(["ar", "place", str(path), "--twin", str(out), "--radius", "0.5"])
    assert args.func(args) == 1
    assert np.isclose(json.loads(capsys.readouterr().out)["search_radius_m"], 0.5)


def test_overlapping_objects_the_first_moves_clear_of_the_second(twin):
    # Two 2 m cubes on open ground, centres 0.5 m apart (east): both fail `overlap`. The first
    # moves the least that frees it (1.5 m west, not 2 m north or south); the second is then
    # clear where it stands.
    a, b = obj("a", 30.0, 30.0), obj("b", 30.5, 30.0)
    before = validate_registrations(Registrations.model_validate({"objects": [a, b]}), twin)
    assert [o["status"] for o in before["objects"]] == ["fail", "fail"]
    res, rep = _place(twin, [a, b])
    assert res["a"]["result"] == "moved" and res["b"]["result"] == "unchanged", res
    assert 1.45 <= res["a"]["horizontal_m"] <= 1.6
    east, north, _ = res["a"]["moved_enu_m"]
    assert east < -1.4 and abs(north) < 0.3
    moved = json.loads(json.dumps(a))
    p = res["a"]["proposed"]
    moved["position"] = {k: p[k] for k in ("lat", "lon", "h", "height_ref")}
    after = validate_registrations(Registrations.model_validate({"objects": [moved, b]}), twin)
    assert [o["status"] for o in after["objects"]] == ["pass", "pass"], after
