"""Streaming LAS/LAZ reading: header checks, CRS, one validating pass in chunks.

Points are never loaded whole: :func:`iter_chunks` yields at most ``chunk_points`` points at a
time (laspy ``chunk_iterator``; LAZ decoded by lazrs). :func:`scan_point_clouds` makes one such
pass per file to check what a header cannot prove (points inside the header bounds, finite
coordinates, the file not truncated) and to count classes and colour.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np
from pyproj import CRS as ProjCRS
from pyproj.exceptions import CRSError as ProjCRSError

from pipeline.errors import CRSError, InputDataError, InputIOError

DEFAULT_CHUNK_POINTS = 1_000_000

#: LAS coordinates are integers times scale: a point may exceed the header bounds by rounding.
_BOUNDS_SLACK_SCALES = 1.0
_INT32_MIN = np.iinfo(np.int32).min


@dataclass(frozen=True, slots=True)
class PointChunk:
    """Up to ``chunk_points`` points of one file; coordinates in the file's CRS, metres.

    ``rgb`` is ``(n, 3)`` uint16 as stored (LAS colour is nominally 16 bit) or None when the
    point format has no colour.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    classification: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray
    withheld: np.ndarray
    rgb: np.ndarray | None

    def __len__(self) -> int:
        return int(self.x.shape[0])


@dataclass(frozen=True, slots=True)
class PointCloudFileInfo:
    """What one LAS/LAZ file holds (header plus what the validating pass found).

    Bounds are ``(xmin, ymin, zmin, xmax, ymax, zmax)`` of the points, in the file CRS, metres.
    ``class_counts[k]`` counts points of ASPRS class ``k`` (length 256); ``max_returns`` is
    the largest ``number_of_returns`` of a point (1 or 0 for photogrammetric clouds, which have
    no pulses).
    """

    path: str
    las_version: str
    point_format: int
    point_count: int
    bounds: tuple[float, float, float, float, float, float]
    crs: str | None
    crs_source: str
    vertical_crs: str | None
    class_counts: tuple[int, ...]
    has_rgb_field: bool
    rgb_max: int
    max_returns: int = 1

    @property
    def has_rgb(self) -> bool:
        """True when the colour fields carry anything (not all zero)."""
        return self.has_rgb_field and self.rgb_max > 0

    def has_class(self, classes: Sequence[int]) -> bool:
        return any(self.class_counts[c] > 0 for c in classes)


@dataclass(frozen=True, slots=True)
class PointCloudSurvey:
    """A set of LAS/LAZ tiles sharing one horizontal CRS.

    ``crs`` is the horizontal CRS as WKT (the CRS of x and y); ``vertical_crs`` names the
    height datum when known, e.g. ``"EPSG:5709"`` (NAP) for files in EPSG:7415.
    ``bounds`` is the union of the files' point bounds (xmin, ymin, xmax, ymax), metres.
    """

    files: tuple[PointCloudFileInfo, ...]
    crs: str
    vertical_crs: str | None
    crs_source: str
    chunk_points: int = DEFAULT_CHUNK_POINTS
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def point_count(self) -> int:
        return sum(f.point_count for f in self.files)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        b = np.array([f.bounds for f in self.files])
        return (
            float(b[:, 0].min()),
            float(b[:, 1].min()),
            float(b[:, 3].max()),
            float(b[:, 4].max()),
        )

    @property
    def has_rgb(self) -> bool:
        return any(f.has_rgb for f in self.files)

    @property
    def rgb_max(self) -> int:
        return max(f.rgb_max for f in self.files)

    @property
    def has_pulses(self) -> bool:
        """True for lidar: some pulse returned more than once (photogrammetry has no pulses)."""
        return any(f.max_returns > 1 for f in self.files)

    def has_class(self, classes: Sequence[int]) -> bool:
        return any(f.has_class(classes) for f in self.files)

    def class_counts(self) -> np.ndarray:
        return np.sum([f.class_counts for f in self.files], axis=0)


def _split_crs(crs: ProjCRS) -> tuple[ProjCRS, str | None]:
    """Horizontal part and vertical datum name (``EPSG:xxxx`` when it has a code)."""
    if not crs.is_compound:
        return crs, None
    horizontal, vertical = crs, None
    for sub in crs.sub_crs_list:
        if sub.is_vertical:
            epsg = sub.to_epsg()
            vertical = f"EPSG:{epsg}" if epsg else sub.name
        else:
            horizontal = sub
    return horizontal, vertical


def _parse_override(crs_override: str) -> ProjCRS:
    try:
        return ProjCRS.from_user_input(crs_override)
    except ProjCRSError as exc:
        raise CRSError(
            f"cannot parse {crs_override!r} as a CRS ({exc}); expected e.g. 'EPSG:28992'",
            field="crs",
        ) from exc


def _open(path: Path) -> laspy.LasReader:
    if not path.is_file():
        raise InputIOError("point cloud file not found", path=path)
    try:
        return laspy.open(path)
    except (laspy.errors.LaspyException, ValueError, OSError) as exc:
        raise InputIOError(
            f"not a readable LAS/LAZ file ({exc}); expected the 'LASF' signature of ASPRS LAS "
            "1.0-1.4 (LAZ decoded by lazrs)",
            path=path,
            field="header",
        ) from exc


def _chunk_from_points(points: laspy.ScaleAwarePointRecord, has_rgb: bool) -> PointChunk:
    rgb = None
    if has_rgb:
        rgb = np.stack(
            [np.asarray(points.red), np.asarray(points.green), np.asarray(points.blue)], axis=1
        ).astype(np.uint16, copy=False)
    xyz = []
    for scaled, raw in ((points.x, points.X), (points.y, points.Y), (points.z, points.Z)):
        values = np.array(scaled, dtype=np.float64)
        # Writers store NaN as the int32 minimum (what a NaN float becomes when cast).
        values[np.asarray(raw) == _INT32_MIN] = np.nan
        xyz.append(values)
    return PointChunk(
        x=xyz[0],
        y=xyz[1],
        z=xyz[2],
        classification=np.asarray(points.classification, dtype=np.uint8),
        return_number=np.asarray(points.return_number, dtype=np.uint8),
        number_of_returns=np.asarray(points.number_of_returns, dtype=np.uint8),
        withheld=np.asarray(points.withheld, dtype=bool),
        rgb=rgb,
    )


def iter_chunks(
    path: str | Path, *, chunk_points: int = DEFAULT_CHUNK_POINTS
) -> Iterator[PointChunk]:
    """Yield the points of one LAS/LAZ file, ``chunk_points`` at a time, in file order.

    Raises
    ------
    InputIOError
        The file is not LAS/LAZ, or ends (or fails to decode) before the header's point count.
    """
    path = Path(path)
    reader = _open(path)
    with reader:
        header = reader.header
        dims = set(header.point_format.dimension_names)
        has_rgb = {"red", "green", "blue"} <= dims
        expected = int(header.point_count)
        seen = 0
        try:
            for points in reader.chunk_iterator(chunk_points):
                if len(points) == 0:
                    break
                seen += len(points)
                yield _chunk_from_points(points, has_rgb)
        except (laspy.errors.LaspyException, ValueError, OSError, RuntimeError) as exc:
            raise InputIOError(
                f"point data unreadable after {seen} of {expected} points ({exc}); the file "
                "looks truncated or corrupt",
                path=path,
                field="points",
            ) from exc
        if seen < expected:
            raise InputIOError(
                f"file ends after {seen} of the {expected} points its header declares; "
                "it looks truncated",
                path=path,
                field="point_count",
            )


def _file_crs(header: laspy.LasHeader, path: Path) -> ProjCRS | None:
    try:
        return header.parse_crs()
    except Exception as exc:  # laspy raises pyproj or its own errors for bad VLRs
        raise CRSError(
            f"cannot parse the CRS in the WKT/GeoTIFF VLRs ({exc})", path=path, field="crs VLR"
        ) from exc


def scan_point_cloud(
    path: str | Path, *, crs_override: str | None = None, chunk_points: int = DEFAULT_CHUNK_POINTS
) -> PointCloudFileInfo:
    """Read the header of one file and check its points in one streaming pass.

    Parameters
    ----------
    path:
        LAS or LAZ file.
    crs_override:
        CRS the workflow states (``crs:``), used when the file carries none.
    chunk_points:
        Points per chunk; memory use is about 60 bytes times this.

    Raises
    ------
    InputIOError
        Not LAS, unreadable, or truncated.
    InputDataError
        Non-finite header fields or coordinates, or points outside the header bounds.
    CRSError
        No CRS in the file and none stated, or an unparsable CRS.
    """
    path = Path(path)
    header = _Header.read(path)
    if header.crs is None and crs_override is None:
        raise CRSError(
            "the file has no CRS (no WKT or GeoTIFF VLR) and the workflow states none; "
            "add the survey CRS to the workflow, e.g. `crs: EPSG:28992`",
            path=path,
            field="crs",
        )
    if header.crs is not None:
        crs, source = header.crs, "file"
    else:
        crs, source = _parse_override(crs_override), "workflow"  # type: ignore[arg-type]
    horizontal, vertical = _split_crs(crs)
    points = _PointStats.scan(path, header, chunk_points)
    lo, hi = points.lo, points.hi
    return PointCloudFileInfo(
        path=str(path),
        las_version=header.version,
        point_format=header.point_format,
        point_count=points.n,
        bounds=(float(lo[0]), float(lo[1]), float(lo[2]), float(hi[0]), float(hi[1]), float(hi[2])),
        crs=horizontal.to_wkt(),
        crs_source=source,
        vertical_crs=vertical,
        class_counts=tuple(int(c) for c in points.class_counts),
        has_rgb_field={"red", "green", "blue"} <= header.dims,
        rgb_max=points.rgb_max,
        max_returns=points.max_returns,
    )


@dataclass(frozen=True)
class _Header:
    """What the scan needs of a LAS header, its numbers checked finite."""

    crs: ProjCRS | None  # the file's own
    dims: set[str]
    point_format: int
    version: str
    scales: np.ndarray
    mins: np.ndarray
    maxs: np.ndarray

    @classmethod
    def read(cls, path: Path) -> _Header:
        with _open(path) as reader:
            header = reader.header
            out = cls(
                _file_crs(header, path),
                set(header.point_format.dimension_names),
                int(header.point_format.id),
                str(header.version),
                np.asarray(header.scales, dtype=np.float64),
                np.asarray(header.mins, dtype=np.float64),
                np.asarray(header.maxs, dtype=np.float64),
            )
            offsets = np.asarray(header.offsets, dtype=np.float64)
        for name, values in (
            ("scale", out.scales), ("offset", offsets), ("min", out.mins), ("max", out.maxs),
        ):  # fmt: skip
            if not np.all(np.isfinite(values)):
                raise InputDataError(
                    f"header {name} is not finite ({values.tolist()}); expected finite x, y, z",
                    path=path,
                    field=f"header.{name}",
                )
        return out


@dataclass(frozen=True)
class _PointStats:
    """One streaming pass over a file's points: count, bounds, classes, colour and return
    maxima, with every coordinate checked finite and inside the header's bounds."""

    n: int
    lo: np.ndarray
    hi: np.ndarray
    class_counts: np.ndarray
    rgb_max: int
    max_returns: int

    @classmethod
    def scan(cls, path: Path, header: _Header, chunk_points: int) -> _PointStats:
        hmins, hmaxs = header.mins, header.maxs
        slack = np.abs(header.scales) * _BOUNDS_SLACK_SCALES + 1e-9 * np.maximum(np.abs(hmaxs), 1.0)
        counts = np.zeros(256, dtype=np.int64)
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        rgb_max = max_returns = 0
        n = 0
        for chunk in iter_chunks(path, chunk_points=chunk_points):
            xyz = (chunk.x, chunk.y, chunk.z)
            for axis, (name, values) in enumerate(zip("xyz", xyz, strict=True)):
                finite = np.isfinite(values)
                if not finite.all():
                    first = n + int(np.argmin(finite))
                    raise InputDataError(
                        f"point {first} has a NaN/non-finite {name} coordinate (stored as "
                        f"{values[~finite][0]} or the int32 minimum); expected finite "
                        "coordinates",
                        path=path,
                        field=name,
                    )
                lo[axis] = min(lo[axis], float(values.min()))
                hi[axis] = max(hi[axis], float(values.max()))
            outside = (lo < hmins - slack) | (hi > hmaxs + slack)
            if outside.any():
                axis = int(np.argmax(outside))
                name = "xyz"[axis]
                side = "min" if lo[axis] < hmins[axis] - slack[axis] else "max"
                raise InputDataError(
                    f"points reach {name} = [{lo[axis]:.3f}, {hi[axis]:.3f}] but the header "
                    f"bounds say [{hmins[axis]:.3f}, {hmaxs[axis]:.3f}]; the header disagrees "
                    "with its points (rewrite it, e.g. `las2las` or laspy `update_header()`)",
                    path=path,
                    field=f"header.{side}_{name}",
                )
            counts += np.bincount(chunk.classification, minlength=256)
            if chunk.rgb is not None and len(chunk):
                rgb_max = max(rgb_max, int(chunk.rgb.max()))
            if len(chunk):
                max_returns = max(max_returns, int(chunk.number_of_returns.max()))
            n += len(chunk)
        if n == 0:
            raise InputDataError("the file holds no points", path=path, field="point_count")
        return cls(n, lo, hi, counts, rgb_max, max_returns)


def expand_point_cloud_paths(paths: Sequence[str | Path]) -> list[Path]:
    """Files named directly, plus ``*.las``/``*.laz`` in named folders and glob matches, sorted."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in (".las", ".laz")))
        elif any(ch in str(p) for ch in "*?["):
            out.extend(sorted(p.parent.glob(p.name)))
        else:
            out.append(p)
    if not out:
        raise InputIOError(f"no LAS/LAZ files found in {[str(p) for p in paths]}", field="inputs")
    return out


def scan_point_clouds(
    paths: Sequence[str | Path],
    *,
    crs_override: str | None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
) -> PointCloudSurvey:
    """Scan LAS/LAZ files (or folders / globs of them) into one survey.

    All files must share one horizontal CRS (equivalent WKT counts as equal). The CRS stated in
    the workflow (``crs_override``) applies to files without one; a file whose own CRS differs
    from it is a :class:`~pipeline.errors.CRSError`.
    """
    files = [
        scan_point_cloud(p, crs_override=crs_override, chunk_points=chunk_points)
        for p in expand_point_cloud_paths(paths)
    ]
    ref = ProjCRS.from_wkt(files[0].crs)
    for info in files[1:]:
        if not ProjCRS.from_wkt(info.crs).equals(ref, ignore_axis_order=True):
            raise CRSError(
                f"horizontal CRS {ProjCRS.from_wkt(info.crs).name!r} differs from "
                f"{ref.name!r} of {files[0].path}; all tiles of a survey must share one CRS",
                path=info.path,
                field="crs",
            )
    if crs_override is not None:
        stated, _ = _split_crs(_parse_override(crs_override))
        for info in files:
            if info.crs_source == "file" and not ProjCRS.from_wkt(info.crs).equals(
                stated, ignore_axis_order=True
            ):
                raise CRSError(
                    f"the file's CRS {ProjCRS.from_wkt(info.crs).name!r} contradicts the "
                    f"workflow's `crs: {crs_override}`; remove `crs:` or fix the files",
                    path=info.path,
                    field="crs",
                )
    verticals = {f.vertical_crs for f in files if f.vertical_crs}
    sources = {f.crs_source for f in files}
    return PointCloudSurvey(
        files=tuple(files),
        crs=files[0].crs,  # type: ignore[arg-type]
        vertical_crs=verticals.pop() if len(verticals) == 1 else None,
        crs_source=sources.pop() if len(sources) == 1 else "mixed",
        chunk_points=chunk_points,
    )
