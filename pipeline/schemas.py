"""JSON Schemas generated from the pydantic models into ``schemas/``.

The models are the single source of truth; ``twin schema --check`` (run in CI) fails when a
checked-in schema differs from what the models generate.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from pipeline.io.atomic import write_bytes_atomic

DRAFT = "https://json-schema.org/draft/2020-12/schema"


def _registry() -> dict[str, Callable[[], type[BaseModel]]]:
    """File name -> model. Imported lazily so the CLI stays fast."""

    def workflow() -> type[BaseModel]:
        from pipeline.config import Workflow

        return Workflow

    def manifest() -> type[BaseModel]:
        from pipeline.manifest import Manifest

        return Manifest

    def building_heights() -> type[BaseModel]:
        from pipeline.heights import BuildingHeights

        return BuildingHeights

    def crosscheck_report() -> type[BaseModel]:
        from pipeline.crosscheck import CrosscheckReport

        return CrosscheckReport

    def building() -> type[BaseModel]:
        from pipeline.building import BuildingProperties

        return BuildingProperties

    def twin_index() -> type[BaseModel]:
        from pipeline.export.index import TwinIndex

        return TwinIndex

    def model_card() -> type[BaseModel]:
        from pipeline.segmentation.card import ModelCard

        return ModelCard

    def eval_report() -> type[BaseModel]:
        from pipeline.evaluation.report import EvalReport

        return EvalReport

    models: dict[str, Callable[[], type[BaseModel]]] = {
        "workflow.schema.json": workflow,
        "manifest.schema.json": manifest,
        "building.schema.json": building,
        "building-heights.schema.json": building_heights,
        "crosscheck-report.schema.json": crosscheck_report,
        "twin-index.schema.json": twin_index,
        "model-card.schema.json": model_card,
        "eval-report.schema.json": eval_report,
    }
    try:
        from pipeline.ar import models as ar_models
    except ImportError:
        ar_models = None
    if ar_models is not None:
        for file_name, cls_name in (
            ("ar-observation.schema.json", "Observation"),
            ("ar-registrations.schema.json", "Registrations"),
        ):
            cls = getattr(ar_models, cls_name, None)
            if cls is not None:
                models[file_name] = lambda cls=cls: cls
    return models


def generate() -> dict[str, dict[str, Any]]:
    """File name -> JSON Schema document."""
    out = {}
    for name, model in sorted(_registry().items()):
        schema = model().model_json_schema(mode="serialization")
        out[name] = {"$schema": DRAFT, "$id": name, **schema}
    return out


def _text(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def write_schemas(directory: Path) -> list[Path]:
    written = []
    for name, doc in generate().items():
        path = directory / name
        write_bytes_atomic(path, _text(doc).encode())
        written.append(path)
    return written


def check_schemas(directory: Path) -> list[str]:
    """Lines describing every stale, missing or unexpected schema file (empty: up to date)."""
    problems = []
    expected = generate()
    for name, doc in expected.items():
        path = directory / name
        if not path.is_file():
            problems.append(f"{path}: missing")
        elif path.read_text() != _text(doc):
            problems.append(f"{path}: differs from the models")
    if directory.is_dir():
        for path in sorted(directory.glob("*.schema.json")):
            if path.name not in expected:
                problems.append(f"{path}: no model generates it")
    return problems
