"""``ar validate``: the checks that need no twin."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from pipeline.ar.camera import exp_so3
from pipeline.ar.cli import register
from pipeline.ar.frames import LocalENU
from pipeline.ar.models import Registrations
from pipeline.ar.validate import validate_registrations
from pipeline.errors import UserInputError

ENU = LocalENU(8.0, 47.0, 0.0)
OBJ_PTS = [[-1.0, -0.5, 0.0], [1.0, -0.5, 0.0], [1.0, 0.5, 0.0], [0.0, 0.0, 2.0]]


def _world(points, R=None, t=(30.0, 40.0, 420.0), scale=1.0):
    R = np.eye(3) if R is None else R
    xyz = scale * np.asarray(points, float) @ R.T + np.asarray(t)
    llh = ENU.to_geodetic(xyz)
    return [{"lat": la, "lon": lo, "h": h} for lo, la, h in llh]


def _obj(oid, **kw):
    base = {"id": oid, "kind": "ground", "size_m": [2.0, 1.0, 2.0], "yaw_deg": 0.0}
    base.update(kw)
    return base


def _pos(east, north, h=420.0, ref="ellipsoid"):
    lo, la, hh = ENU.to_geodetic([east, north, h])
    return {"lat": la, "lon": lo, "h": hh, "height_ref": ref}


def _report(objects):
    return validate_registrations(Registrations.model_validate({"objects": objects}))


def _checks(report, oid):
    obj = next(o for o in report["objects"] if o["id"] == oid)
    return obj["status"], {c["check"]: c for c in obj["checks"]}


def test_good_three_point_and_position_pass():
    R = exp_so3([0.0, 0.0, np.radians(-30.0)])  # object +y at heading 30 deg
    rep = _report(
        [
            _obj("a", three_point={"object_points": OBJ_PTS, "world_points": _world(OBJ_PTS, R)}),
            _obj("b", position=_pos(-20.0, 10.0)),
        ]
    )
    st, ch = _checks(rep, "a")
    assert st == "pass", ch
    assert ch["three_point_residual"]["value"] < 1e-6
    assert ch["three_point_scale"]["value"] == pytest.approx(1.0, abs=1e-9)
    assert ch["coverage"]["status"] == "skipped"
    assert rep["summary"] == {"pass": 2, "warn": 0, "fail": 0}


def test_three_point_problems():
    # Each object 20 m from the others so that only the three-point checks differ.
    bad_scale = _world(OBJ_PTS, scale=1.2, t=(0.0, 0.0, 420.0))
    off = [[0.6, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]
    noisy = _world(np.asarray(OBJ_PTS) + off, t=(20.0, 0.0, 420.0))
    collinear = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
    tilted = _world(OBJ_PTS, exp_so3([np.radians(20.0), 0, 0]), t=(40.0, 0.0, 420.0))
    three = _world(OBJ_PTS[:3], t=(60.0, 0.0, 420.0))
    rep = _report(
        [
            _obj("scale", three_point={"object_points": OBJ_PTS, "world_points": bad_scale}),
            _obj("resid", three_point={"object_points": OBJ_PTS, "world_points": noisy}),
            _obj(
                "line",
                three_point={
                    "object_points": collinear,
                    "world_points": _world(collinear, t=(80.0, 0.0, 420.0)),
                },
            ),
            _obj("tilt", three_point={"object_points": OBJ_PTS, "world_points": tilted}),
            _obj(
                "three",
                three_point={"object_points": OBJ_PTS[:3], "world_points": three},
            ),
        ]
    )
    assert _checks(rep, "scale")[1]["three_point_scale"]["status"] == "fail"
    assert _checks(rep, "resid")[1]["three_point_residual"]["status"] == "fail"
    st, ch = _checks(rep, "line")
    assert st == "fail" and "collinear" in ch["three_point"]["reason"]
    assert _checks(rep, "tilt")[1]["three_point_tilt"]["status"] == "fail"
    st, ch = _checks(rep, "three")
    assert st == "warn" and ch["three_point_redundancy"]["status"] == "warn"


def test_coordinates_and_units():
    swapped = _pos(0.0, 0.0)
    swapped["lat"], swapped["lon"] = 120.0, 47.0
    rad = {"lat": 0.8203, "lon": 0.1396, "h": 400.0}
    far = _pos(0.0, 0.0)
    far["lat"], far["lon"] = far["lon"], far["lat"]  # 8 N 47 E: in range, far from the others
    rep = _report(
        [
            _obj("swapped", position=swapped),
            _obj("radians", position=rad),
            _obj("cm", position=_pos(50.0, 50.0), size_m=[200.0, 100.0, 800.0]),
            _obj("ok1", position=_pos(10.0, 0.0)),
            _obj("ok2", position=_pos(20.0, 0.0)),
            _obj("far", position=far),
        ]
    )
    st, ch = _checks(rep, "swapped")
    assert st == "fail" and "swapped" in ch["coordinates"]["reason"]
    assert _checks(rep, "radians")[1]["coordinates"]["status"] == "warn"
    assert _checks(rep, "cm")[1]["units"]["status"] == "fail"
    st, ch = _checks(rep, "far")
    assert st == "warn" and "swapped" in ch["near_others"]["reason"]


def test_overlap():
    rep = _report(
        [
            _obj("a", position=_pos(0.0, 0.0)),
            _obj("b", position=_pos(0.5, 0.2)),
            _obj("c", position=_pos(1.9, 0.0)),  # grazes a: 0.1 m x 1 m x 2 m
            _obj("d", position=_pos(0.0, 0.0, 430.0)),  # above a: no overlap
        ]
    )
    st, _ = _checks(rep, "b")
    b_checks = next(o for o in rep["objects"] if o["id"] == "b")["checks"]
    vols = sorted(c["value"] for c in b_checks if c["check"] == "overlap")
    assert st == "fail"
    np.testing.assert_allclose(vols, [0.96, 2.4], atol=1e-3)  # with c, and with a
    assert _checks(rep, "d")[1]["overlap"]["status"] == "pass"
    c_checks = [c for c in next(o for o in rep["objects"] if o["id"] == "c")["checks"]]
    overlaps = [c for c in c_checks if c["check"] == "overlap"]
    assert overlaps and overlaps[0]["status"] == "warn"
    assert overlaps[0]["value"] == pytest.approx(0.2, abs=0.01)


def _run(tmp_path, data, *extra):
    path = tmp_path / "reg.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    parser = argparse.ArgumentParser(prog="twin")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["ar", "validate", str(path), *extra])
    return args.func(args)


def test_cli_exit_codes_and_report(tmp_path, capsys):
    good = {"objects": [_obj("a", position=_pos(0.0, 0.0))]}
    assert _run(tmp_path, good) == 0
    assert json.loads(capsys.readouterr().out)["objects"][0]["status"] == "pass"
    bad = {"objects": [_obj("a", position=_pos(0.0, 0.0)), _obj("b", position=_pos(0.1, 0.0))]}
    out = tmp_path / "report.json"
    assert _run(tmp_path, bad, "--report", str(out)) == 1
    assert json.loads(out.read_text())["summary"]["fail"] == 2
    with pytest.raises(UserInputError, match="not valid JSON"):
        _run(tmp_path, "{")
    dup = {"objects": [_obj("a", position=_pos(0, 0)), _obj("a", position=_pos(9, 9))]}
    with pytest.raises(UserInputError, match="unique"):
        _run(tmp_path, dup)
