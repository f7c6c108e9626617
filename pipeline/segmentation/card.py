"""Model cards: what an ONNX segmentation model expects and what it returns.

A card is a YAML or JSON file beside the ``.onnx`` (same stem, ``.card.yaml`` / ``.card.json``).
It names the input channels (see :mod:`pipeline.segmentation.channels`), their normalisation
``(x - mean) / std``, the ground sampling distance the model was trained at, the window it runs
on, the output classes and which is "building", and where the model came from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import InputDataError, InputIOError

CARD_SUFFIXES = (".card.yaml", ".card.yml", ".card.json")


class ModelCardError(InputDataError):
    """A model card is missing, unparsable or inconsistent (with itself or with its graph)."""


class ChannelNorm(BaseModel):
    """One input channel: its name and the affine normalisation ``(x - mean) / std``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(description="Channel name, e.g. red, green, blue, ndsm, dsm_slope.")
    mean: float = 0.0
    std: float = Field(1.0, gt=0.0)


class Provenance(BaseModel):
    """How the model was made (free-form where the trainer has more to say)."""

    model_config = ConfigDict(extra="allow")

    data: str = Field(description="What the model was trained on.")
    train_seeds: list[int] = Field(default_factory=list)
    validation_seeds: list[int] = Field(default_factory=list)
    torch_seed: int | None = None
    epochs: int | None = None
    patches_per_epoch: int | None = None
    validation_metrics: dict[str, float] = Field(default_factory=dict)
    script: str | None = None


class ModelCard(BaseModel):
    """Card of an ONNX semantic-segmentation model (input NCHW float32, output NCHW)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    version: str
    kind: Literal["onnx", "rule"] = Field(
        "onnx", description="onnx: a graph beside the card; rule: the documented nDSM rule."
    )
    description: str = ""
    channels: list[ChannelNorm] = Field(min_length=1)
    gsd_m: float = Field(gt=0.0, description="Pixel size the model expects, metres.")
    window_px: int = Field(ge=16, description="Side of the square inference window, model px.")
    overlap_px: int = Field(ge=0, description="Overlap of neighbouring windows, model px.")
    classes: list[str] = Field(min_length=2)
    building_class: int = Field(ge=0, description="Index of the building class in `classes`.")
    edge_class: int | None = Field(
        None, ge=0, description="Optional class of building-edge pixels (counted as building)."
    )
    output: Literal["logits", "probabilities"] = "logits"
    input_name: str | None = Field(None, description="Graph input name; None = the only input.")
    licence: str
    provenance: Provenance

    @model_validator(mode="after")
    def _check(self) -> ModelCard:
        names = [c.name for c in self.channels]
        if len(set(names)) != len(names):
            raise ValueError(f"channels repeat a name: {names}")
        n = len(self.classes)
        if self.building_class >= n:
            raise ValueError(f"building_class {self.building_class} outside classes (n={n})")
        if self.edge_class is not None and (
            self.edge_class >= n or self.edge_class == self.building_class
        ):
            raise ValueError(f"edge_class {self.edge_class} invalid for {n} classes")
        if 2 * self.overlap_px >= self.window_px:
            raise ValueError("overlap_px must be less than half of window_px")
        return self

    @property
    def channel_names(self) -> list[str]:
        return [c.name for c in self.channels]

    @property
    def source(self) -> str:
        """``name/version``, the value of the ``source`` column of the buildings layer."""
        return f"{self.name}/{self.version}"


def card_path_for(model_path: str | Path) -> Path:
    """The card file beside ``model_path`` (``x.onnx`` -> ``x.card.yaml`` or ``.card.json``)."""
    p = Path(model_path)
    for suffix in CARD_SUFFIXES:
        cand = p.with_name(p.stem + suffix)
        if cand.exists():
            return cand
    raise ModelCardError(
        f"no model card beside the model (looked for {p.stem}{{{','.join(CARD_SUFFIXES)}}})",
        path=p,
    )


def read_card(path: str | Path) -> ModelCard:
    """Read and validate a model card (YAML or JSON).

    Raises
    ------
    InputIOError
        The file cannot be read.
    ModelCardError
        It does not parse or fails validation (``field`` names the key).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputIOError(f"cannot read model card: {exc}", path=p) from exc
    try:
        data = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ModelCardError(f"model card does not parse: {exc}", path=p) from exc
    try:
        return ModelCard.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(x) for x in err["loc"]) or None
        raise ModelCardError(f"invalid model card: {err['msg']}", path=p, field=field) from exc


def write_card(card: ModelCard, path: str | Path) -> Path:
    """Write ``card`` as YAML or JSON (by suffix), atomically."""
    p = Path(path)
    data = card.model_dump(mode="json")
    text = (
        json.dumps(data, indent=2) + "\n"
        if p.suffix == ".json"
        else yaml.safe_dump(data, sort_keys=False)
    )
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
    return p
