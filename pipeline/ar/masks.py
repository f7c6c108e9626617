"""Building masks: reading, silhouette edges, signed distance, coarse image alignment.

Pixel convention as everywhere in :mod:`pipeline.ar`: (u, v) = (column, row), u right, v down,
origin at the centre of the top-left pixel. A mask is a (height, width) bool array, building =
True. The image border is not a silhouette edge (the building may continue outside the frame).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import map_coordinates
from scipy.signal import fftconvolve

from pipeline.errors import InputDataError, InputIOError, UserInputError


def read_mask(path: str | Path, width: int, height: int) -> NDArray[np.bool_]:
    """Read a building segmentation mask (PNG or any OpenCV image; building = non-zero).

    Raises
    ------
    InputIOError
        The file is missing or cannot be decoded.
    UserInputError
        Its size is not the camera's ``width`` x ``height`` pixels.
    """
    p = Path(path)
    if not p.is_file():
        raise InputIOError("building mask not found", path=p)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputIOError("cannot decode the building mask (expected a PNG)", path=p)
    h, w = img.shape[:2]
    if (w, h) != (width, height):
        raise UserInputError(
            f"building mask is {w}x{h} px but the camera is {width}x{height} px "
            "(camera width x height); the mask must be the frame's segmentation, same size",
            path=p,
            field="building_mask",
        )
    if img.ndim == 3:
        # Any non-zero colour channel is building; an alpha channel is not a label.
        img = img[..., :3] if img.shape[2] == 4 else img
        return np.any(img != 0, axis=2)
    if not np.issubdtype(img.dtype, np.number):  # pragma: no cover - OpenCV returns numbers
        raise InputDataError("building mask has a non-numeric pixel type", path=p)
    return img != 0


def boundary(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Building pixels with a 4-neighbour that is not building (the image border is not)."""
    m = mask.astype(np.uint8)
    er = cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return mask & (er == 0)


def outward_normals(mask: NDArray[np.bool_], sigma_px: float = 1.5) -> NDArray[np.float64]:
    """(h, w, 2) unit normals (du, dv) pointing out of the building, from a smoothed mask."""
    f = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma_px)
    gu = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gv = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    g = -np.stack((gu, gv), axis=-1).astype(float)  # the mask value falls outward
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 1e-6, g / norm, 0.0)


def signed_distance(mask: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Signed distance to the silhouette edge, pixels: > 0 inside the building, < 0 outside.

    The edge lies half a pixel outside the last building pixel centre. Pixels outside the
    image are not background: a building cut by the frame has no edge there.
    """
    m = mask.astype(np.uint8)
    d_in = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(mask, d_in - 0.5, -(d_out - 0.5)).astype(np.float32)


def sample(image: NDArray, uv: ArrayLike, cval: float = np.nan) -> NDArray[np.float64]:
    """Bilinear samples of a (h, w) image at pixels ``uv`` (N, 2); ``cval`` outside."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    return map_coordinates(
        np.asarray(image, np.float32), [uv[:, 1], uv[:, 0]], order=1, mode="constant", cval=cval
    )


def iou(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> float:
    """Intersection over union of two masks of the same shape (0 when both are empty)."""
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 0.0


def best_shift(
    predicted: NDArray[np.floating],
    observed: NDArray[np.floating],
    max_du: float,
    max_dv: float,
) -> tuple[NDArray[np.float64], float]:
    """Integer image shift (du, dv) of ``predicted`` maximising its overlap with ``observed``.

    Both are (h, w) building fractions on the same (reduced) grid; the shift is searched within
    ``|du| <= max_du``, ``|dv| <= max_dv`` grid cells by FFT cross-correlation. Returns the shift
    (grid cells) and the IoU there (0 when nothing overlaps).
    """
    a = float(observed.sum())
    b = float(predicted.sum())
    if a <= 0 or b <= 0:
        return np.zeros(2), 0.0
    corr = fftconvolve(observed, predicted[::-1, ::-1], mode="full")
    dv = np.arange(corr.shape[0]) - (predicted.shape[0] - 1)
    du = np.arange(corr.shape[1]) - (predicted.shape[1] - 1)
    inside = (np.abs(dv)[:, None] <= max_dv) & (np.abs(du)[None, :] <= max_du)
    corr = np.where(inside, corr, -np.inf)
    k = np.unravel_index(int(np.argmax(corr)), corr.shape)
    inter = max(float(corr[k]), 0.0)
    return np.array([du[k[1]], dv[k[0]]], float), inter / max(a + b - inter, 1e-9)
