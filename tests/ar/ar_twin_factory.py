"""A tiny hand-made twin (OUT folder) for the AR twin tests: known boxes on a known DTM.

Working CRS UTM 32N (EPSG:32632), origin X0, Y0 (~47.0 N, 8.2 E). DTM 200 m x 200 m at 1 m,
orthometric ``H = 400 + 0.01 (x - X0)`` (1 cm/m slope to the east), nodata where
``x - X0 >= 180``. Heights go into ECEF through EGM96 (``orthometric-converted``), like the
sample workflow. Buildings (boxes, ground_z = DTM at their centre, orthometric):

* ``A``: x 50..70, y 50..70, height 10 m
* ``B``: x 100..120, y 50..80, height 20 m
* ``C``: x 20..40, y 150..170, LoD1.3: two blocks split at x = 30 (6 m west, 9 m east) that
  share a coincident internal wall
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyproj
from shapely.geometry import box

from pipeline.ar.frames import GeoidGrid

EGM96 = Path("/usr/share/proj/egm96_15.gtx")
CRS = "EPSG:32632"
X0, Y0 = 440000.0, 5205000.0
BOXES = {"A": (50.0, 50.0, 70.0, 70.0, 10.0), "B": (100.0, 50.0, 120.0, 80.0, 20.0)}
LOD13 = {"C": (20.0, 150.0, 40.0, 170.0, (6.0, 9.0))}
NODATA_FROM_X = 180.0


def dtm_H(dx: float) -> float:
    """Orthometric DTM height (m) at ``x = X0 + dx``."""
    return 400.0 + 0.01 * dx


def to_lonlat(dx: float, dy: float) -> tuple[float, float]:
    t = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    lon, lat = t.transform(X0 + dx, Y0 + dy)
    return float(lon), float(lat)


def build_twin(root: Path, *, ellipsoidal_heights: bool = False) -> Path:
    """Write OUT (twin/, rasters/dtm.tif, manifest.json) under ``root``; returns OUT.

    ``ellipsoidal_heights``: export the same numbers as ellipsoidal heights (no geoid).
    """
    import geopandas as gpd
    import rasterio
    from rasterio.transform import from_origin

    from pipeline.export import ExportParams, export_twin

    out = root / "out"
    (out / "rasters").mkdir(parents=True)
    cols = np.arange(200) + 0.5
    H = np.tile(dtm_H(cols)[None, :], (200, 1)).astype("float32")
    H[:, cols >= NODATA_FROM_X] = -9999.0
    with rasterio.open(
        out / "rasters" / "dtm.tif",
        "w",
        driver="GTiff",
        width=200,
        height=200,
        count=1,
        dtype="float32",
        crs=CRS,
        transform=from_origin(X0, Y0 + 200.0, 1.0, 1.0),
        nodata=-9999.0,
    ) as ds:
        ds.write(H, 1)
    rows = []
    for bid, (x0, y0, x1, y1, h) in BOXES.items():
        rows.append(
            {
                "id": bid,
                "ground_z": dtm_H((x0 + x1) / 2),
                "height": h,
                "roof_type": "flat",
                "geometry": box(X0 + x0, Y0 + y0, X0 + x1, Y0 + y1),
            }
        )
    for bid, (x0, y0, x1, y1, (h_west, h_east)) in LOD13.items():
        g = dtm_H((x0 + x1) / 2)
        xm = (x0 + x1) / 2
        halves = [box(X0 + x0, Y0 + y0, X0 + xm, Y0 + y1), box(X0 + xm, Y0 + y0, X0 + x1, Y0 + y1)]
        parts = [
            {"level": k, "roof_z": g + hh, "height": hh, "area_m2": poly.area, "wkt": poly.wkt}
            for k, (poly, hh) in enumerate(zip(halves, (h_west, h_east), strict=True))
        ]
        rows.append(
            {
                "id": bid,
                "ground_z": g,
                "height": h_east,
                "roof_type": "multi-level",
                "roof_parts": parts,
                "geometry": box(X0 + x0, Y0 + y0, X0 + x1, Y0 + y1),
            }
        )
    frame = gpd.GeoDataFrame(rows, geometry="geometry", crs=CRS)
    export_twin(
        frame,
        out,
        working_crs=CRS,
        vertical_datum=None,
        params=ExportParams(tile_size_m=250.0, heights_ref="ellipsoidal")
        if ellipsoidal_heights
        else ExportParams(tile_size_m=250.0, geoid_grid=EGM96),
    )
    manifest = {"artifacts": {"dtm": "rasters/dtm.tif", "twin_index": "twin/index.json"}}
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def grid_yaw(dx: float, dy: float) -> float:
    """Compass heading (deg) of the UTM +y axis at (dx, dy): boxes aligned with the grid."""
    lon0, lat0 = to_lonlat(dx, dy)
    lon1, lat1 = to_lonlat(dx, dy + 10.0)
    az, _, _ = pyproj.Geod(ellps="WGS84").inv(lon0, lat0, lon1, lat1)
    return float(az % 360.0)


def ellipsoidal(dx: float, dy: float, H: float) -> float:
    lon, lat = to_lonlat(dx, dy)
    return float(GeoidGrid(EGM96).to_ellipsoidal(lon, lat, H))


def obj(oid, dx, dy, *, kind="ground", size=(2.0, 2.0, 2.0), H=None, above=0.0, **kw):
    """An object aligned with the UTM grid at X0 + dx, Y0 + dy; base at orthometric H (default:
    the DTM) + ``above`` m, given as an ellipsoidal height."""
    lon, lat = to_lonlat(dx, dy)
    H = dtm_H(dx) if H is None else H
    return {
        "id": oid,
        "kind": kind,
        "size_m": list(size),
        "yaw_deg": grid_yaw(dx, dy),
        "position": {"lat": lat, "lon": lon, "h": ellipsoidal(dx, dy, H) + above},
        **kw,
    }


def viewpoint(dx, dy, above=1.6):
    lon, lat = to_lonlat(dx, dy)
    return {"lat": lat, "lon": lon, "h": above, "height_ref": "ground"}
