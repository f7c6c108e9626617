"""Correspondences from a building mask: silhouette alignment against a twin mesh (item 5)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pipeline.ar.camera import Intrinsics, rotation_from_ypr
from pipeline.ar.correct import correct_observation
from pipeline.ar.frames import LocalENU
from pipeline.ar.masks import read_mask
from pipeline.ar.matching import box_triangles
from pipeline.ar.models import Observation
from pipeline.ar.render import RayScene, render
from pipeline.ar.results import PoseProblem
from pipeline.ar.silhouette import align_silhouette
from pipeline.errors import UserInputError

INTR = Intrinsics(1920, 1080, 1500, 1500, 959.5, 539.5)
BOXES = [  # base centre ENU m, [width, depth, height] m, heading deg
    ((-15.0, 55.0, 0.0), (12.0, 10.0, 14.0), 10.0),
    ((8.0, 70.0, 0.0), (16.0, 12.0, 22.0), -5.0),
    ((30.0, 48.0, 0.0), (10.0, 14.0, 9.0), 30.0),
]
FRAME = LocalENU(8.0, 47.0, 400.0)  # the boxes' frame
C_TRUE = np.array([0.0, 0.0, 1.5])
YPR_TRUE = (2.0, 6.0, 0.3)


def _mesh():
    tris = np.vstack([box_triangles(*b) for b in BOXES])
    V = tris.reshape(-1, 3)
    return V, np.arange(len(V)).reshape(-1, 3)


@pytest.fixture(scope="module")
def scene():
    return RayScene(*_mesh())


@pytest.fixture(scope="module")
def observed(scene):
    return render(scene, INTR, rotation_from_ypr(*YPR_TRUE), C_TRUE, 1).mask


class _StubTwin:
    """The Twin interface correct_observation uses: the boxes, placed exactly via ECEF."""

    heights_in_ecef = "ellipsoidal"

    def mesh_enu(self, frame: LocalENU):
        V, T = _mesh()
        return SimpleNamespace(
            vertices=frame.ecef_to_enu(FRAME.enu_to_ecef(V)),
            triangles=T,
            building_index=np.repeat(np.arange(len(BOXES)), 12),
        )


def _observation(tmp_path, mask: np.ndarray, offset, dyaw: float) -> Observation:
    cv2.imwrite(str(tmp_path / "frame_mask.png"), mask.astype(np.uint8) * 255)
    lon, lat, h = FRAME.to_geodetic(C_TRUE + np.asarray(offset, float))
    yaw, pitch, roll = YPR_TRUE
    return Observation.model_validate(
        {
            "camera": {"width": 1920, "height": 1080, "fx": 1500, "fy": 1500, "cx": 959.5,
                       "cy": 539.5},
            "gps": {"lat": float(lat), "lon": float(lon), "h": float(h),
                    "horizontal_sigma_m": 4.0, "vertical_sigma_m": 2.0},
            "orientation": {"yaw_deg": yaw + dyaw, "pitch_deg": pitch, "roll_deg": roll,
                            "heading_sigma_deg": 3.0, "tilt_sigma_deg": 0.5},
            "building_mask": "frame_mask.png",
        }
    )  # fmt: skip


def test_mask_correction_end_to_end(tmp_path, observed):
    """GPS 5.1 m off, compass 3 deg off: corrected within 0.10 m (measured about 0.01 m)."""
    obs = _observation(tmp_path, observed, (4.0, -3.0, 1.0), 3.0)
    res = correct_observation(obs, "auto", base_dir=tmp_path, twin=_StubTwin())
    assert res["status"] == "ok", res.get("detail")
    c = res["corrected"]
    est = FRAME.from_geodetic(c["lon"], c["lat"], c["h"]).reshape(3)
    err_h = float(np.linalg.norm(est[:2] - C_TRUE[:2]))
    assert err_h < 0.10
    assert abs(est[2] - C_TRUE[2]) < 0.10
    # The stated uncertainty is neither absurdly small nor useless.
    assert 0.002 < res["uncertainty"]["horizontal_sigma_m"] < 0.5
    sil = res["silhouette"]
    assert sil["converged"] and sil["mask_iou"] > 0.99 and sil["mask_iou_initial"] < 0.5
    assert res["n_correspondences"] >= 10 and sil["n_edge"] >= 10
    assert len(res["correspondences"]) == res["n_correspondences"]
    assert {"pixel", "world", "kind"} <= set(res["correspondences"][0])
    assert abs(res["heading_correction_deg"] + 3.0) < 0.1


def test_mask_needs_twin(tmp_path, observed):
    obs = _observation(tmp_path, observed, (4.0, -3.0, 1.0), 0.0)
    with pytest.raises(UserInputError, match="--twin"):
        correct_observation(obs, base_dir=tmp_path)


def test_mask_wrong_size_names_file_and_size(tmp_path, observed):
    obs = _observation(tmp_path, observed[::2, ::2], (0.0, 0.0, 0.0), 0.0)
    with pytest.raises(UserInputError) as ei:
        correct_observation(obs, base_dir=tmp_path, twin=_StubTwin())
    msg = str(ei.value)
    assert "frame_mask.png" in msg and "960x540" in msg and "1920x1080" in msg


def test_missing_mask_file(tmp_path):
    with pytest.raises(UserInputError, match="not found"):
        read_mask(tmp_path / "nope.png", 1920, 1080)


def _template(R, C):
    return PoseProblem(
        INTR,
        np.zeros((0, 2)),
        np.zeros((0, 3)),
        R,
        C_gps=C,
        heading_sigma_deg=3.0,
        tilt_sigma_deg=0.5,
        horizontal_sigma_m=4.0,
        vertical_sigma_m=2.0,
    )


def test_empty_mask_refused(scene):
    m = align_silhouette(
        _template(rotation_from_ypr(*YPR_TRUE), C_TRUE), scene, np.zeros((1080, 1920), bool)
    )
    assert m.estimate.refusal == "empty mask" and m.estimate.position_enu is None


def test_twin_out_of_view_refused(scene, observed):
    m = align_silhouette(_template(rotation_from_ypr(182.0, 6.0, 0.3), C_TRUE), scene, observed)
    assert m.estimate.refusal == "no overlap with the twin"
    assert "no twin building" in m.estimate.detail and m.estimate.position_enu is None


def test_non_overlapping_mask_refused(scene):
    # Buildings where the twin has none, beyond any shift the sensor errors allow.
    mask = np.zeros((1080, 1920), bool)
    mask[900:1080, 1700:1920] = True
    m = align_silhouette(_template(rotation_from_ypr(*YPR_TRUE), C_TRUE), scene, mask)
    assert m.estimate.refusal == "no overlap with the twin"
    assert "IoU" in m.estimate.detail and m.estimate.position_enu is None
