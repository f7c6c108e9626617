"""LAS/LAZ scanning: header info, CRS, streaming, and every bad-input case of issue 3."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import CRSError, InputDataError, InputIOError, UserInputError
from pipeline.pointcloud import iter_chunks, scan_point_cloud, scan_point_clouds
from pipeline.pointcloud.synthetic import synthetic_points, write_las

# Byte offsets of LAS header doubles (same for LAS 1.0-1.4 and for LAZ, whose header is plain).
X_OFFSET_AT, MAX_X_AT = 155, 179


def _small(n_side: float = 10.0, **kw) -> dict[str, np.ndarray]:
    return synthetic_points(size_m=n_side, density_per_m2=10.0, buildings=(), **kw)


@pytest.fixture()
def laz(tmp_path: Path) -> Path:
    return write_las(tmp_path / "ok.laz", _small(), crs="EPSG:2154")


def test_scan_reads_header_info_and_crs(laz: Path) -> None:
    info = scan_point_cloud(laz)
    assert info.point_count == 1000
    assert info.point_format == 7
    assert info.crs is not None and "Lambert-93" in info.crs
    assert info.crs_source == "file"
    assert info.vertical_crs is None
    assert info.has_class([2]) and not info.has_class([6])
    assert info.has_rgb and info.rgb_max == 160 * 256
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    assert 1000 <= xmin < xmax <= 1010 and 2000 <= ymin < ymax <= 2010


def test_compound_crs_records_vertical_datum(tmp_path: Path) -> None:
    path = write_las(tmp_path / "nap.laz", _small(), crs="EPSG:7415")
    survey = scan_point_clouds([path], crs_override=None)
    assert survey.vertical_crs == "EPSG:5709"
    assert "RD New" in survey.crs and "NAP" not in survey.crs  # horizontal part only


def test_override_supplies_missing_crs_and_vertical(tmp_path: Path) -> None:
    path = write_las(tmp_path / "nocrs.laz", _small())
    survey = scan_point_clouds([path], crs_override="EPSG:7415")
    assert survey.crs_source == "workflow"
    assert survey.vertical_crs == "EPSG:5709"


def test_no_crs_and_no_override_says_state_crs(tmp_path: Path) -> None:
    path = write_las(tmp_path / "nocrs.laz", _small())
    with pytest.raises(CRSError) as err:
        scan_point_clouds([path], crs_override=None)
    assert isinstance(err.value, UserInputError)
    assert err.value.path == str(path) and err.value.field == "crs"
    assert "crs: EPSG:28992" in str(err.value)


def test_override_contradicting_file_crs(laz: Path) -> None:
    with pytest.raises(CRSError, match="contradicts"):
        scan_point_clouds([laz], crs_override="EPSG:28992")


def test_tiles_with_different_crs(tmp_path: Path, laz: Path) -> None:
    other = write_las(tmp_path / "other.laz", _small(), crs="EPSG:28992")
    with pytest.raises(CRSError, match="share one CRS"):
        scan_point_clouds([laz, other], crs_override=None)


def test_unparsable_override(tmp_path: Path) -> None:
    path = write_las(tmp_path / "nocrs.laz", _small())
    with pytest.raises(CRSError, match="EPSG:28992"):
        scan_point_clouds([path], crs_override="EPSG:not-a-code")


def test_not_las(tmp_path: Path) -> None:
    path = tmp_path / "image.laz"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(500))
    with pytest.raises(InputIOError) as err:
        scan_point_cloud(path, crs_override="EPSG:2154")
    assert err.value.path == str(path) and "LASF" in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputIOError, match="not found"):
        scan_point_cloud(tmp_path / "absent.laz")


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_truncated_file(tmp_path: Path, suffix: str) -> None:
    whole = write_las(tmp_path / f"whole{suffix}", _small(20.0), crs="EPSG:2154")
    data = whole.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InputIOError, match="truncated") as err:
        scan_point_cloud(cut)
    assert err.value.path == str(cut)


def _patch_double(path: Path, at: int, value: float) -> None:
    data = bytearray(path.read_bytes())
    data[at : at + 8] = struct.pack("<d", value)
    path.write_bytes(bytes(data))


def test_header_bounds_disagree_with_points(tmp_path: Path) -> None:
    path = write_las(tmp_path / "bounds.laz", _small(), crs="EPSG:2154")
    _patch_double(path, MAX_X_AT, 1005.0)  # points reach x = 1010
    with pytest.raises(InputDataError, match="header disagrees") as err:
        scan_point_cloud(path)
    assert err.value.field == "header.max_x"


def test_nan_coordinates(tmp_path: Path) -> None:
    pts = _small()
    pts["y"][17] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # NaN cast to int32 while writing
        path = write_las(tmp_path / "nan.laz", pts, crs="EPSG:2154")
    with pytest.raises(InputDataError, match="point 17 has a NaN") as err:
        scan_point_cloud(path)
    assert err.value.field == "y"


def test_nan_header_offset(tmp_path: Path) -> None:
    path = write_las(tmp_path / "nanoff.las", _small(), crs="EPSG:2154")
    _patch_double(path, X_OFFSET_AT, float("nan"))
    with pytest.raises(InputDataError, match="not finite") as err:
        scan_point_cloud(path)
    assert err.value.field == "header.offset"


def test_iter_chunks_streams_in_bounded_chunks(tmp_path: Path) -> None:
    path = write_las(tmp_path / "big.laz", _small(30.0), crs="EPSG:2154")
    sizes = [len(c) for c in iter_chunks(path, chunk_points=1000)]
    assert sum(sizes) == 9000 and max(sizes) <= 1000 and len(sizes) >= 9
    info = scan_point_cloud(path, chunk_points=1000)
    assert info.point_count == 9000


def test_folder_and_glob_inputs(tmp_path: Path) -> None:
    for i in range(2):
        write_las(tmp_path / f"t{i}.laz", _small(seed=i), crs="EPSG:2154")
    (tmp_path / "notes.txt").write_text("not a tile")
    assert len(scan_point_clouds([tmp_path], crs_override=None).files) == 2
    assert len(scan_point_clouds([tmp_path / "t*.laz"], crs_override=None).files) == 2
    with pytest.raises(InputIOError, match="no LAS/LAZ"):
        scan_point_clouds([tmp_path / "none*.laz"], crs_override=None)


def test_all_zero_rgb_is_no_colour(tmp_path: Path) -> None:
    pts = _small()
    for band in ("red", "green", "blue"):
        pts[band][:] = 0
    info = scan_point_cloud(write_las(tmp_path / "grey.laz", pts, crs="EPSG:2154"))
    assert info.has_rgb_field and not info.has_rgb
