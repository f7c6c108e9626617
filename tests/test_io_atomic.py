"""Atomic writes: nothing half-written at a final path, and a full disk named as such."""

from __future__ import annotations

import errno
import pickle
import shutil
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
import rasterio.errors
from affine import Affine
from pyproj import CRS

from pipeline.errors import OutputSpaceError, PipelineError
from pipeline.io import atomic
from pipeline.io.atomic import atomic_path, write_bytes_atomic
from pipeline.io.cog import write_geotiff

Usage = namedtuple("Usage", "total used free")
WKT = CRS.from_epsg(5186).to_wkt()
TRANSFORM = Affine(0.1, 0, 200000, 0, -0.1, 550000)


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if atomic.TMP_MARKER in p.name]


def test_a_failed_write_leaves_neither_the_file_nor_its_temporary(tmp_path: Path) -> None:
    final = tmp_path / "a.json"
    with pytest.raises(RuntimeError), atomic_path(final) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer died")
    assert not final.exists() and not _leftovers(tmp_path)


def test_enospc_is_named_with_the_file_and_the_space_left(tmp_path: Path) -> None:
    final = tmp_path / "rasters" / "dsm.tif"
    with pytest.raises(OutputSpaceError) as info, atomic_path(final) as tmp:
        tmp.write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")
    msg = str(info.value)
    assert msg.startswith(f"{final}: cannot write: no space left on its file system (")
    assert "MiB free" in msg and "--out" in msg
    assert isinstance(info.value, PipelineError)  # the CLI: "twin: failed: ...", exit 1
    assert not final.exists() and not _leftovers(final.parent)
    # a task's error crosses to the dask client pickled
    again = pickle.loads(pickle.dumps(info.value))
    assert type(again) is OutputSpaceError and str(again) == msg


def test_gdal_write_failed_on_a_full_disk_is_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """GDAL logs the ENOSPC and raises only "Write failed"; the space left tells them apart."""
    final = tmp_path / "ndsm.tif"
    data = np.zeros((1, 64, 64), np.float32)

    def full_disk_write(*args, **kwargs):
        raise rasterio.errors.RasterioIOError("Write failed. See previous exception for details.")

    monkeypatch.setattr("rasterio.io.DatasetWriter.write", full_disk_write)
    monkeypatch.setattr(shutil, "disk_usage", lambda _: Usage(10 * 2**30, 10 * 2**30, 3 * 2**20))
    with pytest.raises(OutputSpaceError, match=r"ndsm\.tif: cannot write: .*\(3\.0 MiB free\)"):
        write_geotiff(final, data, crs_wkt=WKT, transform=TRANSFORM, nodata=None)
    assert not final.exists() and not _leftovers(tmp_path)
    # the same failure with space to spare is some other problem: passed on unchanged
    monkeypatch.setattr(shutil, "disk_usage", lambda _: Usage(10 * 2**30, 2**30, 9 * 2**30))
    with pytest.raises(rasterio.errors.RasterioIOError, match="Write failed"):
        write_geotiff(final, data, crs_wkt=WKT, transform=TRANSFORM, nodata=None)


def test_a_complete_write_replaces_the_old_file(tmp_path: Path) -> None:
    final = tmp_path / "index.json"
    write_bytes_atomic(final, b"old")
    write_bytes_atomic(final, b"new")
    assert final.read_bytes() == b"new" and not _leftovers(tmp_path)


def _full_disk_task() -> None:
    try:
        raise rasterio.errors.RasterioIOError("Write failed. See previous exception for details.")
    except OSError as exc:
        raise OutputSpaceError("OUT/rasters/dsm.tif: cannot write: no space left") from exc


def test_a_full_disk_in_a_task_comes_back_as_its_result(tmp_path: Path) -> None:
    """Raised on a worker it would be retried and, pickled with its GDAL cause, reach the
    client as a bare ``Exception``; returned, it arrives with its type and message."""
    from distributed.protocol import pickle as dask_pickle

    from pipeline.runner.tasks import TaskReportedError, execute_task

    result = execute_task(_full_disk_task, {}, str(tmp_path), ())
    assert isinstance(result, TaskReportedError)
    assert result.error.__cause__ is None and "RasterioIOError" in result.traceback
    back = dask_pickle.loads(dask_pickle.dumps(result))
    assert type(back.error) is OutputSpaceError
    assert str(back.error) == "OUT/rasters/dsm.tif: cannot write: no space left"


def test_a_geopackage_on_a_full_disk_is_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """pyogrio's GeoPackage writer on a full file system (measured on a 200 KiB tmpfs) raises
    DataSourceError("Failed to commit transaction"), a RuntimeError."""
    import geopandas as gpd
    import pyogrio
    import shapely
    from pyogrio.errors import DataSourceError

    from pipeline.io.vector import write_gpkg

    def full_disk_write(*args, **kwargs):
        raise DataSourceError("Failed to commit transaction")

    monkeypatch.setattr(pyogrio, "write_dataframe", full_disk_write)
    monkeypatch.setattr(shutil, "disk_usage", lambda _: Usage(10 * 2**30, 10 * 2**30, 0))
    frame = gpd.GeoDataFrame({"id": ["b1"]}, geometry=[shapely.box(0, 0, 1, 1)], crs=5186)
    final = tmp_path / "buildings.gpkg"
    with pytest.raises(OutputSpaceError, match=r"buildings\.gpkg: cannot write: .*commit"):
        write_gpkg({"buildings": frame}, final)
    assert not final.exists() and not _leftovers(tmp_path)
