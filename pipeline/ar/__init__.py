"""AR correction and placement against the twin (issue 8), usable as a library.

Depends only on numpy, scipy, pyproj, pydantic and opencv-python-headless; importing it does
not import the pipeline's stages. Reading a twin adds pygltflib (and rasterio for its DTM);
ray casting (building masks, penetration, visibility) adds open3d, imported when first used.

Modules: :mod:`~pipeline.ar.frames` (geodetic/ECEF/ENU, geoid), :mod:`~pipeline.ar.camera`
(intrinsics, rotations, projection), :mod:`~pipeline.ar.paper` (the paper's estimator),
:mod:`~pipeline.ar.estimators` (known-rotation, 4dof, pnp, auto), :mod:`~pipeline.ar.three_point`
(Umeyama/Kabsch registration), :mod:`~pipeline.ar.models` (JSON formats),
:mod:`~pipeline.ar.matching` (corner correspondences), :mod:`~pipeline.ar.silhouette`
(correspondences from a building mask aligned to the twin), :mod:`~pipeline.ar.twin` (the
exported twin as an AR client reads it), :mod:`~pipeline.ar.validate` and
:mod:`~pipeline.ar.twin_checks` (registration checks), :mod:`~pipeline.ar.place` (nearest
passing position), :mod:`~pipeline.ar.correct` (Observation -> result) and
:mod:`~pipeline.ar.cli`.
"""

from __future__ import annotations

from pipeline.ar.camera import (
    Intrinsics,
    PinholeCamera,
    check_rotation,
    rotation_from_ypr,
    ypr_from_rotation,
)
from pipeline.ar.estimators import METHODS, choose_method, estimate
from pipeline.ar.frames import GeoidGrid, LocalENU, ellipsoidal_height
from pipeline.ar.matching import CornerMatch, match_corners
from pipeline.ar.models import Observation, Registrations
from pipeline.ar.paper import paper_correction
from pipeline.ar.results import PoseEstimate, PoseProblem
from pipeline.ar.three_point import Registration, RegistrationError, register_points
from pipeline.ar.validate import validate_registrations

__all__ = [
    "METHODS",
    "CornerMatch",
    "GeoidGrid",
    "Intrinsics",
    "LocalENU",
    "Observation",
    "PinholeCamera",
    "PoseEstimate",
    "PoseProblem",
    "Registration",
    "RegistrationError",
    "Registrations",
    "check_rotation",
    "choose_method",
    "ellipsoidal_height",
    "estimate",
    "paper_correction",
    "register_points",
    "rotation_from_ypr",
    "match_corners",
    "validate_registrations",
    "ypr_from_rotation",
]
