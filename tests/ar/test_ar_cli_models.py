"""Observation/Registrations models and the ``ar correct`` command."""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys

import jsonschema
import numpy as np
import pytest

from pipeline.ar.camera import Intrinsics, PinholeCamera
from pipeline.ar.cli import register
from pipeline.ar.frames import LocalENU
from pipeline.ar.models import Observation, Registrations, load_json_model
from pipeline.errors import UserInputError

R_PAPER = [
    [0.6251356, -0.7805161, 0.0],
    [0.2267000, 0.1815699, -0.9568905],
    [0.7468685, 0.5981863, 0.2904489],
]
P4 = np.array([[21.6, 17.3, 8.4], [25, 10, 0], [18, 22, 15], [30, 15, 12]], float)
GPS = {"lat": 47.0, "lon": 8.0, "h": 400.0}


def _observation(**over) -> dict:
    """The issue's example placed at 47N 8E: GPS is (-5, 5, 0) m from the true camera."""
    enu = LocalENU(GPS["lon"], GPS["lat"], GPS["h"])
    C_true = np.array([5.0, -5.0, 0.0])
    K = Intrinsics(1100, 720, 800, 800, 550, 360)
    uv, _ = PinholeCamera(K, np.array(R_PAPER), C_true).project(P4 + C_true)
    llh = enu.to_geodetic(P4 + C_true)
    obs = {
        "camera": {"width": 1100, "height": 720, "fx": 800, "fy": 800, "cx": 550, "cy": 360},
        "gps": {**GPS, "height_ref": "ellipsoid", "horizontal_sigma_m": 5, "vertical_sigma_m": 3},
        "orientation": {"R_enu_to_camera": R_PAPER, "heading_sigma_deg": 2, "tilt_sigma_deg": 1},
        "correspondences": [
            {"pixel": [float(u), float(v)], "world": {"lat": la, "lon": lo, "h": h}}
            for (u, v), (lo, la, h) in zip(uv, llh, strict=True)
        ],
    }
    obs.update(over)
    return obs


def _run(tmp_path, obs, *extra):
    path = tmp_path / "obs.json"
    path.write_text(obs if isinstance(obs, str) else json.dumps(obs))
    parser = argparse.ArgumentParser(prog="twin")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["ar", "correct", str(path), *extra])
    return args.func(args)


@pytest.mark.parametrize("method", ["auto", "known-rotation", "4dof", "pnp"])
def test_correct_command_recovers_issue_vector(tmp_path, capsys, method):
    code = _run(tmp_path, _observation(), "--method", method)
    out = json.loads(capsys.readouterr().out)
    assert code == 0, out
    assert out["status"] == "ok" and out["method"].startswith(method if method != "auto" else "")
    np.testing.assert_allclose(out["correction_enu_m"], [5, -5, 0], atol=1e-6)
    true = LocalENU(8.0, 47.0, 400.0).to_geodetic([5.0, -5.0, 0.0])
    assert out["corrected"]["lat"] == pytest.approx(true[1], abs=1e-8)
    assert out["corrected"]["lon"] == pytest.approx(true[0], abs=1e-8)
    assert out["uncertainty"]["horizontal_sigma_m"] > 0
    assert out["inliers"] == [0, 1, 2, 3]


def test_paper_method_via_cli(tmp_path, capsys):
    assert _run(tmp_path, _observation(), "--method", "paper") == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "paper" and out["uncertainty"]["covariance_enu_m2"] is None


def test_ypr_orientation_equivalent(tmp_path, capsys):
    from pipeline.ar.camera import ypr_from_rotation

    y, p, r = ypr_from_rotation(R_PAPER)
    ori = {"yaw_deg": y, "pitch_deg": p, "roll_deg": r}
    obs = _observation(orientation={**ori, "heading_sigma_deg": 0.05, "tilt_sigma_deg": 0.05})
    assert _run(tmp_path, obs, "--method", "known-rotation") == 0
    out = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(out["correction_enu_m"], [5, -5, 0], atol=1e-5)


def test_refusal_json_and_exit_1_for_nan_pixel(tmp_path, capsys):
    obs = _observation()
    text = json.dumps(obs).replace(str(obs["correspondences"][1]["pixel"][0]), "NaN", 1)
    assert _run(tmp_path, text) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "refused" and out["refusal"] == "invalid pixels"
    assert out["correction_enu_m"] is None


def test_too_few_correspondences_refused(tmp_path, capsys):
    obs = _observation()
    obs["correspondences"] = obs["correspondences"][:2]
    assert _run(tmp_path, obs, "--method", "pnp") == 1
    assert json.loads(capsys.readouterr().out)["refusal"] == "underdetermined"


def test_swapped_lat_lon_in_range_refused(tmp_path, capsys):
    obs = _observation()
    for c in obs["correspondences"]:
        c["world"]["lat"], c["world"]["lon"] = c["world"]["lon"], c["world"]["lat"]
    assert _run(tmp_path, obs) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["refusal"] == "inconsistent with GPS prior" and "swapped" in out["detail"]


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda o: o["gps"].update(lat=120.0), "gps.lat"),
        (lambda o: o.update(extra_field=1), "extra_field"),
        (lambda o: o.pop("correspondences"), "exactly one"),
        (lambda o: o["orientation"].update(R_enu_to_camera=[[1, 0, 0], [0, 1, 0]]), "orientation"),
    ],
)
def test_invalid_observation_is_user_error(tmp_path, mutate, match):
    obs = _observation()
    mutate(obs)
    with pytest.raises(UserInputError, match=match):
        _run(tmp_path, obs)


def test_non_orthonormal_rotation_is_user_error(tmp_path):
    obs = _observation()
    obs["orientation"]["R_enu_to_camera"] = [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(UserInputError, match="not orthonormal"):
        _run(tmp_path, obs)


def test_unreadable_files_are_user_errors(tmp_path):
    with pytest.raises(UserInputError, match="not valid JSON"):
        _run(tmp_path, "{not json")
    with pytest.raises(UserInputError, match="cannot read"):
        load_json_model(tmp_path / "missing.json", Observation)


def test_orthometric_heights_need_a_geoid(tmp_path, capsys):
    obs = _observation()
    obs["gps"]["height_ref"] = "orthometric"
    with pytest.raises(UserInputError, match="proj-data"):
        _run(tmp_path, obs)
    # With a constant 50 m geoid and every height orthometric, the geometry is unchanged.
    grid = tmp_path / "g.gtx"
    grid.write_bytes(
        struct.pack(">4d2i", 46.0, 7.0, 1.0, 1.0, 3, 3) + np.full(9, 50.0, ">f4").tobytes()
    )
    for c in obs["correspondences"]:
        c["world"]["height_ref"] = "orthometric"
    assert _run(tmp_path, obs, "--geoid", str(grid), "--method", "known-rotation") == 0
    out = json.loads(capsys.readouterr().out)
    assert out["gps"]["h"] == pytest.approx(450.0, abs=1e-3)
    assert out["corrected"]["h_orthometric"] == pytest.approx(400.0, abs=1e-3)
    # Raising every point 50 m along its own ellipsoid normal (normals 30 m apart differ by
    # ~5e-6 rad) moves the scene by ~2e-4 m: the correction is the same to that level.
    np.testing.assert_allclose(out["correction_enu_m"], [5, -5, 0], atol=5e-4)


def test_json_schemas_generate_and_validate():
    schema = Observation.model_json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(_observation(), schema)
    bad = _observation()
    bad["gps"]["lat"] = 95.0
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)
    reg_schema = Registrations.model_json_schema()
    jsonschema.Draft202012Validator.check_schema(reg_schema)


def test_registrations_model():
    ok = {
        "objects": [
            {
                "id": "balloon",
                "kind": "airborne",
                "size_m": [4, 4, 6],
                "yaw_deg": 0,
                "position": {"lat": 47.0, "lon": 8.0, "h": 30, "height_ref": "ground"},
            },
            {
                "id": "sign",
                "kind": "facade",
                "size_m": [2, 0.2, 1],
                "three_point": {
                    "object_points": [[0, 0, 0], [2, 0, 0], [0, 0, 1]],
                    "world_points": [{"lat": 47.0, "lon": 8.0, "h": 410}] * 3,
                },
            },
        ]
    }
    reg = Registrations.model_validate(ok)
    assert reg.objects[1].three_point is not None
    bad = json.loads(json.dumps(ok))
    bad["objects"][0]["three_point"] = bad["objects"][1]["three_point"]
    with pytest.raises(ValueError, match="exactly one"):
        Registrations.model_validate(bad)


def test_library_import_is_light():
    code = (
        "import sys, pipeline.ar, pipeline.ar.cli; "
        "heavy = [m for m in ('rasterio', 'dask', 'geopandas', 'torch', 'onnxruntime', "
        "'pipeline.stages', 'pipeline.runner') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_empty_correspondences_refused(tmp_path, capsys):
    assert _run(tmp_path, _observation(correspondences=[])) == 1
    assert json.loads(capsys.readouterr().out)["refusal"] == "underdetermined"


def test_output_example(tmp_path, capsys):
    assert _run(tmp_path, _observation()) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "status",
        "method",
        "corrected",
        "correction_enu_m",
        "heading_correction_deg",
        "inliers",
        "reprojection_rms_px",
        "uncertainty",
        "notes",
        "gps",
    ):
        assert key in out
    assert any("auto picked" in n for n in out["notes"])
