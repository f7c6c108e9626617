"""Workflows for the small real datasets kept outside the repository (``../shared/data``).

The data stay where they are; ``twin workflow NAME --data DIR`` writes a workflow YAML that
reads them in place. Each entry below says which files of the dataset's folder feed which
input, and the few settings the files cannot state themselves (a CRS the LAZ lack, a grid that
lines up with a reference raster), with the reason written into the YAML as a comment.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from pipeline.errors import UserInputError
from pipeline.io.atomic import write_bytes_atomic

if TYPE_CHECKING:
    from pipeline.config import Workflow

#: Heights of every dataset here are orthometric; export needs the geoid to reach ECEF.
_GEOID = {"export": {"geoid_grid": "egm96_15.gtx"}}
#: The RGB and colour-infrared BD ORTHO images of tile 77055_627760 (both Montpellier inputs).
_MONTPELLIER_IMAGES = {
    "orthophoto": "ortho_rgb_77055_627760_20cm.tif",
    "nir": "ortho_irc_77055_627760_20cm.tif",
}
_MONTPELLIER_NOTES = (
    "inputs.nir_band 1: band 1 of the colour-infrared image is near infrared",
    "heights are orthometric (IGN69): export needs the geoid (docs/export.md)",
)


@dataclass(frozen=True)
class SharedDataset:
    """One dataset folder and how a workflow reads it."""

    name: str
    folder: str
    title: str
    files: Mapping[str, str | tuple[str, ...]]
    """Workflow input key -> path(s) under the folder; globs allowed for ``point_clouds``."""
    settings: Mapping[str, Any]
    """Every other workflow key; ``inputs`` entries merge with :attr:`files`."""
    notes: tuple[str, ...]
    """Why the settings are what they are (comment lines of the written YAML)."""


DATASETS: dict[str, SharedDataset] = {
    d.name: d
    for d in (
        SharedDataset(
            name="alexandria",
            folder="alexandria",
            title="Alexandria, Virginia: 2 m DSM/DTM and 84 building records",
            files={
                "dsm": "dsm.tif",
                "dtm": "dtm.tif",
                "records": "buildings.geojson",
            },
            settings={"tiling": {"tile_size_m": 200.0, "overlap_m": 10.0}, "stages": _GEOID},
            notes=("heights are orthometric (NAVD88): export needs the geoid (docs/export.md)",),
        ),
        SharedDataset(
            name="delft",
            folder="delft",
            title="Delft: two AHN3 lidar tiles (no colour) and 160 BGT building records",
            files={
                "point_clouds": ("ahn3_cropped_1.laz", "ahn3_cropped_2.laz"),
                "records": "bgt_pand.sqlite",
            },
            settings={
                "crs": "EPSG:7415",
                "grid": {"resolution_m": 0.5},
                "tiling": {"tile_size_m": 100.0, "overlap_m": 10.0},
                "stages": _GEOID,
            },
            notes=(
                "crs: RD New + NAP heights; the LAZ files state no CRS",
                "grid.resolution_m 0.5: about 2.5 points per cell here (docs/pointcloud.md)",
                "heights are orthometric (NAP): export needs the geoid (docs/export.md)",
            ),
        ),
        SharedDataset(
            name="montpellier",
            folder="montpellier",
            title="Montpellier: six IGN LiDAR HD tiles and the RGB/IRC orthophotos of one",
            files={
                **_MONTPELLIER_IMAGES,
                "point_clouds": ("test_data_*_LA93_IGN69.laz",),
            },
            settings={
                "inputs": {"nir_band": 1},
                "crs": "EPSG:2154+5720",
                "grid": {"resolution_m": 0.5, "origin_m": [0.25, 0.25]},
                "tiling": {"tile_size_m": 25.0, "overlap_m": 4.0},
                "stages": _GEOID,
            },
            notes=(
                "crs: Lambert-93 + IGN69; the LAZ files state no vertical datum",
                "grid: IGN's 0.5 m grid, so DSM/DTM compare cell by cell with reference/",
                *_MONTPELLIER_NOTES,
            ),
        ),
        SharedDataset(
            name="montpellier-rasters",
            folder="montpellier",
            title="Montpellier tile 77055_627760 from IGN's 0.5 m DSM/DTM and its orthophotos",
            files={
                **_MONTPELLIER_IMAGES,
                "dsm": "reference/dsm_77055_627760_50cm.tif",
                "dtm": "reference/dtm_77055_627760_50cm.tif",
            },
            settings={
                "inputs": {"nir_band": 1},
                "grid": {"resolution_m": 0.2},
                "tiling": {"tile_size_m": 25.0, "overlap_m": 4.0},
                "stages": _GEOID,
            },
            notes=(
                "grid.resolution_m 0.2: the orthophoto's GSD, not the DSM's 0.5 m",
                *_MONTPELLIER_NOTES,
            ),
        ),
    )
}


def default_data_dir(beside: Path | None = None) -> Path:
    """``$TWIN_SHARED_DATA``, else ``shared/data`` beside the folder ``beside`` (default: the
    current folder, i.e. ``../shared/data``). The tests and benchmarks pass the checkout."""
    env = os.environ.get("TWIN_SHARED_DATA")
    if env:
        return Path(env)
    return (Path("..") if beside is None else beside.parent) / "shared" / "data"


def _located(folder: Path, pattern: str, *, field: str) -> str:
    path = folder / pattern
    is_glob = any(c in pattern for c in "*?[")
    if not (glob.glob(str(path)) if is_glob else path.is_file()):
        what = "no file matches" if is_glob else "file not found"
        raise UserInputError(f"{what} (expected by the workflow's {field})", path=path)
    return str(path)


def dataset_workflow(name: str, data_dir: str | Path, *, dest: str | Path) -> tuple[Workflow, str]:
    """The workflow of dataset ``name`` under ``data_dir``, validated, and its YAML text.

    Input paths are absolute, so the YAML may live anywhere; ``output`` is ``out/NAME`` beside
    ``dest``.

    Raises
    ------
    UserInputError
        ``name`` is not a known dataset, or a file it needs is missing under ``data_dir``
        (the message names the file and the input key).
    """
    # Imported here: the config models pull in every stage's parameters (~1.8 s), and the
    # CLI lists the datasets on every start.
    from pipeline.config import parse_workflow

    try:
        dataset = DATASETS[name]
    except KeyError:
        known = ", ".join(sorted(DATASETS))
        raise UserInputError(f"unknown dataset {name!r} (known: {known})") from None
    folder = Path(data_dir).resolve() / dataset.folder
    if not folder.is_dir():
        raise UserInputError(
            "dataset folder not found (give the shared data folder with --data or "
            "TWIN_SHARED_DATA)",
            path=folder,
        )
    inputs: dict[str, Any] = {}
    for key, rel in dataset.files.items():
        if isinstance(rel, tuple):
            inputs[key] = [_located(folder, r, field=f"inputs.{key}") for r in rel]
        else:
            inputs[key] = _located(folder, rel, field=f"inputs.{key}")
    settings = dict(dataset.settings)
    data = {
        "name": dataset.name,
        "inputs": {**inputs, **settings.pop("inputs", {})},
        **settings,
        "output": f"out/{dataset.name}",
    }
    workflow = parse_workflow(data, path=Path(dest))
    header = [
        f"{dataset.title}.",
        f"Written by `twin workflow {name} --data {Path(data_dir)}`.",
        f"Files read in place from {folder} (what they are: that folder's README).",
        *dataset.notes,
    ]
    text = "".join(f"# {line}\n" for line in header) + yaml.safe_dump(data, sort_keys=False)
    return workflow, text


def write_dataset_workflow(name: str, data_dir: str | Path, dest: str | Path) -> Workflow:
    """Write the workflow YAML of dataset ``name`` to ``dest`` atomically; returns it parsed."""
    workflow, text = dataset_workflow(name, data_dir, dest=dest)
    write_bytes_atomic(dest, text.encode("utf-8"))
    return workflow
