"""Stream the points of a survey that fall in a box (e.g. one heights tile), in chunks.

LAS/LAZ files have no spatial index: files whose point bounds miss the box are skipped, the
others are streamed chunk by chunk (memory: one chunk) and filtered to the box.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from pyproj import CRS as ProjCRS
from pyproj import Transformer

from pipeline.pointcloud.reader import PointCloudSurvey, iter_chunks
from pipeline.types import BBox


def iter_points_in_bbox(
    survey: PointCloudSurvey,
    bbox: BBox,
    *,
    crs: str | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield ``(x, y, z, classification)`` of the non-withheld points inside ``bbox``.

    Parameters
    ----------
    survey:
        Scanned files (:func:`~pipeline.pointcloud.reader.scan_point_clouds`).
    bbox:
        (xmin, ymin, xmax, ymax) in ``crs`` (metres), boundary included.
    crs:
        CRS of ``bbox`` and of the yielded x/y (e.g. the working grid's WKT); default the
        survey's. z stays in the cloud's vertical datum (metres).
    """
    src = ProjCRS.from_wkt(survey.crs)
    dst = src if crs is None else ProjCRS.from_user_input(crs)
    to_dst = (
        None
        if src.equals(dst, ignore_axis_order=True)
        else Transformer.from_crs(src, dst, always_xy=True)
    )
    x0, y0, x1, y1 = bbox
    if to_dst is None:
        box_src = bbox
    else:
        box_src = Transformer.from_crs(dst, src, always_xy=True).transform_bounds(
            x0, y0, x1, y1, densify_pts=21
        )
    for info in survey.files:
        fx0, fy0, _, fx1, fy1, _ = info.bounds
        if fx0 > box_src[2] or fx1 < box_src[0] or fy0 > box_src[3] or fy1 < box_src[1]:
            continue
        for chunk in iter_chunks(info.path, chunk_points=survey.chunk_points):
            x, y = chunk.x, chunk.y
            if to_dst is not None:
                x, y = to_dst.transform(x, y)
            sel = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & ~chunk.withheld
            if sel.any():
                yield x[sel], y[sel], chunk.z[sel], chunk.classification[sel]
