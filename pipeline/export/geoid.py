"""Which heights go into ECEF: orthometric -> ellipsoidal through a PROJ geoid grid.

ECEF (EPSG:4978) and 3D Tiles need WGS 84 ellipsoidal heights; survey heights are usually
orthometric (NAP, IGN69, KGD2002, EGM96...). The difference (geoid undulation N, h = H + N)
reaches +-100 m, so a silent mix makes models float or sink. Exactly one of these holds:

* input heights are ellipsoidal (``heights_ref="ellipsoidal"``, or a vertical datum saying
  so): used as they are;
* orthometric with a geoid grid (``ExportParams.geoid_grid``): converted, ``h = H + N``;
* orthometric without a grid and ``accept_orthometric=True``: used unconverted, and the index
  says ``"orthometric-unconverted"``;
* otherwise: :class:`GeoidRequiredError`, saying how to provide a grid.

The grid maths is :class:`pipeline.ar.frames.GeoidGrid` (PROJ ``vgridshift``), shared with the
AR module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.frames import GeoidGrid
from pipeline.errors import UserInputError
from pipeline.export.params import ExportParams

HeightsInEcef = Literal["ellipsoidal", "orthometric-converted", "orthometric-unconverted"]

_ELLIPSOIDAL_NAMES = {"ellipsoidal", "ellipsoid", "epsg:4979", "wgs84", "wgs 84", "epsg:4326"}

GEOID_HELP = (
    "the building heights are orthometric (vertical datum {datum}) and the 3D tiles need "
    "WGS 84 ellipsoidal heights: give a PROJ geoid grid (export parameter geoid_grid, e.g. "
    "/usr/share/proj/egm96_15.gtx from the Debian package proj-data: apt-get install "
    "proj-data; or your national geoid grid, e.g. nl_nsgi_nlgeo2018.tif, fr_ign_RAF20.tif), "
    "or set heights_ref: ellipsoidal if they already are, or accept_orthometric: true to "
    "place them unconverted (models then sit N metres off the ellipsoid)"
)


class GeoidRequiredError(UserInputError):
    """Orthometric heights, no geoid grid, and no explicit acceptance."""


@dataclass(frozen=True)
class HeightModel:
    """How working-CRS heights become WGS 84 ellipsoidal heights.

    Attributes
    ----------
    vertical_datum:
        The input heights' datum as given (``None``: not stated).
    input_ref:
        ``"orthometric"`` or ``"ellipsoidal"``.
    in_ecef:
        What the ECEF / GLB heights are (see module docstring).
    geoid:
        The grid, when converting.
    geoid_model:
        Name recorded in the index (``None`` without a grid).
    """

    vertical_datum: str | None
    input_ref: Literal["orthometric", "ellipsoidal"]
    in_ecef: HeightsInEcef
    geoid: GeoidGrid | None = None
    geoid_model: str | None = None

    @property
    def geoid_path(self) -> Path | None:
        return self.geoid.path if self.geoid is not None else None

    def to_ellipsoidal(self, lon: ArrayLike, lat: ArrayLike, z: ArrayLike) -> NDArray:
        """Input heights (m) at (lon, lat) degrees -> the heights placed in ECEF (m)."""
        if self.geoid is not None:
            return self.geoid.to_ellipsoidal(lon, lat, z)
        return np.asarray(z, dtype=float)

    def to_input(self, lon: ArrayLike, lat: ArrayLike, h: ArrayLike) -> NDArray:
        """Inverse of :meth:`to_ellipsoidal` (for round-trip checks and AR clients)."""
        if self.geoid is not None:
            return self.geoid.to_orthometric(lon, lat, h)
        return np.asarray(h, dtype=float)


def resolve_height_model(vertical_datum: str | None, params: ExportParams) -> HeightModel:
    """Decide, once per export, how heights are placed in ECEF.

    Raises
    ------
    GeoidRequiredError
        Orthometric heights without ``geoid_grid`` and without ``accept_orthometric``.
    UserInputError
        The grid is missing or PROJ cannot read it (from :class:`GeoidGrid`).
    """
    ref = params.heights_ref
    if ref == "auto":
        named = (vertical_datum or "").strip().lower()
        ref = "ellipsoidal" if named in _ELLIPSOIDAL_NAMES else "orthometric"
    if ref == "ellipsoidal":
        return HeightModel(vertical_datum, "ellipsoidal", "ellipsoidal")
    if params.geoid_grid is not None:
        grid = GeoidGrid(Path(params.geoid_grid))
        name = params.geoid_model or Path(params.geoid_grid).stem
        return HeightModel(vertical_datum, "orthometric", "orthometric-converted", grid, name)
    if params.accept_orthometric:
        return HeightModel(vertical_datum, "orthometric", "orthometric-unconverted")
    raise GeoidRequiredError(
        GEOID_HELP.format(datum=vertical_datum or "not stated"), field="export.geoid_grid"
    )
