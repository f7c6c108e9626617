"""Corner matching: twin box corners vs detected corner pixels, with occlusion."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.ar.camera import Intrinsics, PinholeCamera, rotation_from_ypr
from pipeline.ar.matching import box_corners, box_triangles, match_corners, visible
from pipeline.ar.results import PoseProblem

INTR = Intrinsics(1920, 1080, 1500, 1500, 959.5, 539.5)
BOXES = [  # base centre ENU m, [width, depth, height] m, heading deg
    ((-15.0, 55.0, 0.0), (12.0, 10.0, 14.0), 10.0),
    ((8.0, 70.0, 0.0), (16.0, 12.0, 22.0), -5.0),
    ((30.0, 48.0, 0.0), (10.0, 14.0, 9.0), 30.0),
]


def _twin():
    corners = np.vstack([box_corners(*b) for b in BOXES])
    tris = np.vstack([box_triangles(*b) for b in BOXES])
    return corners, tris


def test_occlusion_hides_back_corners():
    corners, tris = _twin()
    cam = PinholeCamera(INTR, rotation_from_ypr(0.0, 5.0, 0.0), [0.0, 0.0, 1.5])
    vis_all, _ = visible(cam, corners)
    vis, _ = visible(cam, corners, tris)
    assert vis_all.sum() > vis.sum() > 0
    # A box's far bottom corners are behind its own front faces.
    far_bottom = np.flatnonzero((corners[:, 2] == 0.0) & (corners[:, 1] > 60.0))
    assert not np.all(vis[far_bottom])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_match_corners_recovers_pose(seed):
    rng = np.random.default_rng(seed)
    corners, tris = _twin()
    C_true = np.array([0.0, 0.0, 1.5])
    R_true = rotation_from_ypr(2.0, 6.0, 0.3)
    cam = PinholeCamera(INTR, R_true, C_true)
    vis, uv = visible(cam, corners, tris)
    truth = np.flatnonzero(vis)
    truth = truth[rng.permutation(len(truth))[: len(truth) - 1]]  # one corner not detected
    det = uv[truth] + rng.normal(0, 1.0, (len(truth), 2))
    spurious = rng.uniform([0, 0], [1920, 1080], (3, 2))
    det = np.vstack((det, spurious))
    prob = PoseProblem(
        INTR,
        np.zeros((0, 2)),
        np.zeros((0, 3)),
        rotation_from_ypr(5.0, 6.0, 0.3),
        C_gps=C_true + [4.0, -3.0, 1.0],
        heading_sigma_deg=3.0,
        tilt_sigma_deg=0.5,
        horizontal_sigma_m=4.0,
        vertical_sigma_m=2.0,
    )
    m = match_corners(prob, corners, det, triangles=tris)
    assert m.estimate.ok, (m.estimate.detail, m.notes)
    good = m.pixel_index < len(truth)
    # Every match is right, and most detected true corners are matched.
    np.testing.assert_array_equal(m.corner_index[good], truth[m.pixel_index[good]])
    assert not np.any(~good)
    assert good.sum() >= len(truth) - 2
    assert np.linalg.norm(m.estimate.position_enu[:2] - C_true[:2]) < 0.3
