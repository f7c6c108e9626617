"""Point sampling of a DTM GeoTIFF/COG for :class:`pipeline.ar.twin.Twin` (rasterio, lazily).

Queries are WGS 84 (lon, lat) degrees; values are the raster's heights (m, the twin's working
vertical datum), NaN for nodata or outside the raster.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputDataError


class DtmError(InputDataError):
    """The DTM cannot be read (names the file)."""


class DtmReader:
    """Point sampling of the DTM COG (rasterio imported lazily).

    Only the pixels a query needs are read: the window around the query points when it is
    small, else the 256 x 256 blocks that hold them, so a large survey's DTM is never loaded
    whole. Values are float64 with nodata -> NaN.
    """

    BLOCK = 256
    MAX_WINDOW_PX = 2048 * 2048

    def __init__(self, path: Path) -> None:
        import pyproj
        import rasterio

        self.path = path
        try:
            with rasterio.open(path) as ds:
                self.transform = ds.transform
                self.shape = (ds.height, ds.width)
                crs = ds.crs.to_wkt()
        except rasterio.errors.RasterioError as exc:
            raise DtmError(f"cannot read the DTM: {exc}", path=path) from exc
        self._to_crs = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)

    def _fetch(self, rows: NDArray, cols: NDArray) -> NDArray[np.float64]:
        """DTM values at integer pixel (rows, cols) inside the raster (NaN for nodata)."""
        import rasterio
        from rasterio.windows import Window

        out = np.full(rows.shape, np.nan)
        if rows.size == 0:
            return out
        try:
            with rasterio.open(self.path) as ds:
                r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
                if (r1 - r0) * (c1 - c0) <= self.MAX_WINDOW_PX:
                    groups = [(np.ones(rows.shape, bool), r0, r1, c0, c1)]
                else:
                    key = (rows // self.BLOCK) * (cols.max() // self.BLOCK + 1) + cols // self.BLOCK
                    groups = []
                    for k in np.unique(key):
                        sel = key == k
                        br, bc = rows[sel][0] // self.BLOCK, cols[sel][0] // self.BLOCK
                        groups.append(
                            (sel, br * self.BLOCK, min((br + 1) * self.BLOCK, self.shape[0]),
                             bc * self.BLOCK, min((bc + 1) * self.BLOCK, self.shape[1]))
                        )  # fmt: skip
                for sel, ra, rb, ca, cb in groups:
                    win = Window(int(ca), int(ra), int(cb - ca), int(rb - ra))
                    data = ds.read(1, window=win, masked=True).astype(np.float64).filled(np.nan)
                    out[sel] = data[rows[sel] - ra, cols[sel] - ca]
        except rasterio.errors.RasterioError as exc:
            raise DtmError(f"cannot read the DTM: {exc}", path=self.path) from exc
        return out

    def sample(self, lon: NDArray, lat: NDArray, *, bilinear: bool) -> NDArray[np.float64]:
        x, y = self._to_crs.transform(lon, lat)
        inv = ~self.transform
        col, row = inv * (np.asarray(x, float), np.asarray(y, float))
        col, row = np.asarray(col) - 0.5, np.asarray(row) - 0.5  # pixel-centre coordinates
        h, w = self.shape
        out = np.full(np.shape(col), np.nan)
        inside = (col >= -0.5) & (col < w - 0.5) & (row >= -0.5) & (row < h - 0.5)
        if not inside.any():
            return out
        c, r = col[inside], row[inside]
        rn = np.round(r).astype(int).clip(0, h - 1)
        cn = np.round(c).astype(int).clip(0, w - 1)
        if not bilinear:
            out[inside] = self._fetch(rn, cn)
            return out
        c0 = np.floor(c).clip(0, max(w - 2, 0)).astype(int)
        r0 = np.floor(r).clip(0, max(h - 2, 0)).astype(int)
        fc, fr = (c - c0).clip(0, 1), (r - r0).clip(0, 1)
        c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
        n = len(c)
        vals = self._fetch(
            np.concatenate([r0, r0, r1, r1, rn]), np.concatenate([c0, c1, c0, c1, cn])
        )
        v00, v01, v10, v11, near = (vals[i * n : (i + 1) * n] for i in range(5))
        val = v00 * (1 - fc) * (1 - fr) + v01 * fc * (1 - fr) + v10 * (1 - fc) * fr + v11 * fc * fr
        # Beside a nodata neighbour, fall back to the nearest pixel (NaN if that is nodata too).
        out[inside] = np.where(np.isfinite(val), val, near)
        return out
