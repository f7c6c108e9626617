"""Tiled inference on the model grid: sliding windows, overlap, blending, batching.

The channel stack (already at the model's GSD) is cut into windows stepping by
``window - overlap_px``. With ``origin_px`` (what the segment stage passes) the windows lie on
a global grid of the CRS (starts at multiples of the stride from the CRS origin), so two
overlapping tiles compute the same windows; without it the last window of a row/column is
shifted back to end at the edge. Windows entirely of nodata are skipped.

Two window sizes:

* ``window = card.window_px`` (graphs with a static spatial size): windows of exactly that
  size, the stack zero-padded (= nodata) to whole windows, batched ``batch_windows`` per call,
  blended with a 2-D Hann weight (``w = hann(r) * hann(c)``, floored at 1e-3).
* ``window > card.window_px`` (graphs with dynamic spatial dimensions, the bundled U-Nets):
  large windows (default :data:`LARGE_WINDOW_PX`) clipped to the stack and zero-padded only to
  a multiple of :data:`PAD_MULTIPLE`, one per call. The fully convolutional model then runs on
  ~1.1x the stack's pixels instead of ~2x (window overlap plus padding to whole windows);
  neighbouring windows overlap by ``overlap_px`` and cross-fade with a Hann ramp over the
  overlap (weight 1 elsewhere), so blending costs little.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort

from pipeline.segmentation.card import ModelCard

#: Default inference window (model pixels) for graphs with dynamic spatial dimensions:
#: 512 px = 128 m at 0.25 m. Measured on a 232 m tile: the same model CPU time as 1024 px
#: windows (~1.05x the tile's pixels either way) with 50 MB instead of 320 MB of peak memory.
LARGE_WINDOW_PX = 512
#: Clipped windows are padded to a multiple of this (the U-Net's total down-sampling factor).
PAD_MULTIPLE = 32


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


def taper(n: int, ramp: int) -> np.ndarray:
    """(n,) float32 weight: 1 inside, Hann (sin^2) ramps of ``ramp`` px at both ends, >= 1e-3.

    Two windows overlapping by exactly ``ramp`` px have weights summing to 1 over the overlap.
    """
    w = np.ones(n, np.float32)
    r = min(ramp, n // 2)
    if r > 0:
        up = np.sin(np.pi * (np.arange(r) + 0.5) / (2 * r)) ** 2
        w[:r] = up
        w[n - r :] = up[::-1]
    return np.maximum(w, np.float32(1e-3))


def _softmax_(x: np.ndarray) -> np.ndarray:
    """In-place float32 softmax over axis 1."""
    x -= x.max(axis=1, keepdims=True)
    np.exp(x, out=x)
    x /= x.sum(axis=1, keepdims=True)
    return x


def normalise(stack: np.ndarray, valid: np.ndarray, card: ModelCard) -> np.ndarray:
    """``(x - mean) / std`` per card channel (float32), nodata set to 0 (the normalised mean)."""
    out = np.empty(stack.shape, np.float32)
    invalid = ~valid
    some = bool(invalid.any())
    for i, c in enumerate(card.channels):
        np.subtract(stack[i], np.float32(c.mean), out=out[i])
        out[i] /= np.float32(c.std)
        if some:
            out[i][invalid] = 0.0
    return out


def _spans(n: int, win: int, stride: int, offset: int | None) -> list[tuple[int, int, int]]:
    """(start, stop, start_in_window) of windows clipped to ``[0, n)``.

    ``offset`` = global index of pixel 0 (windows at global multiples of ``stride``), or None
    for flush windows. Windows whose clipped span lies inside a neighbour's are dropped.
    """
    if offset is None:
        return [(s, min(s + win, n), 0) for s in window_starts(n, win, stride)]
    first = -(offset % stride)
    starts = list(range(first, n, stride))
    spans = [(max(s, 0), min(s + win, n), max(s, 0) - s) for s in starts]
    keep = []
    for i, (a, b, _) in enumerate(spans):
        if i + 1 < len(spans) and spans[i + 1][0] <= a:
            continue  # the next window covers this clipped span
        if keep and keep[-1][1] >= b:
            continue
        keep.append(spans[i])
    return keep


def _predict_large(
    x: np.ndarray,
    valid: np.ndarray,
    card: ModelCard,
    session: ort.InferenceSession,
    win: int,
    origin_px: tuple[int, int] | None,
) -> np.ndarray:
    c, h, w = x.shape
    ov = card.overlap_px
    stride = win - ov
    k = len(card.classes)
    rows = _spans(h, win, stride, None if origin_px is None else origin_px[0])
    cols = _spans(w, win, stride, None if origin_px is None else origin_px[1])
    name = card.input_name or session.get_inputs()[0].name
    single = len(rows) == 1 and len(cols) == 1
    acc = np.zeros((k, h, w), np.float32)
    wsum = np.zeros((h, w), np.float32)
    for r0, r1, wr in rows:
        for c0, c1, wc in cols:
            if not valid[r0:r1, c0:c1].any():
                continue
            hh, ww = r1 - r0, c1 - c0
            ph, pw = -(-hh // PAD_MULTIPLE) * PAD_MULTIPLE, -(-ww // PAD_MULTIPLE) * PAD_MULTIPLE
            batch = np.zeros((1, c, ph, pw), np.float32)
            batch[0, :, :hh, :ww] = x[:, r0:r1, c0:c1]
            out = session.run(None, {name: batch})[0][0, :, :hh, :ww]
            prob = _softmax_(out[None])[0] if card.output == "logits" else out
            if single:
                acc[...] = prob
                wsum[...] = 1.0
                continue
            # weights of the unclipped window (global position), cut to the clipped span
            wy = taper(win, ov)[wr : wr + hh]
            wx = taper(win, ov)[wc : wc + ww]
            wgt = wy[:, None] * wx[None, :]
            acc[:, r0:r1, c0:c1] += prob * wgt
            wsum[r0:r1, c0:c1] += wgt
    if not single:
        with np.errstate(invalid="ignore", divide="ignore"):
            acc /= wsum
    acc[:, wsum == 0] = 0.0  # never-seen (all-nodata) pixels: no class
    return acc


def predict(
    x: np.ndarray,
    valid: np.ndarray,
    card: ModelCard,
    session: ort.InferenceSession,
    *,
    batch_windows: int = 8,
    origin_px: tuple[int, int] | None = None,
    window_px: int | None = None,
) -> np.ndarray:
    """Class probabilities (K, h, w) float32 of the normalised stack ``x`` (C, h, w).

    ``origin_px`` (row, col) is the global model-grid index of ``x[:, 0, 0]`` (e.g. the window's
    upper-left corner divided by the model GSD). When given, windows start at global multiples
    of the stride, so overlapping tiles run the very same windows and their probabilities agree
    exactly where both see every contributing window; otherwise the last window is flush.
    ``window_px`` larger than the card's window runs large clipped windows (graphs with dynamic
    spatial dimensions only; see the module docstring); None = the card's window.
    """
    win = window_px or card.window_px
    if win > card.window_px:
        return _predict_large(x, valid, card, session, win, origin_px)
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
    buf = np.empty((min(batch_windows, max(len(boxes), 1)), c, win, win), np.float32)
    for b in range(0, len(boxes), batch_windows):
        chunk = boxes[b : b + batch_windows]
        batch = buf[: len(chunk)]
        for i, (r, cc) in enumerate(chunk):
            batch[i] = x[:, r : r + win, cc : cc + win]
        out = session.run(None, {name: batch})[0]
        prob = _softmax_(out) if card.output == "logits" else out
        for (r, cc), p in zip(chunk, prob, strict=True):
            p *= weight
            acc[:, r : r + win, cc : cc + win] += p
            wsum[r : r + win, cc : cc + win] += weight
    with np.errstate(invalid="ignore", divide="ignore"):
        acc /= wsum
    acc[:, wsum == 0] = 0.0  # never-seen (all-nodata) pixels: no class
    return acc[:, pr : pr + h, pc : pc + w]
