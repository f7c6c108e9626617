"""Pydantic v2 models of the AR JSON formats: Observation (``twin ar correct``) and Registrations.

Angles are degrees, lengths metres, pixels (u right, v down, OpenCV origin). Latitude and
longitude are WGS 84 degrees; every height says what it is relative to (``height_ref``).
JSON Schemas: ``Observation.model_json_schema()``, ``Registrations.model_json_schema()``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import InputDataError, InputIOError

Lat = Annotated[float, Field(ge=-90.0, le=90.0, description="WGS 84 latitude, degrees")]
Lon = Annotated[float, Field(ge=-180.0, le=360.0, description="WGS 84 longitude, degrees")]
Positive = Annotated[float, Field(gt=0.0)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Camera(_Strict):
    """Pinhole intrinsics in pixels; distortion in OpenCV order (k1, k2, p1, p2[, k3[, k4-k6]])."""

    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]
    fx: Positive
    fy: Positive
    cx: float
    cy: float
    distortion: list[float] | None = Field(default=None, min_length=4, max_length=8)


class Gps(_Strict):
    """GNSS fix of the camera and its 1-sigma accuracy (per horizontal axis, and vertical)."""

    lat: Lat
    lon: Lon
    h: float = Field(description="height, metres, relative to height_ref")
    height_ref: Literal["ellipsoid", "orthometric"] = "ellipsoid"
    horizontal_sigma_m: Positive = 5.0
    vertical_sigma_m: Positive = 3.0


class OrientationMatrix(_Strict):
    """World-to-camera rotation: rows = camera x (right), y (down), z (forward) in local ENU."""

    R_enu_to_camera: Annotated[
        list[Annotated[list[float], Field(min_length=3, max_length=3)]],
        Field(min_length=3, max_length=3),
    ]
    heading_sigma_deg: Positive = 5.0
    tilt_sigma_deg: Positive = 1.0


class OrientationYPR(_Strict):
    """Yaw = compass heading of the optical axis (clockwise from north), pitch up, roll right-down.

    Z-Y-X aerospace angles; see :mod:`pipeline.ar.camera` for the exact convention.
    """

    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    heading_sigma_deg: Positive = 5.0
    tilt_sigma_deg: Positive = 1.0


class WorldPoint(_Strict):
    """A geodetic point (degrees, metres)."""

    lat: Lat
    lon: Lon
    h: float
    height_ref: Literal["ellipsoid", "orthometric"] = "ellipsoid"


class Correspondence(_Strict):
    """A twin point and the pixel where the camera sees it (NaN pixels are refused later)."""

    pixel: tuple[float, float]
    world: WorldPoint


class CameraHeight(_Strict):
    """A known camera height (e.g. DTM height + device height): 1 correspondence suffices."""

    h: float
    height_ref: Literal["ellipsoid", "orthometric"] = "ellipsoid"
    sigma_m: Positive = 0.2


class Observation(_Strict):
    """One camera frame to correct: intrinsics, sensor pose, and 2D-3D correspondences.

    Exactly one of ``correspondences`` and ``building_mask``: a PNG (or any 8/16-bit image
    OpenCV reads), building = non-zero, ``camera.width`` x ``camera.height`` pixels, path
    relative to the Observation file; it is matched against the twin (``--twin OUT``) by
    silhouette alignment (:mod:`pipeline.ar.silhouette`).
    """

    camera: Camera
    gps: Gps
    orientation: OrientationMatrix | OrientationYPR
    correspondences: list[Correspondence] | None = None
    building_mask: str | None = Field(
        default=None,
        description="building segmentation mask of the frame (PNG, building = non-zero, camera "
        "width x height px), path relative to this file; needs the twin (--twin OUT)",
    )
    pixel_sigma_px: Positive = 1.0
    camera_height: CameraHeight | None = None
    geoid_grid: str | None = Field(
        default=None, description="PROJ geoid grid path for orthometric heights"
    )

    @model_validator(mode="after")
    def _one_source(self) -> Observation:
        if (self.correspondences is None) == (self.building_mask is None):
            raise ValueError("give exactly one of 'correspondences' and 'building_mask'")
        return self


class Position(_Strict):
    """Where an object's base centre is.

    Latitude/longitude are not range-checked here: ``ar validate`` reports a swapped or
    out-of-range coordinate per object instead of rejecting the whole file.
    """

    lat: float
    lon: float
    h: float
    height_ref: Literal["ellipsoid", "orthometric", "ground"] = "ellipsoid"


class RegWorldPoint(_Strict):
    """A registration's world point; ranges are checked per object by ``ar validate``."""

    lat: float
    lon: float
    h: float
    height_ref: Literal["ellipsoid", "orthometric", "ground"] = "ellipsoid"


class ThreePoint(_Strict):
    """Object-frame points (m; x right, y forward, z up) and the world points they go to."""

    object_points: Annotated[
        list[Annotated[list[float], Field(min_length=3, max_length=3)]], Field(min_length=3)
    ]
    world_points: Annotated[list[RegWorldPoint], Field(min_length=3)]

    @model_validator(mode="after")
    def _paired(self) -> ThreePoint:
        if len(self.object_points) != len(self.world_points):
            raise ValueError("object_points and world_points must have the same length")
        return self


class Viewpoint(_Strict):
    """A viewpoint for the visibility check (degrees, metres)."""

    lat: float
    lon: float
    h: float
    height_ref: Literal["ellipsoid", "orthometric", "ground"] = "ellipsoid"


class RegisteredObject(_Strict):
    """A virtual object: bounding box [width, depth, height] m, origin at the centre of its base.

    ``yaw_deg``: compass heading of the object's +y (depth) axis, clockwise from north.
    """

    id: str
    kind: Literal["ground", "airborne", "facade", "roof"]
    size_m: tuple[Positive, Positive, Positive]
    yaw_deg: float = 0.0
    position: Position | None = None
    three_point: ThreePoint | None = None
    viewpoints: list[Viewpoint] | None = None

    @model_validator(mode="after")
    def _one_placement(self) -> RegisteredObject:
        if (self.position is None) == (self.three_point is None):
            raise ValueError("give exactly one of 'position' and 'three_point'")
        return self


class Registrations(_Strict):
    """AR object registrations to validate against the twin."""

    objects: list[RegisteredObject]
    geoid_grid: str | None = None

    @model_validator(mode="after")
    def _unique_ids(self) -> Registrations:
        ids = [o.id for o in self.objects]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"object ids must be unique; repeated: {dup}")
        return self


def load_json_model(path: str | Path, model: type[BaseModel]) -> BaseModel:
    """Read and validate a JSON file; errors name the file and the field.

    Raises
    ------
    InputIOError
        The file cannot be read.
    InputDataError
        Not JSON, or it does not match ``model``.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputIOError(f"cannot read: {exc.strerror or exc}", path=p) from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputDataError(f"not valid JSON: {exc}", path=p) from exc
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise InputDataError(f"{err['msg']}{more}", path=p, field=loc or None) from exc
