"""Generate a synthetic UAV survey (ODM-like rasters), public records and the truth."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from numbers import Integral, Real
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pyproj import CRS as ProjCRS
from pyproj import Transformer
from pyproj.exceptions import CRSError as ProjCRSError
from rasterio.crs import CRS
from scipy import ndimage

from pipeline.errors import CRSError, UserInputError
from pipeline.io.atomic import make_folder
from pipeline.sample.dtm import FillGroup, apply_fill, make_fill_groups
from pipeline.sample.grid import Grid
from pipeline.sample.noise import stream_key, value_noise
from pipeline.sample.ortho import colourise, lambert, sun_vector
from pipeline.sample.records import KINDS, make_records, record_features
from pipeline.sample.registrations import expected_outcomes, make_registrations
from pipeline.sample.render import TREE, Surface, render_rows
from pipeline.sample.roofs import RoofRaster, rasterise_roof
from pipeline.sample.scene import Scene, make_scene, streams
from pipeline.sample.shadows import horizon_height, shadow_fraction
from pipeline.sample.writer import (
    StripWriter,
    clean_float,
    geometry_json,
    write_geojson,
    write_json,
    write_text,
)

NODATA = -9999.0
STRIP_ROWS = 512  # rows rendered at a time (a multiple of the 256 px GeoTIFF block)
EDGE_BLUR_M = 0.15  # Gaussian sigma of the photogrammetric edge blur
MAX_EXTENT_M = 3000.0
MAX_PIXELS = 40_000
KOREA_CENTRAL_XY = (200_000.0, 550_000.0)  # EPSG:5186, near Seoul


@dataclass(frozen=True)
class SamplePaths:
    """Paths of the files :func:`generate_sample` wrote."""

    orthophoto: Path
    dsm: Path
    dtm: Path
    records: Path
    truth_buildings: Path
    truth_discrepancies: Path
    registrations: Path
    truth_registrations: Path
    workflow: Path


def _check_args(
    seed: Any, extent_m: Any, gsd_m: Any, crs: Any, records_shift_m: Any
) -> tuple[ProjCRS, tuple[float, float]]:
    if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
        raise UserInputError(f"expected a non-negative integer, got {seed!r}", field="seed")
    for name, value in (("extent_m", extent_m), ("gsd_m", gsd_m)):
        if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
            raise UserInputError(f"expected a finite number of metres, got {value!r}", field=name)
    if extent_m <= 0 or extent_m > MAX_EXTENT_M:
        raise UserInputError(
            f"expected 0 < extent_m <= {MAX_EXTENT_M:g} m, got {extent_m!r}", field="extent_m"
        )
    if gsd_m <= 0 or gsd_m > extent_m / 10:
        raise UserInputError(
            f"expected 0 < gsd_m <= extent_m / 10 = {extent_m / 10:g} m, got {gsd_m!r}",
            field="gsd_m",
        )
    if round(extent_m / gsd_m) > MAX_PIXELS:
        raise UserInputError(
            f"extent_m / gsd_m = {extent_m / gsd_m:.0f} px exceeds {MAX_PIXELS} px per side",
            field="gsd_m",
        )
    try:
        shift = tuple(float(v) for v in records_shift_m)
    except (TypeError, ValueError):
        shift = ()
    if len(shift) != 2 or not all(math.isfinite(v) for v in shift):
        raise UserInputError(
            f"expected two finite numbers (east, north) in metres, got {records_shift_m!r}",
            field="records_shift_m",
        )
    if not isinstance(crs, str) or not crs.strip():
        raise CRSError(f"expected a CRS string such as 'EPSG:5186', got {crs!r}", field="crs")
    try:
        pcrs = ProjCRS.from_user_input(crs)
    except ProjCRSError as exc:
        raise CRSError(f"unknown CRS {crs!r}: {exc}", field="crs") from None
    if not pcrs.is_projected:
        raise CRSError(
            f"{crs!r} is not a projected CRS; give a metric projected CRS such as EPSG:5186",
            field="crs",
        )
    units = {a.unit_name for a in pcrs.axis_info[:2]}
    if not units <= {"metre", "meter"}:
        raise CRSError(f"{crs!r} has axis units {sorted(units)}, expected metres", field="crs")
    if pcrs.to_authority() is None:
        raise CRSError(f"{crs!r} has no authority code (e.g. EPSG:xxxx)", field="crs")
    return pcrs, (shift[0], shift[1])


def _survey_centre(pcrs: ProjCRS) -> tuple[float, float]:
    """Plausible survey centre (CRS m): near Seoul for EPSG:5186, else the CRS's area of use."""
    if pcrs.to_epsg() == 5186:
        return KOREA_CENTRAL_XY
    aou = pcrs.area_of_use
    lon, lat = (aou.west + aou.east) / 2, (aou.south + aou.north) / 2
    x, y = Transformer.from_crs("EPSG:4326", pcrs, always_xy=True).transform(lon, lat)
    return float(round(x, -2)), float(round(y, -2))


def _truth_features(scene: Scene, heights: dict[int, float]) -> list[dict[str, Any]]:
    feats = []
    for b in scene.buildings:
        h = heights[b.id]
        props = {
            "id": b.id,
            "shape": b.footprint.shape,
            "roof_type": b.roof.roof_type,
            "height": clean_float(h),
            "eave_height": clean_float(b.roof.eave_height),
            "ridge_height": clean_float(b.roof.ridge_height),
            "ground_z": clean_float(b.ground_z),
            "roof_z_p70": clean_float(b.ground_z + h),
            "storeys": int(b.roof.storeys),
        }
        geom = geometry_json(b.footprint.polygon, 3)
        feats.append({"type": "Feature", "id": b.id, "properties": props, "geometry": geom})
    return feats


def _workflow_text(seed: int, extent_m: float) -> str:
    tile = round(min(100.0, extent_m / 2), 1)
    return (
        f"# twin-pipeline workflow for a synthetic sample survey (seed {seed})\n"
        f"name: sample-seed{seed}\n"
        "inputs:\n"
        "  orthophoto: odm_orthophoto.tif\n"
        "  dsm: dsm.tif\n"
        "  dtm: dtm.tif\n"
        "  records: records.geojson\n"
        "  records_mapping:\n"
        "    id_field: record_id\n"
        "  registrations: registrations.json\n"
        "tiling:\n"
        f"  tile_size_m: {tile!r}\n"
        "  overlap_m: 8.0\n"
        "stages:\n"
        "  export:\n"
        "    # Heights are orthometric; the 3D tiles need ellipsoidal ones. EGM96 from PROJ's\n"
        "    # search path (Debian package proj-data) stands in for the Korean geoid model.\n"
        "    geoid_grid: egm96_15.gtx\n"
        "output: out\n"
    )


def _crop(surf: Surface, start: int, stop: int) -> Surface:
    s = np.s_[start:stop]
    return Surface(
        surf.row0 + start, surf.dsm[s], surf.terrain[s], surf.cls[s], surf.obj[s], surf.tex[s]
    )


def generate_sample(
    out_dir: str | Path,
    *,
    seed: int = 0,
    extent_m: float = 400.0,
    gsd_m: float = 0.1,
    crs: str = "EPSG:5186",
    records_shift_m: tuple[float, float] = (0.0, 0.0),
) -> SamplePaths:
    """Write a synthetic UAV survey with records and truth into ``out_dir``.

    Parameters
    ----------
    out_dir:
        Folder to write into (created if needed); existing files of the same names are replaced.
    seed:
        Random seed (non-negative int); the same arguments give byte-identical files.
    extent_m:
        Side of the square survey, metres (the grid is ``round(extent_m / gsd_m)`` pixels).
    gsd_m:
        Pixel size, metres, at most ``extent_m / 10``.
    crs:
        Projected metric CRS of the rasters and the truth (default EPSG:5186, Korea central).
    records_shift_m:
        (east, north) metres, in ``crs``, added to every record (a register's datum drift).

    Returns
    -------
    SamplePaths
        The files written.

    Raises
    ------
    pipeline.errors.UserInputError
        Invalid argument; ``field`` names it (``CRSError`` for ``crs``).
    """
    pcrs, shift = _check_args(seed, extent_m, gsd_m, crs, records_shift_m)
    seed = int(seed)
    out = make_folder(out_dir, field="OUT")
    n_px = int(round(extent_m / gsd_m))
    extent = n_px * gsd_m
    cx, cy = _survey_centre(pcrs)
    xmin, ymin = cx - extent / 2, cy - extent / 2
    scene = make_scene(seed, xmin, ymin, extent)
    grid = Grid(xmin, ymin + extent, gsd_m, n_px, n_px)

    # true roofs on the output grid give the truth heights (before blur and noise)
    roofs = [rasterise_roof(b.footprint, b.roof, grid) for b in scene.buildings]
    heights = {
        b.id: float(np.percentile(r.z_rel[np.isfinite(r.z_rel)], 70))
        for b, r in zip(scene.buildings, roofs, strict=True)
    }
    paths = SamplePaths(
        orthophoto=out / "odm_orthophoto.tif",
        dsm=out / "dsm.tif",
        dtm=out / "dtm.tif",
        records=out / "records.geojson",
        truth_buildings=out / "truth" / "buildings.geojson",
        truth_discrepancies=out / "truth" / "discrepancies.json",
        registrations=out / "registrations.json",
        truth_registrations=out / "truth" / "registrations.json",
        workflow=out / "workflow.yaml",
    )
    _write_rasters(paths, scene, grid, roofs, seed, pcrs)
    _write_vectors(paths, scene, heights, seed, pcrs, shift)
    write_text(paths.workflow, _workflow_text(seed, extent))
    return paths


def _shadow_horizon(scene: Scene, grid: Grid) -> tuple[np.ndarray, Grid]:
    """The sun's horizon height over a coarse DSM of the whole survey (shadows march on it),
    and that coarse grid."""
    extent = grid.width * grid.gsd_m
    coarse_gsd = max(grid.gsd_m, 0.25 if extent <= 500 else 0.5)
    n_c = int(math.ceil(extent / coarse_gsd))
    coarse = Grid(grid.x0, grid.y0, coarse_gsd, n_c, n_c)
    coarse_roofs = [rasterise_roof(b.footprint, b.roof, coarse) for b in scene.buildings]
    horizon = horizon_height(
        render_rows(scene, coarse, 0, n_c, coarse_roofs).dsm,
        coarse_gsd,
        scene.sun_azimuth_deg,
        scene.sun_elevation_deg,
    )
    return horizon, coarse


@dataclass(frozen=True)
class _Shading:
    """What every strip's rendering shares: the sun, the shadows' coarse horizon, the blur and
    the bare-earth fills under buildings."""

    sun: np.ndarray  # unit vector towards the sun (east, north, up)
    horizon: np.ndarray  # the sun's horizon height (m) on ``coarse``
    coarse: Grid  # the whole survey at a coarser GSD (m), for the shadow march
    fills: list[FillGroup]  # bare-earth fills under the buildings, for the DTM
    sigma_px: float  # Gaussian sigma of the edge blur, in output pixels
    halo: int  # rows rendered beyond a strip so the blur sees its neighbours
    key: int  # value-noise stream key of the DSM and DTM noise


def _shading(scene: Scene, grid: Grid, seed: int) -> _Shading:
    """The strip-independent state of :func:`_write_rasters`."""
    horizon, coarse = _shadow_horizon(scene, grid)
    fills = make_fill_groups([b.footprint.polygon for b in scene.buildings], scene.terrain)
    sigma_px = EDGE_BLUR_M / grid.gsd_m
    return _Shading(
        sun=sun_vector(scene.sun_azimuth_deg, scene.sun_elevation_deg),
        horizon=horizon,
        coarse=coarse,
        fills=fills,
        sigma_px=sigma_px,
        # the blur reaches 3.5 sigma (its truncate); the halo is 4 sigma and 2 rows more
        halo=int(math.ceil(4 * sigma_px)) + 2,
        key=stream_key(seed, 200),
    )


class _Writers(NamedTuple):
    """The three rasters' writers, in the order they are written."""

    ortho: StripWriter
    dsm: StripWriter
    dtm: StripWriter


@contextmanager
def _strip_writers(paths: SamplePaths, grid: Grid, pcrs: ProjCRS) -> Iterator[_Writers]:
    """The orthophoto, DSM and DTM writers (CRS ``pcrs``, on ``grid``): committed together
    when the body finishes, all aborted (temporary files removed) if anything raises."""
    rcrs = CRS.from_user_input("{}:{}".format(*pcrs.to_authority()))
    common = dict(width=grid.width, height=grid.height, crs=rcrs, transform=grid.transform)
    writers = _Writers(
        StripWriter(paths.orthophoto, count=4, dtype="uint8", nodata=None, predictor=2,
                    photometric="RGB", **common),
        StripWriter(paths.dsm, count=1, dtype="float32", nodata=NODATA, predictor=3, **common),
        StripWriter(paths.dtm, count=1, dtype="float32", nodata=NODATA, predictor=3, **common),
    )  # fmt: skip
    try:
        yield writers
        for w in writers:
            w.commit()
    except BaseException:
        for w in writers:
            w.abort()
        raise


@dataclass(frozen=True)
class _Strip:
    """Rows ``r0:r1`` of the survey, rendered and lit, before noise."""

    r0: int
    r1: int
    core: Surface  # the rendered surface of the strip's own rows
    zs: np.ndarray  # the edge-blurred DSM (m) of those rows
    direct: np.ndarray  # Lambert direct-sun shading of the blurred DSM
    shadow: np.ndarray  # the cast-shadow fraction
    covered: np.ndarray  # pixels inside the flight's coverage


def _render_strip(
    scene: Scene, grid: Grid, roofs: list[RoofRaster], shading: _Shading, r0: int, r1: int
) -> _Strip:
    """Render rows ``r0:r1`` with a halo, blur the DSM edges like photogrammetry does and light
    it; the halo rows are cropped away."""
    n_px, gsd_m = grid.width, grid.gsd_m
    a, b = max(0, r0 - shading.halo), min(n_px, r1 + shading.halo)
    surf = render_rows(scene, grid, a, b, roofs)
    blurred = surf.dsm
    if shading.sigma_px >= 0.3:
        blurred = ndimage.gaussian_filter(surf.dsm, shading.sigma_px, mode="nearest", truncate=3.5)
    direct = lambert(np.pad(blurred, ((1, 1), (0, 0)), mode="edge"), gsd_m, shading.sun)
    zs = blurred[r0 - a : r1 - a]
    return _Strip(
        r0=r0,
        r1=r1,
        core=_crop(surf, r0 - a, r1 - a),
        zs=zs,
        direct=direct[r0 - a : r1 - a],
        shadow=shadow_fraction(shading.horizon, shading.coarse, grid, r0, zs),
        covered=scene.coverage.mask(grid.col_x(0, n_px), grid.row_y(r0, r1)),
    )


def _ortho_bands(scene: Scene, grid: Grid, strip: _Strip, rng: np.random.Generator) -> np.ndarray:
    """RGBA uint8 bands of the strip; outside the coverage black and transparent."""
    rgb = colourise(scene, grid, strip.core, strip.direct, strip.shadow, rng)
    rgb[:, ~strip.covered] = 0
    alpha = np.where(strip.covered, 255, 0).astype(np.uint8)[None]
    return np.concatenate([rgb, alpha])


def _dsm_band(grid: Grid, strip: _Strip, key: int, rng: np.random.Generator) -> np.ndarray:
    """The DSM band (float32 m, NODATA outside the coverage): the blurred surface plus
    smooth and white noise, with lumps on trees."""
    r0, r1 = strip.r0, strip.r1
    veg = strip.core.cls == TREE
    dsm = strip.zs + np.float32(0.03) * value_noise(grid, r0, r1, 0.8, key + 1)
    dsm += np.float32(0.02) * rng.standard_normal(dsm.shape, dtype=np.float32)
    lumps = np.float32(0.25) * value_noise(grid, r0, r1, 0.45, key + 2)
    # drawn for every pixel, trees or not: the DTM's draws that follow do not move with them
    dsm += np.where(
        veg, lumps + np.float32(0.1) * rng.standard_normal(dsm.shape, dtype=np.float32), 0
    )
    return np.where(strip.covered, dsm, np.float32(NODATA))[None]


def _dtm_band(grid: Grid, strip: _Strip, shading: _Shading, rng: np.random.Generator) -> np.ndarray:
    """The DTM band (float32 m, NODATA outside the coverage): the terrain with the fills under
    buildings, plus smooth and white noise."""
    r0, r1 = strip.r0, strip.r1
    dtm = strip.core.terrain.copy()
    apply_fill(dtm, grid, r0, shading.fills)
    dtm += np.float32(0.04) * value_noise(grid, r0, r1, 4.0, shading.key + 3)
    dtm += np.float32(0.01) * rng.standard_normal(dtm.shape, dtype=np.float32)
    return np.where(strip.covered, dtm, np.float32(NODATA))[None].astype(np.float32)


def _write_rasters(
    paths: SamplePaths,
    scene: Scene,
    grid: Grid,
    roofs: list[RoofRaster],
    seed: int,
    pcrs: ProjCRS,
) -> None:
    """Render the orthophoto, DSM and DTM strip by strip (memory bounded by a strip)."""
    shading = _shading(scene, grid, seed)
    n_px = grid.width
    with _strip_writers(paths, grid, pcrs) as writers:
        for r0 in range(0, n_px, STRIP_ROWS):
            strip = _render_strip(scene, grid, roofs, shading, r0, min(r0 + STRIP_ROWS, n_px))
            # one stream per strip, drawn from in this order: ortho, DSM, DTM
            rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 7, r0])))
            writers.ortho.write(r0, _ortho_bands(scene, grid, strip, rng))
            writers.dsm.write(r0, _dsm_band(grid, strip, shading.key, rng))
            writers.dtm.write(r0, _dtm_band(grid, strip, shading, rng))


def _write_vectors(
    paths: SamplePaths,
    scene: Scene,
    heights: dict[int, float],
    seed: int,
    pcrs: ProjCRS,
    shift: tuple[float, float],
) -> None:
    """The truth footprints, the records with their injected discrepancies, and the AR
    object registrations with their expected outcomes."""
    urn = "urn:ogc:def:crs:{}::{}".format(*pcrs.to_authority())
    write_geojson(paths.truth_buildings, _truth_features(scene, heights), name="buildings",
                  crs_urn=urn)  # fmt: skip
    records, disc = make_records(scene, heights, streams(seed)["records"])
    crs_id = "{}:{}".format(*pcrs.to_authority())
    write_geojson(paths.records, record_features(records, crs_id, shift), name="records")
    counts = {k: sum(1 for e in disc if e["kind"] == k) for k in KINDS}
    write_json(
        paths.truth_discrepancies,
        {
            "crs": crs_id,
            "records_shift_m": [clean_float(shift[0]), clean_float(shift[1])],
            "counts": counts,
            "discrepancies": disc,
        },
    )
    registrations = make_registrations(scene, crs_id)
    write_json(paths.registrations, registrations)
    write_json(paths.truth_registrations, expected_outcomes(registrations))
