"""Building semantic segmentation with onnxruntime: cards, tiled inference, fusion, footprints.

Public API::

    load_model(name_or_path) -> (ModelCard, InferenceSession | None)
    select_model(available_layers, model, params=) -> (ModelCard, InferenceSession | None)
    check_model(available_layers, model, params=) -> ModelCard   (pre-flight, no session kept)
    segment_window(rasters, transform, *, card, session, params) -> (probability, labels)
    footprints_from_mask(labels, probability, ndsm, transform, *, params, core_bounds,
                         source, crs) -> GeoDataFrame[id, area_m2, confidence, source]

See docs/segmentation.md.
"""

from pipeline.segmentation.card import ModelCard, ModelCardError, read_card
from pipeline.segmentation.channels import MissingChannelError
from pipeline.segmentation.params import SegmentParams
from pipeline.segmentation.segment import (
    check_model,
    footprints_from_mask,
    segment_window,
    select_model,
)
from pipeline.segmentation.session import (
    CardGraphMismatchError,
    ModelFileError,
    load_model,
    open_model,
)

__all__ = [
    "CardGraphMismatchError",
    "MissingChannelError",
    "ModelCard",
    "ModelCardError",
    "ModelFileError",
    "SegmentParams",
    "check_model",
    "footprints_from_mask",
    "load_model",
    "open_model",
    "read_card",
    "segment_window",
    "select_model",
]
