"""``ar validate`` against a hand-made twin: coverage, base, penetration, visibility, CLI."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pyproj
import pytest
from ar.ar_twin_factory import (
    BOXES,
    CRS,
    EGM96,
    X0,
    Y0,
    dtm_H,
    ellipsoidal,
    obj,
    to_lonlat,
    viewpoint,
)

from pipeline.ar.cli import register
from pipeline.ar.models import Registrations
from pipeline.ar.validate import validate_registrations
from pipeline.errors import UserInputError

pytestmark = pytest.mark.skipif(not EGM96.is_file(), reason="apt-get install -y proj-data")
pytest.importorskip("open3d")


def ground_ref(id_: str, x: float, y: float, h: float, size_m: float) -> dict:
    """A ground object at (x, y) of the twin's CRS, ``h`` metres above the terrain."""
    lon, lat = to_lonlat(x, y)
    position = {"lat": lat, "lon": lon, "h": h, "height_ref": "ground"}
    return {"id": id_, "kind": "ground", "size_m": [size_m] * 3, "position": position}


def run(twin, objects):
    rep = validate_registrations(Registrations.model_validate({"objects": objects}), twin)
    return {
        o["id"]: (o["status"], {c["check"]: c for c in o["checks"]}) for o in rep["objects"]
    }, rep


def test_ground_object_on_the_dtm_passes(twin):
    res, rep = run(twin, [obj("ok", 30, 30), obj("okref", 30, 120)])
    st, ch = res["ok"]
    assert st == "pass", ch
    assert ch["coverage"]["value"] == 100.0
    assert abs(ch["base"]["value"]) < 0.01
    assert ch["buildings"]["value"] == 0.0
    assert ch["visibility"]["value"] > 90.0
    assert rep["summary"]["fail"] == 0


def test_height_ref_ground(twin):
    res, _ = run(twin, [ground_ref("g", 30, 120, h=0.7, size_m=1)])
    st, ch = res["g"]
    assert st == "fail" and ch["base"]["value"] == pytest.approx(0.7, abs=0.01)
    assert "floating" in ch["base"]["reason"]


def test_floating_and_underground(twin):
    res, _ = run(twin, [obj("float", 30, 30, above=1.2), obj("sunk", 30, 120, above=-0.8)])
    st, ch = res["float"]
    assert st == "fail" and ch["base"]["value"] == pytest.approx(1.2, abs=0.01)
    assert "floating" in ch["base"]["reason"]
    st, ch = res["sunk"]
    assert st == "fail" and ch["base"]["value"] == pytest.approx(-0.8, abs=0.01)
    assert "underground" in ch["base"]["reason"]
    res, _ = run(twin, [obj("slight", 30, 30, above=0.3)])
    assert res["slight"][0] == "warn"


def test_object_through_a_wall_fails_with_its_depth(twin):
    # A spans y 50..70: a 4 m deep box centred at y = 49 reaches 1 m into it.
    res, _ = run(twin, [obj("wall", 60, 49, size=(2.0, 4.0, 2.0))])
    st, ch = res["wall"]
    assert st == "fail"
    assert ch["buildings"]["value"] == pytest.approx(1.0, abs=0.02)
    assert "building A" in ch["buildings"]["reason"]
    # Deep inside: 2 m (distance to the floor from the top of a 2 m box).
    res, _ = run(twin, [obj("inside", 60, 60)])
    assert res["inside"][1]["buildings"]["value"] == pytest.approx(2.0, abs=0.02)


def test_inside_lod13_blocks_with_a_shared_wall(twin):
    """Every lattice point of a box straddling the internal wall of C is inside: penetration
    is the distance to the floor/walls, not a sign flip at the coincident faces."""
    res, _ = run(twin, [obj("c", 30, 160, size=(4.0, 4.0, 2.0))])
    assert res["c"][1]["buildings"]["value"] == pytest.approx(2.0, abs=0.02)
    assert "building C" in res["c"][1]["buildings"]["reason"]
    # A dense grid inside C, 0.5 m above its floor: all inside (open3d's own random-ray sign
    # flips a few percent of such points at the coincident internal wall).
    from pipeline.ar.twin_checks import TwinContext

    ctx = TwinContext.build(twin)
    g = np.linspace(0.3, 19.7, 40)  # no point exactly on the internal wall (x = 30)
    gx, gy = np.meshgrid(20.0 + g, 150.0 + g)
    ll = np.array([to_lonlat(x, y) for x, y in zip(gx.ravel(), gy.ravel(), strict=True)])
    h = ellipsoidal(30.0, 160.0, dtm_H(30.0) + 0.5)
    pts = ctx.frame.from_geodetic(ll[:, 0], ll[:, 1], np.full(len(ll), h))
    assert (ctx.scene.signed_distance(pts) < 0).all()


def test_facade_allowance(twin):
    # A sign 0.2 m into the south wall of A, 3 m up: allowed for facade, not for ground.
    dy = 50.0 - 0.25 + 0.2
    facade = obj("sign", 60, dy, kind="facade", size=(2.0, 0.5, 1.0), above=3.0)
    res, _ = run(twin, [facade])
    st, ch = res["sign"]
    assert ch["buildings"]["status"] == "pass"
    assert ch["buildings"]["value"] == pytest.approx(0.2, abs=0.02)
    assert ch["base"]["status"] == "pass" and ch["base"]["value"] == 0.0
    res, _ = run(twin, [obj("box", 60, dy, size=(2.0, 0.5, 1.0), above=3.0)])
    assert res["box"][1]["buildings"]["status"] == "warn"  # no allowance for a ground object
    far = obj("far", 30, 30, kind="facade", size=(2.0, 0.5, 1.0), above=3.0)
    res, _ = run(twin, [far])
    assert res["far"][1]["base"]["status"] == "warn"


def test_roof_object_on_a_roof(twin):
    x0, y0, x1, y1, h = BOXES["A"]
    roof_H = dtm_H((x0 + x1) / 2) + h
    res, _ = run(
        twin,
        [
            obj("roof", 60, 60, kind="roof", H=roof_H),
            obj("hover", 55, 55, kind="roof", H=roof_H + 1.0, size=(1.0, 1.0, 1.0)),
            obj("noroof", 30, 30, kind="roof", H=dtm_H(30)),
        ],
    )
    st, ch = res["roof"]
    assert ch["base"]["status"] == ch["buildings"]["status"] == "pass", ch
    assert abs(ch["base"]["value"]) < 0.01 and ch["buildings"]["value"] < 0.01
    # From the street (ring viewpoints 10 m outside A, eye 1.6 m) the 10 m high roof edge
    # hides a 2 m box in the middle of the roof: a warning, not a failure.
    assert st == "warn" and ch["visibility"]["value"] < 5.0
    st, ch = res["hover"]
    assert st == "fail" and ch["base"]["value"] == pytest.approx(1.0, abs=0.01)
    st, ch = res["noroof"]
    assert st == "fail" and "no building roof" in ch["base"]["reason"]


def test_airborne_clearance(twin):
    x0, y0, x1, y1, h = BOXES["B"]
    roof_H = dtm_H((x0 + x1) / 2) + h
    res, _ = run(
        twin,
        [
            obj("balloon", 110, 65, kind="airborne", H=roof_H + 5.0, size=(4, 4, 6)),
            obj("low", 110, 65, kind="airborne", H=roof_H + 1.0, size=(1, 1, 1)),
            obj("sunk", 30, 30, kind="airborne", H=dtm_H(30) - 1.0, size=(1, 1, 1)),
        ],
    )
    assert res["balloon"][1]["base"]["value"] == pytest.approx(5.0, abs=0.02)
    assert res["balloon"][1]["base"]["status"] == "pass"
    assert res["low"][1]["base"]["status"] == "warn"
    assert res["sunk"][1]["base"]["status"] == "fail"


def test_outside_coverage_fails(twin):
    res, _ = run(twin, [obj("nodata", 190, 30, H=400.0), obj("off", -30, 30, H=400.0)])
    for oid in ("nodata", "off"):
        st, ch = res[oid]
        assert st == "fail" and ch["coverage"]["status"] == "fail", ch
        assert ch["base"]["status"] == "skipped"


def test_hidden_behind_a_building(twin):
    # B spans x 100..120, y 50..80, 20 m high: from the south at y = 30 an object at y = 90
    # (2 m cube) is behind it; from the north it is in plain view.
    res, _ = run(
        twin,
        [
            obj("behind", 110, 90, viewpoints=[viewpoint(110, 30)]),
            obj("seen", 110, 91, viewpoints=[viewpoint(110, 120)]),
        ],
    )
    st, ch = res["behind"]
    assert ch["visibility"]["status"] == "warn" and ch["visibility"]["value"] < 5.0
    assert res["seen"][1]["visibility"]["value"] > 95.0
    assert "viewpoint_enu_m" in ch["visibility"]["detail"][0]


def test_sampled_viewpoints_between_buildings(twin):
    # Between A (x 50..70) and B (x 100..120) at y 65: seen from most ring viewpoints.
    res, _ = run(twin, [obj("gap", 85, 65)])
    vis = res["gap"][1]["visibility"]
    assert vis["status"] == "pass" and 50.0 <= vis["value"] <= 100.0
    assert 1 <= len(vis["detail"]) <= 8


def _cli(argv):
    parser = argparse.ArgumentParser(prog="twin")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_exit_codes(out, tmp_path, capsys):
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"objects": [obj("ok", 30, 30)]}))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"objects": [obj("ok", 30, 30), obj("float", 30, 120, above=2)]}))
    assert _cli(["ar", "validate", str(good), "--twin", str(out)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["summary"] == {"pass": 1, "warn": 0, "fail": 0}
    report = tmp_path / "r.json"
    assert _cli(["ar", "validate", str(bad), "--twin", str(out), "--report", str(report)]) == 1
    assert json.loads(report.read_text())["summary"]["fail"] == 1
    with pytest.raises(UserInputError, match="index.json"):
        _cli(["ar", "validate", str(good), "--twin", str(tmp_path)])


def test_cli_exit_2_for_unreadable_twin(tmp_path):
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"objects": [obj("ok", 30, 30)]}))
    (tmp_path / "twin").mkdir()
    (tmp_path / "twin" / "index.json").write_text("{not json")
    cmd = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "ar",
        "validate",
        str(good),
        "--twin",
        str(tmp_path),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert "index.json" in res.stderr


def test_crs_constants_consistent():
    # The factory's objects are placed through the same transformer as its DTM.
    t = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    assert np.allclose(t.transform(X0 + 30, Y0 + 30), to_lonlat(30, 30))


def test_orthometric_heights_use_the_twins_geoid(twin):
    lon, lat = to_lonlat(30, 30)
    o = {
        "id": "orth",
        "kind": "ground",
        "size_m": [1, 1, 1],
        "position": {"lat": lat, "lon": lon, "h": dtm_H(30) + 0.3, "height_ref": "orthometric"},
    }
    res, _ = run(twin, [o])
    assert res["orth"][1]["base"]["value"] == pytest.approx(0.3, abs=0.01)


def test_three_point_objects_are_checked_against_the_twin(twin):
    from pipeline.ar.frames import LocalENU

    pts = np.array([[-1.0, -0.5, 0.0], [1.0, -0.5, 0.0], [1.0, 0.5, 0.0], [0.0, 0.0, 2.0]])

    def three_point(oid, dx, dy):
        lon, lat = to_lonlat(dx, dy)
        enu = LocalENU(lon, lat, ellipsoidal(dx, dy, dtm_H(dx)))
        llh = enu.to_geodetic(pts)
        world = [{"lat": la, "lon": lo, "h": h} for lo, la, h in llh]
        return {
            "id": oid,
            "kind": "ground",
            "size_m": [2.0, 1.0, 2.0],
            "three_point": {"object_points": pts.tolist(), "world_points": world},
        }

    res, _ = run(twin, [three_point("free", 30, 30), three_point("in-A", 60, 60)])
    st, ch = res["free"]
    assert ch["base"]["status"] == "pass" and abs(ch["base"]["value"]) < 0.01, ch
    assert ch["buildings"]["value"] == 0.0
    st, ch = res["in-A"]
    assert st == "fail" and ch["buildings"]["value"] == pytest.approx(2.0, abs=0.02)


def test_overlap_across_height_refs_with_the_twin(twin):
    ground = ground_ref("g", 30, 30, h=0.0, size_m=2)
    # Ellipsoidal height on the DTM, 0.5 m east: 1.5 x 2 x 2 = 6 m^3 shared.
    ell = obj("e", 30.5, 30)
    reg = Registrations.model_validate({"objects": [ground, ell]})
    without = validate_registrations(reg)["objects"][0]
    assert {c["check"]: c for c in without["checks"]}["overlap"]["status"] == "pass"
    res, _ = run(twin, [ground, ell])
    assert res["g"][1]["overlap"]["status"] == "fail"
    assert res["g"][1]["overlap"]["value"] == pytest.approx(6.0, rel=0.02)
