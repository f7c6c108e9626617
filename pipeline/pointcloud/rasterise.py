"""Rasterise one window of the working grid from the survey's points.

Per window: DSM (percentile of returns near cell centres, small gaps filled), DTM (linear TIN
of ground points at cell centres, with the mask of cells that had no ground point), mean RGB
orthophoto (when the cloud has colour), the majority class, the share of split pulses and the
plane-fit residual of the first returns. Every product of a core cell depends only on points
within ``params.required_overlap_m()`` of it, except DTM holes wider than that (see
``docs/pointcloud.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rasterio.windows import Window

from pipeline.errors import InputDataError
from pipeline.pointcloud.binning import (
    FLAG_WITHHELD,
    GridLike,
    PointBins,
    _window_ints,
    window_points,
)
from pipeline.pointcloud.cells import cell_index, cell_majority, cell_mean
from pipeline.pointcloud.dsm import dsm_from_records
from pipeline.pointcloud.fill import fill_small_gaps, tin_interpolate
from pipeline.pointcloud.ground import ground_points_by_filter
from pipeline.pointcloud.params import PointCloudParams
from pipeline.pointcloud.planarity import plane_residual
from pipeline.pointcloud.reader import PointCloudSurvey
from pipeline.pointcloud.returns import multi_return_share


@dataclass(frozen=True, slots=True)
class PointCloudRasters:
    """Rasters of one window (row-major, ``(height, width)``; ortho ``(3, height, width)``).

    Heights are metres in the survey's vertical datum; NaN is nodata.

    Attributes
    ----------
    dsm, dtm:
        float32 surface and terrain heights.
    dsm_filled:
        Cells of the DSM filled from neighbours (small gaps).
    dtm_interpolated:
        Cells of the DTM without any ground point (value interpolated).
    ortho:
        uint8 RGB mean colour, or None when the cloud has no colour (all zero).
    ortho_valid:
        Cells with a colour, or None.
    classes:
        uint8 majority ASPRS class; 0 where no point.
    point_count:
        Points per cell (all, withheld excluded), uint16 saturated.
    ground_source:
        ``"classes"`` or ``"filter"``.
    multi_return_share:
        float32 share (0-1) of the pulses first hitting the cell that had more than one return
        (:func:`~pipeline.pointcloud.returns.multi_return_share`, first returns, withheld and
        noise excluded); NaN where no such pulse. High in tree crowns, ~0 on roofs; 0
        everywhere for clouds without return information. None when not computed.
    plane_residual:
        float32 RMS residual (metres) of the least-squares plane through the first/only
        returns of the cell's 3 x 3 neighbourhood
        (:func:`~pipeline.pointcloud.planarity.plane_residual`, same point selection); NaN
        with fewer than 6 such points. A few cm inside roof facets, tens of cm in tree crowns.
        None when not computed: for clouds without split pulses (photogrammetry).
    """

    dsm: np.ndarray
    dsm_filled: np.ndarray
    dtm: np.ndarray
    dtm_interpolated: np.ndarray
    ortho: np.ndarray | None
    ortho_valid: np.ndarray | None
    classes: np.ndarray
    point_count: np.ndarray
    ground_source: str
    multi_return_share: np.ndarray | None = None
    plane_residual: np.ndarray | None = None


def ground_source(survey: PointCloudSurvey, params: PointCloudParams) -> str:
    """``"classes"`` or ``"filter"``: where the DTM's ground points come from.

    Raises
    ------
    InputDataError
        The cloud has no ground-class point and ``use_ground_filter`` is ``"never"``.
    """
    has_ground = survey.has_class(params.ground_classes)
    if params.use_ground_filter == "always":
        return "filter"
    if has_ground:
        return "classes"
    if params.use_ground_filter == "never":
        names = ", ".join(f.path for f in survey.files)
        raise InputDataError(
            f"no point has a ground class {params.ground_classes} and the ground filter is "
            "disabled; set `use_ground_filter: auto` (or `always`) or classify the cloud "
            f"(files: {names})",
            path=survey.files[0].path if len(survey.files) == 1 else None,
            field="use_ground_filter",
        )
    return "filter"


def validate_survey(survey: PointCloudSurvey, params: PointCloudParams) -> None:
    """Raise the user errors rasterising would hit, before any output is written."""
    ground_source(survey, params)


def _colour_scale(survey: PointCloudSurvey) -> float:
    # LAS colour is 16 bit, but many writers store 8-bit values unscaled.
    return 1.0 / 256.0 if survey.rgb_max > 255 else 1.0


def rasterise_records(
    records: np.ndarray,
    shape: tuple[int, int],
    resolution_m: float,
    *,
    survey: PointCloudSurvey,
    params: PointCloudParams,
    origin_px: tuple[int, int] = (0, 0),
) -> PointCloudRasters:
    """Rasterise spill records of one window at ``origin_px`` (see :func:`rasterise_window`)."""
    source = ground_source(survey, params)
    dsm, dsm_filled = dsm_from_records(records, shape, resolution_m, params)

    idx, inside = cell_index(records, shape)
    usable = inside & ((records["flags"] & FLAG_WITHHELD) == 0)

    if source == "classes":
        ground = usable & np.isin(records["classification"], params.ground_classes)
    else:
        ground = usable & ground_points_by_filter(records, shape, resolution_m, params)
    z = np.asarray(records["z"], dtype=np.float64)
    px = records["col"][ground] + np.asarray(records["fx"][ground], dtype=np.float64)
    py = records["row"][ground] + np.asarray(records["fy"][ground], dtype=np.float64)
    dtm = tin_interpolate(px, py, z[ground], shape, origin_px=origin_px)
    has_ground = np.bincount(idx[ground], minlength=shape[0] * shape[1]).reshape(shape) > 0
    if params.max_dtm_interpolation_m is not None and has_ground.any():
        from scipy import ndimage

        far = ndimage.distance_transform_edt(~has_ground) * resolution_m
        dtm[far > params.max_dtm_interpolation_m] = np.nan
    dtm_interpolated = ~has_ground & np.isfinite(dtm)

    ortho = ortho_valid = None
    if survey.has_rgb:
        sel = (
            usable & (records["return_number"] <= 1) if params.ortho_returns == "first" else usable
        )
        scale = _colour_scale(survey)
        bands = []
        for name in ("red", "green", "blue"):
            band = cell_mean(idx[sel], np.asarray(records[name], dtype=np.float64)[sel], shape)
            band, _ = fill_small_gaps(band * scale, params.max_fill_gap_m / resolution_m)
            bands.append(band)
        stack = np.stack(bands)
        ortho_valid = np.isfinite(stack).all(axis=0)
        ortho = np.clip(np.rint(np.nan_to_num(stack, nan=0.0)), 0, 255).astype(np.uint8)

    classes = cell_majority(idx[usable], records["classification"][usable], shape)
    count = np.bincount(idx[usable], minlength=shape[0] * shape[1]).reshape(shape)
    return PointCloudRasters(
        dsm=dsm,
        dsm_filled=dsm_filled,
        dtm=dtm.astype(np.float32),
        dtm_interpolated=dtm_interpolated,
        ortho=ortho,
        ortho_valid=ortho_valid,
        classes=classes,
        point_count=np.minimum(count, np.iinfo(np.uint16).max).astype(np.uint16),
        ground_source=source,
        multi_return_share=multi_return_share(records, shape, returns="first"),
        # lidar only: the planar-roof test's threshold is ranging noise (survey.layers alike)
        plane_residual=plane_residual(records, shape, resolution_m) if survey.has_pulses else None,
    )


def rasterise_window(
    survey: PointCloudSurvey,
    grid: GridLike,
    window: Window,
    *,
    params: PointCloudParams,
    bins: PointBins | None = None,
) -> PointCloudRasters:
    """DSM, DTM, ortho and class rasters of ``window`` of ``grid``.

    Parameters
    ----------
    survey:
        Scanned LAS/LAZ files.
    grid:
        Working grid: ``crs`` (WKT), ``transform`` (north-up affine, metres), ``width``,
        ``height``. Its pixel size wins over ``params.resolution_m``.
    window:
        Padded window (pixels) to rasterise; include ``params.required_overlap_m()`` of
        margin and keep the core for a seamless mosaic.
    params:
        Rasterisation parameters.
    bins:
        Spill files from :func:`~pipeline.pointcloud.binning.bin_points` covering ``window``;
        without them the whole survey is streamed for this window (fine for small surveys).

    Returns
    -------
    PointCloudRasters
        Arrays of shape ``(window.height, window.width)``.
    """
    col_off, row_off, width, height = _window_ints(window)
    records = bins.load(window) if bins is not None else window_points(survey, grid, window)
    return rasterise_records(
        np.asarray(records),
        (height, width),
        float(grid.transform.a),
        survey=survey,
        params=params,
        origin_px=(col_off, row_off),
    )
