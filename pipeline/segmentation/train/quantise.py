"""Static int8 quantisation (QDQ, uint8 activations, per-channel int8 weights) of a model.

    python -m pipeline.segmentation.train.quantise MODEL.onnx OUT.onnx [--seeds 1000-1003]

Calibrates on windows of training surveys (never test seeds) and writes OUT.onnx with a copy
of the card (name suffixed ``-int8``). Needs the ``onnx`` package (train extra).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from onnxruntime.quantization import (
    CalibrationDataReader,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from pipeline.segmentation.card import read_card, write_card
from pipeline.segmentation.infer import normalise
from pipeline.segmentation.session import resolve_model
from pipeline.segmentation.train.data import make_scene, parse_seeds


class _Reader(CalibrationDataReader):
    def __init__(self, batches: list[np.ndarray], name: str) -> None:
        self.it = iter([{name: b} for b in batches])

    def get_next(self) -> dict | None:
        return next(self.it, None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("out", type=Path)
    ap.add_argument("--seeds", default="1000-1003")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/twin-train-cache"))
    a = ap.parse_args(argv)
    onnx_path, card_path = resolve_model(a.model)
    card = read_card(card_path)
    win = card.window_px
    batches = []
    for s in parse_seeds(a.seeds):
        sc = make_scene(s, a.cache, card.channel_names, card.gsd_m)
        x = normalise(sc.channels, sc.valid, card)
        for r in range(0, x.shape[1] - win + 1, win):
            for c in range(0, x.shape[2] - win + 1, win):
                batches.append(x[None, :, r : r + win, c : c + win].copy())
    pre = a.out.with_name(a.out.stem + ".pre.onnx")
    quant_pre_process(str(onnx_path), str(pre), skip_symbolic_shape=True)
    quantize_static(
        str(pre),
        str(a.out),
        _Reader(batches, card.input_name or "input"),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
    )
    pre.unlink()
    q = card.model_copy(
        update={
            "name": card.name + "-int8",
            "description": card.description + f" Static int8 (QDQ), calibrated on seeds {a.seeds}.",
        }
    )
    write_card(q, a.out.with_name(a.out.stem + ".card.yaml"))
    print(f"wrote {a.out} ({a.out.stat().st_size / 1e6:.2f} MB), {len(batches)} windows")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
