"""The raster grid of a sample survey: origin, pixel size and pixel-centre coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from affine import Affine


@dataclass(frozen=True, slots=True)
class Grid:
    """A north-up square-pixel grid in a projected CRS (metres).

    Attributes
    ----------
    x0, y0:
        Left and top edges of the grid, CRS metres.
    gsd_m:
        Pixel size, metres.
    width, height:
        Size in pixels.
    """

    x0: float
    y0: float
    gsd_m: float
    width: int
    height: int

    @property
    def transform(self) -> Affine:
        """Affine transform of the whole grid (pixel corner to CRS metres)."""
        return Affine(self.gsd_m, 0.0, self.x0, 0.0, -self.gsd_m, self.y0)

    def window_transform(self, row0: int, col0: int = 0) -> Affine:
        """Affine transform of a window whose top-left pixel is (row0, col0)."""
        return Affine(
            self.gsd_m,
            0.0,
            self.x0 + col0 * self.gsd_m,
            0.0,
            -self.gsd_m,
            self.y0 - row0 * self.gsd_m,
        )

    def col_x(self, col0: int, col1: int) -> np.ndarray:
        """X (m) of the pixel centres of columns ``col0:col1``."""
        return self.x0 + (np.arange(col0, col1, dtype=np.float64) + 0.5) * self.gsd_m

    def row_y(self, row0: int, row1: int) -> np.ndarray:
        """Y (m) of the pixel centres of rows ``row0:row1``."""
        return self.y0 - (np.arange(row0, row1, dtype=np.float64) + 0.5) * self.gsd_m

    def pixel_box(
        self, xmin: float, ymin: float, xmax: float, ymax: float, pad: int = 1
    ) -> tuple[int, int, int, int]:
        """Rows and columns ``(row0, row1, col0, col1)`` covering a CRS box, clipped to the grid."""
        col0 = int(np.floor((xmin - self.x0) / self.gsd_m)) - pad
        col1 = int(np.ceil((xmax - self.x0) / self.gsd_m)) + pad
        row0 = int(np.floor((self.y0 - ymax) / self.gsd_m)) - pad
        row1 = int(np.ceil((self.y0 - ymin) / self.gsd_m)) + pad
        return (
            max(row0, 0),
            min(row1, self.height),
            max(col0, 0),
            min(col1, self.width),
        )
