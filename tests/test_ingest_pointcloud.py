"""Ingest of LAS/LAZ surveys through the pipeline: layers, seams, mixed surveys, bad input."""

from __future__ import annotations

from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import yaml
from artifacts import artefact_sums
from rasterio.windows import from_bounds

from pipeline.cli import main
from pipeline.pointcloud.synthetic import ground_z, synthetic_points, write_las
from pipeline.runner import RunOptions, run_workflow

CANOPY = (40.0, 44.0, 46.0, 50.0, 6.0)  # east tile, local metres: x 1100-1106, y 2044-2050


def _lidar_survey(
    root: Path, *, crs: str | None = "EPSG:2154", chunk_px: int = 64, **extra: object
) -> Path:
    """Two LAZ tiles side by side (60 m each) with box buildings, one crossing the seam, and a
    small leaf-off tree in the east tile (pulses that return twice: a lidar survey)."""
    root.mkdir(parents=True, exist_ok=True)
    for i, x0 in enumerate((1000.0, 1060.0)):
        pts = synthetic_points(
            origin=(x0, 2000.0),
            seed=i,
            buildings=((50.0, 20.0, 60.0, 32.0, 7.0),)
            if i == 0
            else ((0.0, 20.0, 8.0, 32.0, 7.0),),
            canopies=() if i == 0 else (CANOPY,),
        )
        write_las(root / f"tile_{i}.laz", pts, crs=crs)
    wf = {
        "inputs": {"point_clouds": ["tile_*.laz"]},
        "grid": {"resolution_m": 0.5},
        "tiling": {"tile_size_m": 30.0, "overlap_m": 4.0},
        "stages": {
            "ingest": {
                "chunk_size_px": chunk_px,
                "point_cloud": {"ground_filter_max_window_m": 16.0},
            }
        },
        "output": "out",
        **extra,
    }
    path = root / "workflow.yaml"
    path.write_text(yaml.safe_dump(wf))
    return path


def test_point_cloud_survey_gives_every_layer(tmp_path: Path) -> None:
    wf = _lidar_survey(tmp_path / "s")
    res = run_workflow(wf, RunOptions(workers=2, stages="ingest"))
    m = res.manifest
    assert set(m.artifacts) >= {
        "ortho", "dsm", "dtm", "ndsm", "dtm_interpolated", "classes", "multi_return",
        "plane_residual",
    }  # fmt: skip
    assert m.working_crs == "EPSG:2154"
    assert {i.role for i in m.inputs} == {"point_cloud"}
    with rasterio.open(res.out_dir / m.artifacts["dtm"]) as dtm:
        z = dtm.read(1, masked=True)
        rows, cols = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
        xs, ys = rasterio.transform.xy(dtm.transform, rows, cols)
    truth = ground_z(np.reshape(xs, z.shape), np.reshape(ys, z.shape))
    assert float(np.ma.median(np.ma.abs(z - truth))) < 0.05
    with (
        rasterio.open(res.out_dir / m.artifacts["ndsm"]) as ndsm,
        rasterio.open(res.out_dir / m.artifacts["classes"]) as classes,
    ):
        # The building across the LAZ seam (x 1050-1068, y 2020-2032) stands 7 m, seamlessly.
        w = from_bounds(1051, 2021, 1067, 2031, ndsm.transform)
        roof = ndsm.read(1, window=w, masked=True)
        assert roof.count() == roof.size and abs(float(np.ma.median(roof)) - 7.0) < 0.2
        assert (classes.read(1, window=w) == 6).mean() > 0.95
    with rasterio.open(res.out_dir / m.artifacts["multi_return"]) as split:
        # single-return pulses but in the tree: share 0 wherever else a pulse landed, 1 there
        share = split.read(1, masked=True)
        tree = from_bounds(1100.5, 2044.5, 1105.5, 2049.5, split.transform)
        assert share.count() > 0.9 * share.size
        assert float(split.read(1, window=tree, masked=True).min()) == 1.0
        share[from_bounds(1099.5, 2043.5, 1106.5, 2050.5, split.transform).toslices()] = 0
        assert float(share.max()) == 0.0
    assert m.artifacts["plane_residual"] == "rasters/plane_residual.tif"
    with rasterio.open(res.out_dir / m.artifacts["plane_residual"]) as plane:
        assert plane.dtypes == ("float32",) and plane.nodata == -9999.0
        resid = plane.read(1, masked=True)
        assert resid.count() > 0.9 * resid.size
        # flat roofs and ground with 2 cm noise: ~2 cm; a few cells straddle a roof edge
        assert float(np.ma.median(resid)) < 0.03 and float(np.ma.min(resid)) >= 0.0
        # The roof across the seam is two flat halves 0.2 m apart at x = 1060 (each tile's
        # roof sits on the ground at its own corner): ~0 inside a half, a step at 1060.
        w = from_bounds(1051, 2021, 1058.5, 2031, plane.transform)
        west = plane.read(1, window=w, masked=True)
        step = plane.read(1, window=from_bounds(1059.5, 2021, 1060.5, 2031, plane.transform))
        assert west.count() == west.size and float(west.max()) < 0.01
        assert float(step.min()) > 0.03


def test_result_does_not_depend_on_the_chunking(tmp_path: Path) -> None:
    a = run_workflow(
        _lidar_survey(tmp_path / "a", chunk_px=64), RunOptions(workers=2, stages="ingest")
    )
    b = run_workflow(
        _lidar_survey(tmp_path / "b", chunk_px=1024), RunOptions(workers=2, stages="ingest")
    )
    for layer in ("dsm", "classes", "ortho", "multi_return", "plane_residual"):
        with (
            rasterio.open(a.out_dir / a.manifest.artifacts[layer]) as ra,
            rasterio.open(b.out_dir / b.manifest.artifacts[layer]) as rb,
        ):
            assert np.array_equal(ra.read(), rb.read()), layer
    with (
        rasterio.open(a.out_dir / "rasters/dtm.tif") as ra,
        rasterio.open(b.out_dir / "rasters/dtm.tif") as rb,
    ):
        np.testing.assert_allclose(ra.read(), rb.read(), atol=1e-3)


def test_geotiff_layers_win_over_the_point_cloud(tmp_path: Path) -> None:
    wf = _lidar_survey(tmp_path / "s")
    out = run_workflow(wf, RunOptions(workers=1, stages="ingest")).out_dir
    # Reuse the lidar DTM as a "GeoTIFF DTM" shifted by 1 m: the mixed survey must take it.
    with rasterio.open(out / "rasters/dtm.tif") as src:
        profile = src.profile | {"driver": "GTiff"}
        data = src.read(1)
    data = np.where(data == -9999, data, data + 1.0)
    with rasterio.open(tmp_path / "s" / "dtm.tif", "w", **profile) as dst:
        dst.write(data, 1)
    doc = yaml.safe_load(wf.read_text())
    doc["inputs"]["dtm"] = "dtm.tif"
    doc["output"] = "mixed"
    wf.write_text(yaml.safe_dump(doc))
    m = run_workflow(wf, RunOptions(workers=1, stages="ingest")).manifest
    assert "dtm_interpolated" not in m.artifacts  # the DTM is not ours to flag
    with rasterio.open(tmp_path / "s/mixed/rasters/dtm.tif") as mixed:
        np.testing.assert_allclose(mixed.read(1), data, atol=1e-4)


def test_laz_without_crs_and_no_crs_in_workflow(tmp_path: Path, capsys) -> None:
    wf = _lidar_survey(tmp_path / "s", crs=None)
    assert main(["run", str(wf), "--workers", "1", "--stages", "ingest"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tile_0.laz" in err and "crs:" in err
    out = tmp_path / "s" / "out"
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]
    # Stating it fixes it.
    doc = yaml.safe_load(wf.read_text())
    doc["crs"] = "EPSG:2154"
    wf.write_text(yaml.safe_dump(doc))
    assert main(["run", str(wf), "--workers", "1", "--stages", "ingest"]) == 0


def test_file_that_is_not_las(tmp_path: Path, capsys) -> None:
    wf = _lidar_survey(tmp_path / "s")
    (tmp_path / "s" / "tile_1.laz").write_bytes(b"this is not a point cloud" * 10)
    assert main(["run", str(wf), "--workers", "1", "--stages", "ingest"]) == 2
    err = capsys.readouterr().err
    assert "tile_1.laz" in err


def test_rerun_of_a_point_cloud_survey_executes_nothing(tmp_path: Path) -> None:
    wf = _lidar_survey(tmp_path / "s")
    first = run_workflow(wf, RunOptions(workers=1, stages="ingest"))
    sums = artefact_sums(first.out_dir)
    again = run_workflow(wf, RunOptions(workers=1, stages="ingest")).manifest
    assert all(s.tasks_executed == 0 for s in again.stages)
    assert artefact_sums(first.out_dir) == sums


@pytest.mark.realdata
@pytest.mark.slow
def test_montpellier_workflow_against_ign_rasters(
    shared_data: Path, shared_workflow, tmp_path: Path
) -> None:
    res = run_workflow(shared_workflow("montpellier"), RunOptions(out=tmp_path, workers=2))
    m = res.manifest
    assert m.vertical_datum == "EPSG:5720" and "ortho" in m.artifacts  # RGB from BD ORTHO
    ref = shared_data / "montpellier" / "reference"
    stats = {}
    for layer in ("dsm", "dtm"):
        with (
            rasterio.open(tmp_path / m.artifacts[layer]) as ours,
            rasterio.open(ref / f"{layer}_77055_627760_50cm.tif") as theirs,
        ):
            w = from_bounds(*theirs.bounds, transform=ours.transform)
            diff = np.ma.abs(ours.read(1, window=w, masked=True) - theirs.read(1, masked=True))
            d = diff.compressed()
            assert d.size > 0.95 * diff.size
            stats[layer] = np.percentile(d, [50, 90, 95])
    assert stats["dsm"][0] <= 0.10 and stats["dsm"][1] <= 1.5
    assert stats["dtm"][0] <= 0.05 and stats["dtm"][2] <= 0.3


@pytest.mark.realdata
@pytest.mark.slow
def test_delft_workflow_ndsm_under_bgt_footprints(
    shared_data: Path, shared_workflow, tmp_path: Path
) -> None:
    import geopandas as gpd
    from rasterio.features import rasterize

    res = run_workflow(shared_workflow("delft"), RunOptions(out=tmp_path, workers=2))
    m = res.manifest
    assert m.vertical_datum == "EPSG:5709" and m.working_crs == "EPSG:28992"
    bgt = gpd.read_file(shared_data / "delft" / "bgt_pand.sqlite").to_crs(28992)
    bgt = bgt[bgt.area > 20].reset_index(drop=True)
    with rasterio.open(tmp_path / m.artifacts["ndsm"]) as src:
        ndsm = src.read(1, masked=True)
        labels = rasterize(
            ((g, i + 1) for i, g in enumerate(bgt.geometry)),
            out_shape=ndsm.shape,
            transform=src.transform,
            fill=0,
            dtype="int32",
        )
    inside = (labels > 0) & ~np.ma.getmaskarray(ndsm)
    lab, val = labels[inside], ndsm.data[inside]
    medians = np.array([np.median(val[lab == k]) for k in np.unique(lab)])
    assert len(medians) >= 0.9 * len(bgt)
    assert (medians > 2.0).mean() >= 0.95


def _segment_cloud(
    root: Path, cloud: str, segment: dict, name: str
) -> tuple[gpd.GeoDataFrame, dict[str, str]]:
    """Ingest, tile and segment one LAZ file of ``root`` (0.5 m grid, one 60 m tile) with the
    segment stage's parameters ``segment``: the footprints and the manifest's artifacts."""
    wf = {
        "inputs": {"point_clouds": [cloud]},
        "grid": {"resolution_m": 0.5},
        "tiling": {"tile_size_m": 60.0, "overlap_m": 4.0},
        "stages": {"segment": segment},
        "output": name,
    }
    path = root / f"{name}.yaml"
    path.write_text(yaml.safe_dump(wf))
    res = run_workflow(path, RunOptions(workers=1, stages="ingest,tile,segment"))
    return gpd.read_file(res.out_dir / res.manifest.artifacts["buildings"]), res.manifest.artifacts


def test_split_pulse_layer_reaches_the_segment_stage(tmp_path: Path) -> None:
    """A smooth flat-topped crown whose pulses all split passes the nDSM rule's height and
    roughness gates like a roof; the ingest's multi_return layer lets the segment stage drop
    it (and only it): without the gate it comes out as a second building."""
    root = tmp_path / "s"
    root.mkdir()
    pts = synthetic_points(
        buildings=((12.0, 12.0, 24.0, 22.0, 6.0),),
        canopies=((34.0, 30.0, 48.0, 42.0, 7.0),),
        rgb=False,
    )
    write_las(root / "trees.laz", pts, crs="EPSG:2154")

    kept, _ = _segment_cloud(root, "trees.laz", {}, "gated")
    assert len(kept) == 1
    c = kept.geometry.iloc[0].centroid
    assert abs(c.x - 1018.0) < 1.0 and abs(c.y - 2017.0) < 1.0  # the building
    assert len(_segment_cloud(root, "trees.laz", {"multi_return_max": None}, "ungated")[0]) == 2


def test_planar_roof_layer_reaches_the_segment_stage(tmp_path: Path) -> None:
    """A dense crown (every pulse returns once, from a rough top) passes the split-pulse gate;
    the ingest's plane_residual layer lets the segment stage drop it (and only it): without
    the planar-roof test it comes out as a second building. A photogrammetric cloud (no pulse
    returned twice) gets no plane_residual layer, so the test cannot remove its roofs."""
    root = tmp_path / "s"
    root.mkdir()
    scene = {"buildings": ((12.0, 12.0, 24.0, 22.0, 6.0),), "rgb": False}
    crown = {"dense_crowns": ((34.0, 30.0, 46.0, 42.0, 7.0),)}
    lidar = {"canopies": ((4.0, 44.0, 10.0, 50.0, 6.0),)}  # some pulses split: lidar
    write_las(root / "lidar.laz", synthetic_points(**scene, **crown, **lidar), crs="EPSG:2154")
    write_las(root / "photo.laz", synthetic_points(**scene), crs="EPSG:2154")

    kept, artifacts = _segment_cloud(root, "lidar.laz", {}, "gated")
    assert "plane_residual" in artifacts
    assert len(kept) == 1
    c = kept.geometry.iloc[0].centroid
    assert abs(c.x - 1018.0) < 1.0 and abs(c.y - 2017.0) < 1.0  # the building
    ungated = _segment_cloud(root, "lidar.laz", {"planar_seed_max_m": None}, "ungated")
    assert len(ungated[0]) == 2
    photo, artifacts = _segment_cloud(root, "photo.laz", {}, "photo")
    assert "plane_residual" not in artifacts and len(photo) == 1
