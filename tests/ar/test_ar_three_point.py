"""Three-point (Umeyama/Kabsch) registration."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.ar.camera import exp_so3
from pipeline.ar.three_point import RegistrationError, register_points

OBJ = np.array([[0, 0, 0], [4, 0, 0], [0, 3, 0], [0, 0, 2], [4, 3, 2]], float)


def _truth(scale=1.0):
    R = exp_so3([0.02, -0.01, 0.7])
    t = np.array([120.0, -40.0, 3.0])
    return R, t, scale * OBJ @ R.T + t


@pytest.mark.parametrize("scale", [1.0, 2.5])
def test_exact_similarity_recovered(scale):
    R, t, world = _truth(scale)
    reg = register_points(OBJ, world)
    np.testing.assert_allclose(reg.R, R, atol=1e-10)
    np.testing.assert_allclose(reg.t, t, atol=1e-9)
    assert reg.scale == pytest.approx(scale, rel=1e-12)
    assert reg.max_m < 1e-9 and reg.redundancy == 8 and not reg.warnings
    up = R @ np.array([0.0, 0.0, 1.0])  # the object's z axis in the world
    assert reg.tilt_deg == pytest.approx(np.degrees(np.arccos(up[2])), abs=1e-9)
    np.testing.assert_allclose(reg.apply(OBJ), world, atol=1e-9)


def test_rigid_reports_residuals_of_a_bad_point():
    R, t, world = _truth()
    world[2] += [0.3, 0.0, 0.0]
    reg = register_points(OBJ, world, with_scale=False)
    assert reg.scale == 1.0
    assert reg.max_m > 0.15 and reg.rms_m > 0.05
    assert int(np.argmax(reg.residuals_m)) == 2


def test_three_points_warn():
    R, t, world = _truth()
    reg = register_points(OBJ[:3], world[:3])
    assert reg.max_m < 1e-9
    assert any("little redundancy" in w for w in reg.warnings)


def test_yaw_convention():
    # Object +y rotated to point east: heading 90 deg (rotation of -90 deg about up).
    world = OBJ @ exp_so3([0, 0, -np.pi / 2]).T
    assert register_points(OBJ, world).yaw_deg == pytest.approx(90.0)


@pytest.mark.parametrize("which", ["object", "world"])
def test_collinear_refused(which):
    line = np.array([[0, 0, 0], [1, 1, 0], [2, 2, 0.001]], float)
    other = np.array([[0, 0, 0], [3, 0, 0], [0, 3, 0]], float)
    a, b = (line, other) if which == "object" else (other, line)
    with pytest.raises(RegistrationError, match="collinear"):
        register_points(a, b)


def test_mirror_refused_with_four_points():
    R, t, world = _truth()
    mirrored = world * np.array([1.0, -1.0, 1.0])  # a left-handed world
    with pytest.raises(RegistrationError, match="mirror"):
        register_points(OBJ, mirrored)


@pytest.mark.parametrize(
    ("obj", "world"),
    [(OBJ[:2], OBJ[:2]), (OBJ, OBJ[:4]), (np.full((3, 3), np.nan), OBJ[:3])],
)
def test_bad_input_refused(obj, world):
    with pytest.raises(RegistrationError):
        register_points(obj, world)
