"""``twin ar correct OBSERVATION --twin OUT`` with a building mask, on a real exported twin."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from ar.ar_twin_factory import EGM96, dtm_H, ellipsoidal, grid_yaw, to_lonlat

from pipeline.ar.camera import Intrinsics, rotation_from_ypr
from pipeline.ar.frames import LocalENU
from pipeline.ar.render import RayScene, render
from pipeline.ar.twin import Twin
from pipeline.cli import main

pytestmark = pytest.mark.skipif(not EGM96.is_file(), reason="apt-get install -y proj-data")

INTR = Intrinsics(1920, 1080, 1500, 1500, 959.5, 539.5)
CAMERA_DXY = (85.0, 5.0)  # working-CRS offset of the true camera; buildings A and B ahead


def _frame_from_true_pose(tmp_path, out):
    """Render the twin's mask from the true camera (1.5 m above the DTM, looking grid-north)."""
    dx, dy = CAMERA_DXY
    lon, lat = to_lonlat(dx, dy)
    h = ellipsoidal(dx, dy, dtm_H(dx) + 1.5)
    frame = LocalENU(lon, lat, h)
    mesh = Twin.open(out).mesh_enu(frame)
    ypr = (grid_yaw(dx, dy), 4.0, 0.0)
    mask = render(
        RayScene(mesh.vertices, mesh.triangles), INTR, rotation_from_ypr(*ypr), np.zeros(3), 1
    ).mask
    assert mask.mean() > 0.05  # both buildings in view
    cv2.imwrite(str(tmp_path / "mask.png"), mask.astype(np.uint8) * 255)
    return frame, ypr


def test_correct_with_building_mask_and_twin(out, tmp_path, capsys):
    frame, (yaw, pitch, roll) = _frame_from_true_pose(tmp_path, out)
    lon, lat, h = frame.to_geodetic(np.array([4.0, -3.0, 1.0]))  # GPS 5 m off, 1 m up
    observation = {
        "camera": {"width": 1920, "height": 1080, "fx": 1500, "fy": 1500, "cx": 959.5,
                   "cy": 539.5},
        "gps": {"lat": float(lat), "lon": float(lon), "h": float(h),
                "horizontal_sigma_m": 4.0, "vertical_sigma_m": 2.0},
        "orientation": {"yaw_deg": yaw + 2.0, "pitch_deg": pitch, "roll_deg": roll,
                        "heading_sigma_deg": 3.0, "tilt_sigma_deg": 0.5},
        "building_mask": "mask.png",
    }  # fmt: skip
    path = tmp_path / "observation.json"
    path.write_text(json.dumps(observation))
    assert main(["ar", "correct", str(path), "--twin", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    c = res["corrected"]
    est = frame.from_geodetic(c["lon"], c["lat"], c["h"]).reshape(3)
    assert np.hypot(est[0], est[1]) < 0.10 and abs(est[2]) < 0.10  # true camera at the origin
    assert abs(res["heading_correction_deg"] + 2.0) < 0.1
    assert res["silhouette"]["mask_iou"] > 0.98


def test_mask_without_twin_is_a_user_error(out, tmp_path, capsys):
    _frame_from_true_pose(tmp_path, out)
    observation = {
        "camera": {"width": 1920, "height": 1080, "fx": 1500, "fy": 1500, "cx": 959.5,
                   "cy": 539.5},
        "gps": {"lat": 47.0, "lon": 8.2, "h": 450.0},
        "orientation": {"yaw_deg": 0.0, "pitch_deg": 0.0, "roll_deg": 0.0},
        "building_mask": "mask.png",
    }  # fmt: skip
    path = tmp_path / "observation.json"
    path.write_text(json.dumps(observation))
    assert main(["ar", "correct", str(path)]) == 2
    assert "--twin" in capsys.readouterr().err
