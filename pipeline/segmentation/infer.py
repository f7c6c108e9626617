"""Tiled inference on the model grid: sliding windows, overlap, Hann blending, batching.

The channel stack (already at the model's GSD) is cut into ``window_px`` windows stepping by
``window_px - overlap_px``. With ``origin_px`` (what the segment stage passes) the windows lie on
a global grid of the CRS (starts at multiples of the stride from the CRS origin), the stack is
zero-padded (= nodata) to whole windows, and two overlapping tiles compute identical windows;
without it the last window of a row/column is shifted back to end at the edge. Each window's class
probabilities are weighted by a 2-D Hann window (``w = hann(r) * hann(c)``, floored at 1e-3 so
edge pixels of the stack still count) and the weighted sum is divided by the summed weights.
Windows entirely of nodata are skipped.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort

from pipeline.segmentation.card import ModelCard


def window_starts(n: int, window: int, stride: int) -> list[int]:
    """Start offsets covering ``[0, n)`` with windows of ``window`` px (last one flush)."""
    if n <= window:
        return [0]
    starts = list(range(0, n - window, stride))
    starts.append(n - window)
    return sorted(set(starts))


def hann_weight(window: int) -> np.ndarray:
    """(window, window) float32 2-D Hann weight, floored at 1e-3."""
    h = np.hanning(window + 2)[1:-1].astype(np.float32)
    return np.maximum(np.outer(h, h), np.float32(1e-3))


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def normalise(stack: np.ndarray, valid: np.ndarray, card: ModelCard) -> np.ndarray:
    """``(x - mean) / std`` per card channel, nodata set to 0 (the normalised mean)."""
    mean = np.array([c.mean for c in card.channels], np.float32)[:, None, None]
    std = np.array([c.std for c in card.channels], np.float32)[:, None, None]
    return ((stack - mean) / std * valid).astype(np.float32)


def predict(
    x: np.ndarray,
    valid: np.ndarray,
    card: ModelCard,
    session: ort.InferenceSession,
    *,
    batch_windows: int = 8,
    origin_px: tuple[int, int] | None = None,
) -> np.ndarray:
    """Class probabilities (K, h, w) float32 of the normalised stack ``x`` (C, h, w).

    ``origin_px`` (row, col) is the global model-grid index of ``x[:, 0, 0]`` (e.g. the window's
    upper-left corner divided by the model GSD). When given, windows start at global multiples
    of the stride, so overlapping tiles run the very same windows and their probabilities agree
    exactly where both see every contributing window; otherwise the last window is flush.
    """
    c, h, w = x.shape
    win = card.window_px
    stride = win - card.overlap_px
    if origin_px is not None:
        pr, pc = origin_px[0] % stride, origin_px[1] % stride
        nr = max(1, -(-(h + pr - win) // stride) + 1)
        nc = max(1, -(-(w + pc - win) // stride) + 1)
        ph, pw = (nr - 1) * stride + win, (nc - 1) * stride + win
        rows, cols = [i * stride for i in range(nr)], [j * stride for j in range(nc)]
    else:
        pr = pc = 0
        ph, pw = max(h, win), max(w, win)
        rows, cols = window_starts(ph, win, stride), window_starts(pw, win, stride)
    if (ph, pw) != (h, w) or pr or pc:
        pad = ((pr, ph - h - pr), (pc, pw - w - pc))
        x = np.pad(x, ((0, 0), *pad))
        valid = np.pad(valid, pad)
    weight = hann_weight(win)
    k = len(card.classes)
    acc = np.zeros((k, ph, pw), np.float32)
    wsum = np.zeros((ph, pw), np.float32)
    boxes = [(r, cc) for r in rows for cc in cols if valid[r : r + win, cc : cc + win].any()]
    name = card.input_name or session.get_inputs()[0].name
    for b in range(0, len(boxes), batch_windows):
        chunk = boxes[b : b + batch_windows]
        batch = np.stack([x[:, r : r + win, cc : cc + win] for r, cc in chunk])
        out = session.run(None, {name: batch})[0]
        prob = _softmax(out) if card.output == "logits" else out
        for (r, cc), p in zip(chunk, prob, strict=True):
            acc[:, r : r + win, cc : cc + win] += p * weight
            wsum[r : r + win, cc : cc + win] += weight
    with np.errstate(invalid="ignore", divide="ignore"):
        acc /= wsum
    acc[:, wsum == 0] = 0.0  # never-seen (all-nodata) pixels: no class
    return acc[:, pr : pr + h, pc : pc + w]
