"""What a survey is, checked before any work: its inputs and the working grid.

:func:`prepare_survey` opens and checks the survey's inputs (GeoTIFFs, LAS/LAZ files) and fixes
the working grid: CRS (the workflow's, else the inputs' projected CRS, else the UTM zone of the
centre), resolution (the workflow's, else the orthophoto's, else the DSM GeoTIFF's, else the
point-cloud resolution) and extent (intersection or union of the inputs' footprints). The
records and registrations are checked by the stages that read them, before the first stage runs
(``check`` of :class:`~pipeline.runner.stage.CheckedStage`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pyproj import CRS as ProjCRS
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from rasterio.warp import calculate_default_transform, transform_bounds

from pipeline.config import Inputs, Workflow
from pipeline.errors import InputDataError, UserInputError
from pipeline.grid import WorkingGrid
from pipeline.io.raster import RasterInfo, check_dsm_above_dtm, inspect_raster
from pipeline.manifest import GridRecord, Manifest, RasterInputInfo
from pipeline.pointcloud import PointCloudParams, PointCloudSurvey
from pipeline.types import BBox


@dataclass(frozen=True)
class Survey:
    """Checked inputs and the working grid: everything later stages need to know up front.

    ``rasters`` maps GeoTIFF roles (orthophoto, nir, dsm, dtm) to their checks; ``point_cloud`` is
    the scanned LAS/LAZ survey, which supplies every elevation layer no GeoTIFF gives.
    """

    rasters: dict[str, RasterInfo]
    grid: WorkingGrid
    point_cloud: PointCloudSurvey | None = None
    point_cloud_params: PointCloudParams | None = None
    other_inputs: dict[str, Path] = field(default_factory=dict)
    declared_vertical_crs: str | None = None

    @property
    def layers(self) -> list[str]:
        """Output layer roles, in writing order."""
        layers = ["dsm", "dtm", "ndsm"]
        pc = self.point_cloud
        if "nir" in self.rasters:
            layers.insert(0, "nir")
        if "orthophoto" in self.rasters or (pc is not None and pc.has_rgb):
            layers.insert(0, "ortho")
        if pc is not None:
            if "dtm" not in self.rasters:
                layers.append("dtm_interpolated")
            layers += ["classes", "multi_return"]
            # the planar-roof test's threshold is lidar ranging noise: lidar clouds only
            if pc.has_pulses:
                layers.append("plane_residual")
        return layers

    def input_files(self) -> list[tuple[str, Path]]:
        files = [(role, info.path) for role, info in self.rasters.items()]
        if self.point_cloud is not None:
            files += [("point_cloud", Path(f.path)) for f in self.point_cloud.files]
        return files + list(self.other_inputs.items())

    @property
    def vertical_datum(self) -> str | None:
        """Vertical CRS of the elevations: the workflow's compound CRS, else the inputs'."""
        verticals = [self.declared_vertical_crs] if self.declared_vertical_crs else []
        verticals += [i.vertical_crs for i in self.rasters.values() if i.vertical_crs]
        if self.point_cloud is not None and self.point_cloud.vertical_crs:
            verticals.append(self.point_cloud.vertical_crs)
        return verticals[0] if verticals else None

    def describe(self, manifest: Manifest) -> None:
        """Fill the manifest fields known before any work."""
        manifest.rasters = [
            RasterInputInfo(
                role=info.role,
                crs=info.crs_name,
                crs_normalised=info.crs_normalised,
                width=info.width,
                height=info.height,
                resolution=info.resolution,
                dtype=info.dtype,
                band_count=info.band_count,
                nodata=info.nodata,
                vertical_unit=info.vertical_unit,
                vertical_unit_source=info.vertical_unit_source,
                rescale=info.rescale,
            )
            for info in self.rasters.values()
        ]
        crs = ProjCRS.from_wkt(self.grid.crs)
        epsg = crs.to_epsg()
        manifest.working_crs = f"EPSG:{epsg}" if epsg else crs.name
        manifest.vertical_datum = self.vertical_datum
        manifest.grid = GridRecord(
            crs_wkt=self.grid.crs,
            transform=tuple(self.grid.transform)[:6],  # type: ignore[arg-type]
            width=self.grid.width,
            height=self.grid.height,
            resolution_m=self.grid.resolution_m,
        )


def _horizontal(crs: ProjCRS) -> ProjCRS:
    # A compound CRS (e.g. RD New + NAP, EPSG:7415) works horizontally in its projected part.
    return crs.sub_crs_list[0] if crs.sub_crs_list else crs


def _declared_vertical(workflow: Workflow) -> str | None:
    """Vertical datum of a compound working CRS in the workflow (e.g. EPSG:2154+5720)."""
    if not workflow.crs:
        return None
    for sub in ProjCRS.from_user_input(workflow.crs).sub_crs_list:
        if sub.is_vertical:
            epsg = sub.to_epsg()
            return f"EPSG:{epsg}" if epsg else sub.name
    return None


def _working_crs(
    workflow: Workflow, infos: list[RasterInfo], pc: PointCloudSurvey | None
) -> ProjCRS:
    if workflow.crs:
        return _horizontal(ProjCRS.from_user_input(workflow.crs))
    for info in infos:
        if info.is_projected:
            return _horizontal(ProjCRS.from_wkt(info.crs_wkt))
    if pc is not None and ProjCRS.from_wkt(pc.crs).is_projected:
        return ProjCRS.from_wkt(pc.crs)
    crs_wkt, bounds = (pc.crs, pc.bounds) if pc is not None else (infos[0].crs_wkt, infos[0].bounds)
    w, s, e, n = transform_bounds(crs_wkt, "EPSG:4326", *bounds)
    lon, lat = (w + e) / 2, (s + n) / 2
    utm = query_utm_crs_info(
        datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat)
    )
    return ProjCRS.from_epsg(utm[0].code)


def _resolution_m(
    workflow: Workflow, infos: list[RasterInfo], crs_wkt: str, pc_params: PointCloudParams
) -> float:
    if workflow.grid.resolution_m:
        return workflow.grid.resolution_m
    ref = next((i for i in infos if i.role == "orthophoto"), None) or next(
        (i for i in infos if i.role == "dsm"), None
    )
    if ref is None:
        return pc_params.resolution_m
    if ProjCRS.from_wkt(ref.crs_wkt).equals(ProjCRS.from_wkt(crs_wkt), ignore_axis_order=True):
        return min(ref.resolution)
    transform, _, _ = calculate_default_transform(
        ref.crs_wkt, crs_wkt, ref.width, ref.height, *ref.bounds
    )
    return abs(transform.a)


def _intersect(a: BBox, b: BBox) -> BBox | None:
    box = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return box if box[0] < box[2] and box[1] < box[3] else None


def _fmt(b: BBox) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in b) + ")"


def _extent(workflow: Workflow, footprints: dict[str, tuple[BBox, Path]], crs_wkt: str) -> BBox:
    """Grid extent from ``footprints`` (role -> (bounds in the working CRS, file))."""
    roles = list(footprints)
    for i, a in enumerate(roles):
        for b in roles[i + 1 :]:
            if _intersect(footprints[a][0], footprints[b][0]) is None:
                raise InputDataError(
                    f"the {a} and {b} inputs do not overlap ({a} covers "
                    f"{_fmt(footprints[a][0])}, {b} covers {_fmt(footprints[b][0])} in the "
                    "working CRS)",
                    path=footprints[b][1],
                )
    values = [box for box, _ in footprints.values()]
    if workflow.grid.extent == "union":
        return (
            min(v[0] for v in values),
            min(v[1] for v in values),
            max(v[2] for v in values),
            max(v[3] for v in values),
        )
    # boxes that overlap two by two (checked above) share an area: per axis, the largest
    # lower bound lies below the smallest upper bound
    return (
        max(v[0] for v in values),
        max(v[1] for v in values),
        min(v[2] for v in values),
        min(v[3] for v in values),
    )


def _scan_point_clouds(workflow: Workflow) -> tuple[PointCloudSurvey | None, PointCloudParams]:
    from pipeline.pointcloud import scan_point_clouds, validate_survey

    params = workflow.stages.ingest.point_cloud
    if not workflow.inputs.point_clouds:
        return None, params
    survey = scan_point_clouds(
        workflow.inputs.point_clouds, crs_override=workflow.crs, chunk_points=params.chunk_points
    )
    validate_survey(survey, params)
    return survey, params


def _checked_rasters(inputs: Inputs) -> list[RasterInfo]:
    """Open and check each GeoTIFF input, in role order, then the DSM against the DTM (a swap
    or a datum mix-up shows as a DSM below the DTM)."""
    infos = []
    for role in ("orthophoto", "nir", "dsm", "dtm"):
        path = getattr(inputs, role)
        if path is not None:
            infos.append(
                inspect_raster(path, role, vertical_unit=inputs.vertical_unit, band=inputs.nir_band)
            )
    by_role = {i.role: i for i in infos}
    if "dsm" in by_role and "dtm" in by_role and not inputs.allow_dsm_below_dtm:
        check_dsm_above_dtm(by_role["dsm"], by_role["dtm"])
    return infos


def _check_ndvi_gate(workflow: Workflow, roles: set[str], pc: PointCloudSurvey | None) -> None:
    """Refuse a near-infrared image with the NDVI gate on but no red band to pair it with."""
    has_red = "orthophoto" in roles or (pc is not None and pc.has_rgb)
    if "nir" in roles and not has_red and workflow.stages.segment.ndvi_max is not None:
        raise InputDataError(
            "the NDVI gate needs the red band of an orthophoto (or of a coloured point "
            "cloud) beside the near-infrared image; give inputs.orthophoto, or set "
            "stages.segment.ndvi_max: null to use the NIR band as a model channel only",
            path=workflow.inputs.nir,
            field="inputs.nir",
        )


def _other_inputs(inputs: Inputs) -> dict[str, Path]:
    """The records and registrations files that exist, for the manifest's input list."""
    # the records and registrations are checked by the stages that read them
    # (CrosscheckStage.check, ValidateRegistrationsStage.check), only when those will run
    return {
        role: path
        for role, path in (("records", inputs.records), ("registrations", inputs.registrations))
        if path is not None and path.is_file()
    }


def _projected_working_crs(
    workflow: Workflow, infos: list[RasterInfo], pc: PointCloudSurvey | None
) -> ProjCRS:
    """The working CRS (:func:`_working_crs`), which must be projected: the grid is in metres."""
    crs = _working_crs(workflow, infos, pc)
    if not crs.is_projected:
        raise UserInputError("working CRS is not projected", field="crs")
    return crs


def _footprints(
    infos: list[RasterInfo], pc: PointCloudSurvey | None, crs_wkt: str
) -> dict[str, tuple[BBox, Path]]:
    """Each input's bounds in the working CRS ``crs_wkt``, with the file to name if they do not
    overlap (for the point cloud, its first file)."""
    # 21 points a side: a reprojected edge bows, its corners alone would cut the bulge off
    footprints = {
        i.role: (transform_bounds(i.crs_wkt, crs_wkt, *i.bounds, densify_pts=21), i.path)
        for i in infos
    }
    if pc is not None:
        box = transform_bounds(pc.crs, crs_wkt, *pc.bounds, densify_pts=21)
        footprints["point_cloud"] = (box, pc.files[0].path)
    return footprints


def _on_grid(pc_params: PointCloudParams, res: float) -> PointCloudParams:
    """Point-cloud parameters for rasterising on the working grid's ``res`` m cells."""
    # Rasterise on the grid's cells; a DSM sample radius cannot exceed half a cell.
    radius = pc_params.dsm_sample_radius_m
    return pc_params.model_copy(
        update={
            "resolution_m": res,
            "dsm_sample_radius_m": None if radius is None else min(radius, res / 2),
        }
    )


def prepare_survey(workflow: Workflow) -> Survey:
    """Check every input and fix the working grid; no output is written.

    The checks run in a fixed order (GeoTIFFs, point clouds, band pairing, CRS, overlap), so a
    survey with several faults always reports the same one first.

    Raises
    ------
    UserInputError
        A missing, corrupt, unreferenced or implausible input, or inputs that do not overlap.
    """
    infos = _checked_rasters(workflow.inputs)
    pc, pc_params = _scan_point_clouds(workflow)
    _check_ndvi_gate(workflow, {i.role for i in infos}, pc)
    others = _other_inputs(workflow.inputs)
    crs_wkt = _projected_working_crs(workflow, infos, pc).to_wkt()
    footprints = _footprints(infos, pc, crs_wkt)
    res = _resolution_m(workflow, infos, crs_wkt, pc_params)
    grid = WorkingGrid.from_bounds(
        crs_wkt, _extent(workflow, footprints, crs_wkt), res, origin_m=workflow.grid.origin_m
    )
    return Survey(
        rasters={i.role: i for i in infos},
        grid=grid,
        point_cloud=pc,
        point_cloud_params=None if pc is None else _on_grid(pc_params, res),
        other_inputs=others,
        declared_vertical_crs=_declared_vertical(workflow),
    )
