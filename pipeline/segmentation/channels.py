"""Input channels by name, built from the window's rasters.

Rasters come in as a dict of arrays of one padded window on the working grid:

``ortho``  (4, H, W) uint8 RGBA, alpha 0 = nodata (or ``red``/``green``/``blue`` (H, W) uint8)
``ndsm``   (H, W) float32 metres above ground, nodata -9999 or NaN
``dsm``    (H, W) float32 metres (vertical datum of the survey), nodata -9999 or NaN
``nir``    (2, H, W) uint8 near infrared + alpha (0 = nodata), or (H, W) uint8 or float; optional
``multi_return``  (H, W) float32 share of split lidar pulses 0..1, nodata -9999 or NaN; optional
``plane_residual``  (H, W) float32 RMS of a plane fitted to the lidar first returns around the
                    cell, metres, nodata -9999 or NaN; optional

:func:`layers_from_rasters` turns them into float32 layers with NaN as nodata;
:func:`build_channels` derives the channels a card names at the pixel size of the layers:

=============  =========================================================================
``red`` ...    0-255 digital numbers (``green``, ``blue``, ``nir`` alike)
``ndsm``       metres above ground, nodata 0
``dsm_slope``  slope of the DSM (of the nDSM when there is no DSM), degrees, 0-90
``ndsm_rough``  local roughness: |nDSM - 3x3 mean|, metres (trees high, roofs low)
``exg``        excess green 2g - r - b of chromatic coordinates, -1..2
=============  =========================================================================
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from pipeline.errors import UserInputError

NODATA_M = -9999.0
SPECTRAL = ("red", "green", "blue", "nir")
DERIVED = ("ndsm", "dsm_slope", "ndsm_rough", "exg")
KNOWN_CHANNELS = SPECTRAL + DERIVED


class MissingChannelError(UserInputError):
    """A model card asks for a channel the survey lacks and no fallback is configured."""

    def __init__(self, channel: str, available: Sequence[str], *, model: str = "", card: str = ""):
        self.channel = channel
        who = f"model {model!r} " if model else "the model "
        msg = (
            f"{who}needs input channel {channel!r}, which this survey lacks "
            f"(available layers: {sorted(available)}); configure an nDSM-only model or rule "
            "as fallback for surveys without imagery"
        )
        super().__init__(msg, path=card or None, field=f"channels.{channel}")


def _as_float(a: np.ndarray, nodata: float | None = NODATA_M) -> np.ndarray:
    out = np.asarray(a, dtype=np.float32).copy()
    if nodata is not None:
        out[out == nodata] = np.nan
    # photogrammetric DSMs carry absurd values at the edges of the survey, treat as nodata
    out[~np.isfinite(out)] = np.nan
    return out


def layers_from_rasters(rasters: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Float32 layers (NaN = nodata) from the window's raw rasters; see the module docstring."""
    layers: dict[str, np.ndarray] = {}
    if "ortho" in rasters:
        ortho = np.asarray(rasters["ortho"])
        if ortho.ndim != 3 or ortho.shape[0] not in (3, 4):
            raise UserInputError(
                f"ortho must be (3|4, H, W) uint8 RGB(A), got shape {ortho.shape}", field="ortho"
            )
        invalid = ortho[3] == 0 if ortho.shape[0] == 4 else np.zeros(ortho.shape[1:], bool)
        for i, name in enumerate(("red", "green", "blue")):
            band = ortho[i].astype(np.float32)
            band[invalid] = np.nan
            layers[name] = band
    for name in SPECTRAL:
        if name in rasters and name not in layers:
            layers[name] = _spectral_float(*_band_and_alpha(rasters[name], name))
    for name in ("ndsm", "dsm"):
        if name in rasters:
            layers[name] = _as_float(rasters[name])
    return layers


def _band_and_alpha(a: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """A single-band layer (H, W), or (2, H, W) band + alpha -> (band, alpha > 0)."""
    a = np.asarray(a)
    if a.ndim == 2:
        return a, None
    if a.ndim == 3 and a.shape[0] == 2:
        return a[0], a[1] > 0
    raise UserInputError(
        f"{name} must be (H, W) or (2, H, W) band + alpha, got shape {a.shape}", field=name
    )


def _spectral_float(band: np.ndarray, ok: np.ndarray | None) -> np.ndarray:
    """A spectral band as float32 with NaN where ``ok`` (alpha > 0) is False."""
    out = _as_float(band, None)
    if ok is not None:
        out[~ok] = np.nan
    return out


def _nan_fill(a: np.ndarray, value: float = 0.0) -> np.ndarray:
    return np.where(np.isfinite(a), a, np.float32(value)).astype(np.float32, copy=False)


def slope_deg(z: np.ndarray, gsd_m: float) -> np.ndarray:
    """Slope of the surface ``z`` (metres, NaN = nodata) in degrees, for pixels of ``gsd_m``."""
    zf = _nan_fill(z, float(np.nanmedian(z)) if np.isfinite(z).any() else 0.0)
    gx = cv2.Sobel(zf, cv2.CV_32F, 1, 0, ksize=3) / np.float32(8.0 * gsd_m)
    gy = cv2.Sobel(zf, cv2.CV_32F, 0, 1, ksize=3) / np.float32(8.0 * gsd_m)
    return np.degrees(np.arctan(np.hypot(gx, gy))).astype(np.float32)


def roughness_m(ndsm: np.ndarray) -> np.ndarray:
    """|nDSM - its 3x3 mean| smoothed over 3x3, metres; near 0 on planar roofs, high in trees."""
    z = _nan_fill(ndsm)
    dev = np.abs(z - cv2.blur(z, (3, 3)))
    return cv2.blur(dev, (3, 3))


def ndvi(nir: np.ndarray, red: np.ndarray) -> np.ndarray:
    """Normalised difference vegetation index ``(NIR - red) / (NIR + red)``, -1..1.

    NaN where either band is NaN or both are 0 (any digital numbers of one image scale: the
    index is unitless; uncalibrated aerial imagery sits lower than reflectances).
    """
    n = np.asarray(nir, dtype=np.float32)
    r = np.asarray(red, dtype=np.float32)
    total = n + r
    with np.errstate(invalid="ignore", divide="ignore"):
        index = (n - r) / total
    index[total <= 0] = np.nan
    return index


def excess_green(red: np.ndarray, green: np.ndarray, blue: np.ndarray) -> np.ndarray:
    """Excess green ``2g - r - b`` of chromatic coordinates (``g = G / (R + G + B)``), -1..2."""
    total = red + green + blue + np.float32(1e-3)
    exg = (2.0 * green - red - blue) / total
    return _nan_fill(exg).astype(np.float32)


def build_channels(
    layers: Mapping[str, np.ndarray],
    names: Sequence[str],
    gsd_m: float,
    *,
    model: str = "",
    card: str = "",
) -> tuple[np.ndarray, np.ndarray]:
    """Stack the named channels of ``layers`` (all on one grid of pixel size ``gsd_m`` metres).

    Returns
    -------
    stack : (C, H, W) float32
        Raw channel values (not normalised), nodata filled with 0.
    valid : (H, W) bool
        Pixels where every layer used is valid.

    Raises
    ------
    MissingChannelError
        A channel (or the layers it derives from) is absent.
    UserInputError
        Unknown channel name.
    """
    out: list[np.ndarray] = []
    shape = next(iter(layers.values())).shape
    valid = np.ones(shape, bool)
    for name in names:
        if name not in KNOWN_CHANNELS:
            raise UserInputError(
                f"unknown channel {name!r}; known: {list(KNOWN_CHANNELS)}",
                path=card or None,
                field="channels",
            )
        need = {
            "dsm_slope": ("ndsm",),
            "ndsm_rough": ("ndsm",),
            "exg": ("red", "green", "blue"),
        }.get(name, (name,))
        for src in need:
            if src not in layers:
                raise MissingChannelError(name, list(layers), model=model, card=card)
            valid &= np.isfinite(layers[src])
        if name in SPECTRAL or name == "ndsm":
            out.append(_nan_fill(layers[name]))
        elif name == "dsm_slope":
            out.append(slope_deg(layers.get("dsm", layers["ndsm"]), gsd_m))
        elif name == "ndsm_rough":
            out.append(roughness_m(layers["ndsm"]))
        else:
            out.append(excess_green(layers["red"], layers["green"], layers["blue"]))
    return np.stack(out).astype(np.float32, copy=False), valid


def window_layers(
    rasters: Mapping[str, np.ndarray], names: Sequence[str] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray | None]]:
    """Raw layers of a window without float copies, and their validity masks.

    Like :func:`layers_from_rasters` but for speed on full-resolution windows: ``red``,
    ``green``, ``blue`` stay uint8 views of ``ortho`` (validity: alpha > 0), ``ndsm``/``dsm``
    float32 with NaN set only when they hold nodata (copied only then). The mask of a layer is
    None when every pixel is valid. ``names`` limits the layers returned (None = all).
    """
    want = set(names) if names is not None else None
    layers: dict[str, np.ndarray] = {}
    valid: dict[str, np.ndarray | None] = {}
    if "ortho" in rasters:
        ortho = np.asarray(rasters["ortho"])
        if ortho.ndim != 3 or ortho.shape[0] not in (3, 4) or ortho.dtype != np.uint8:
            # unusual imagery: the general (copying) path
            full = layers_from_rasters({"ortho": ortho})
            for k, v in full.items():
                if want is None or k in want:
                    layers[k], valid[k] = v, np.isfinite(v)
        else:
            ok = ortho[3] > 0 if ortho.shape[0] == 4 else None
            if ok is not None and ok.all():
                ok = None
            for i, name in enumerate(("red", "green", "blue")):
                if want is None or name in want:
                    layers[name], valid[name] = ortho[i], ok
    for name in SPECTRAL:
        if name in rasters and name not in layers and (want is None or name in want):
            band, ok = _band_and_alpha(rasters[name], name)
            if band.dtype == np.uint8:  # a view, like the ortho bands
                layers[name], valid[name] = band, None if ok is None or ok.all() else ok
            else:
                layers[name] = _spectral_float(band, ok)
                valid[name] = np.isfinite(layers[name])
    for name in ("ndsm", "dsm", "multi_return", "plane_residual"):
        if name in rasters and (want is None or name in want):
            a = np.asarray(rasters[name], dtype=np.float32)
            bad = ~np.isfinite(a) | (a == np.float32(NODATA_M))
            if bad.any():
                a = a.copy()
                a[bad] = np.nan
                layers[name], valid[name] = a, ~bad
            else:
                layers[name], valid[name] = a, None
    return layers, valid
