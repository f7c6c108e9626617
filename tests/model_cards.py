"""A minimal valid model card for segmentation tests (override any field by keyword)."""

from __future__ import annotations

from pipeline.segmentation.card import ChannelNorm, ModelCard, Provenance


def card(**kw: object) -> ModelCard:
    """One-channel (ndsm) card at 0.25 m, 32 px windows, classes bg/building."""
    base = dict(
        name="t",
        version="0",
        channels=[ChannelNorm(name="ndsm")],
        gsd_m=0.25,
        window_px=32,
        overlap_px=8,
        classes=["bg", "building"],
        building_class=1,
        licence="MIT",
        provenance=Provenance(data="test"),
    )
    base.update(kw)
    return ModelCard(**base)
