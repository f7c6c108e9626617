"""Tile frames: working CRS -> WGS 84 -> ECEF -> local east-north-up (ENU), and back.

Reuses :mod:`pipeline.ar.frames` (geodetic <-> ECEF, the ENU rotation). Conventions:

* tile frame = ENU at the tile origin (x east, y north, z up along the ellipsoid normal, m);
  this is the frame of the 3D Tiles ``transform`` (local -> ECEF), z-up;
* glTF is y-up: a glTF position ``(X, Y, Z) = (e, u, -n)``; 3D Tiles runtimes rotate glTF
  y-up to z-up before applying the tile transform (3D Tiles 1.1, "glTF transforms"), so the
  content lands on ``(e, n, u)`` of the tile frame. The rotation is proper (det +1), so
  counter-clockwise winding seen from outside is preserved.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pyproj
from numpy.typing import ArrayLike, NDArray

from pipeline.ar.frames import ecef_to_enu_rotation, ecef_to_geodetic, geodetic_to_ecef
from pipeline.errors import CRSError
from pipeline.export.geoid import HeightModel


@lru_cache(maxsize=16)
def working_to_lonlat(crs: str) -> pyproj.Transformer:
    """Horizontal transformer: working CRS (x, y metres) -> (lon, lat) degrees, always_xy.

    A compound working CRS contributes its horizontal part; heights are handled by
    :class:`~pipeline.export.geoid.HeightModel`, never by PROJ here.
    """
    try:
        c = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise CRSError(f"unknown working CRS {crs!r}: {exc}", field="working_crs") from exc
    if c.is_compound:
        c = next(s for s in c.sub_crs_list if not s.is_vertical)
    if not c.is_projected:
        raise CRSError(
            f"the working CRS must be projected in metres, got {c.name!r}", field="working_crs"
        )
    return pyproj.Transformer.from_crs(c, "EPSG:4326", always_xy=True)


def gltf_from_enu(enu: NDArray) -> NDArray:
    """ENU (e, n, u) -> glTF y-up (e, u, -n)."""
    e = np.asarray(enu)
    return np.stack([e[..., 0], e[..., 2], -e[..., 1]], axis=-1)


def enu_from_gltf(xyz: NDArray) -> NDArray:
    """glTF y-up (X, Y, Z) -> ENU (X, -Z, Y)."""
    g = np.asarray(xyz)
    return np.stack([g[..., 0], -g[..., 2], g[..., 1]], axis=-1)


@dataclass(frozen=True)
class TileFrame:
    """ENU frame of one tile: origin longitude, latitude (degrees) and ellipsoidal height (m)."""

    lon: float
    lat: float
    h: float

    @property
    def rotation(self) -> NDArray[np.float64]:
        """ECEF -> ENU rotation (rows: east, north, up unit vectors in ECEF)."""
        return ecef_to_enu_rotation(self.lon, self.lat)

    @property
    def origin_ecef(self) -> NDArray[np.float64]:
        return geodetic_to_ecef(self.lon, self.lat, self.h)

    def transform(self) -> list[float]:
        """3D Tiles ``transform``: 4x4 local ENU -> ECEF, column-major, 16 numbers."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T  # columns: east, north, up
        m[:3, 3] = self.origin_ecef
        return [float(v) for v in m.T.reshape(-1)]

    def from_geodetic(self, lon: ArrayLike, lat: ArrayLike, h: ArrayLike) -> NDArray:
        """(lon, lat degrees, ellipsoidal h m) -> ENU (m), shape (n, 3)."""
        ecef = geodetic_to_ecef(lon, lat, h)
        return (ecef - self.origin_ecef) @ self.rotation.T

    def up_vectors(self, lon: ArrayLike, lat: ArrayLike) -> NDArray:
        """Ellipsoid normals at (lon, lat) expressed in this ENU frame, shape (n, 3)."""
        lam, phi = np.radians(np.asarray(lon, float)), np.radians(np.asarray(lat, float))
        up_ecef = np.stack(
            [np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)], axis=-1
        )
        return up_ecef @ self.rotation.T

    def to_geodetic(self, enu: ArrayLike) -> NDArray:
        """ENU (m) -> (lon, lat degrees, ellipsoidal h m), shape (n, 3)."""
        ecef = np.asarray(enu, float) @ self.rotation + self.origin_ecef
        return ecef_to_geodetic(ecef)


def lonlat_of(crs: str, x: ArrayLike, y: ArrayLike) -> tuple[NDArray, NDArray]:
    """Working-CRS (x, y) metres -> (lon, lat) degrees."""
    lon, lat = working_to_lonlat(crs).transform(np.asarray(x, float), np.asarray(y, float))
    return np.asarray(lon, float), np.asarray(lat, float)


def working_from_enu(
    frame: TileFrame, enu: ArrayLike, crs: str, heights: HeightModel
) -> NDArray[np.float64]:
    """ENU (m) -> working CRS (x, y m) and input-datum height (m), shape (n, 3)."""
    llh = frame.to_geodetic(enu)
    x, y = working_to_lonlat(crs).transform(
        llh[:, 0], llh[:, 1], direction=pyproj.enums.TransformDirection.INVERSE
    )
    z = heights.to_input(llh[:, 0], llh[:, 1], llh[:, 2])
    return np.stack([x, y, z], axis=-1)
