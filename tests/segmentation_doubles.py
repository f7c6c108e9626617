"""Segmentation test doubles: a minimal valid model card and a pointwise onnxruntime stand-in."""

from __future__ import annotations

import numpy as np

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


class PointwiseSession:
    """Fully convolutional onnxruntime stand-in, any window size: logits ``[-s, s]`` with
    ``s = scale * channel0 + shift`` pixel by pixel; every input shape is recorded."""

    def __init__(self, scale: float = 3.0, shift: float = 0.0) -> None:
        self.scale, self.shift = scale, shift
        self.shapes: list[tuple[int, ...]] = []

    @property
    def calls(self) -> list[int]:
        """Batch size of each run."""
        return [s[0] for s in self.shapes]

    def get_inputs(self):  # noqa: ANN201
        class Input:
            name = "input"
            shape = ["n", 1, "h", "w"]

        return [Input()]

    def run(self, _out, feed):  # noqa: ANN001, ANN201
        x = feed["input"]
        self.shapes.append(x.shape)
        s = self.scale * x[:, :1] + self.shift
        return [np.concatenate([-s, s], axis=1)]
