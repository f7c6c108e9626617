"""Rolling, sloped terrain as a sum of smooth plane waves: evaluable anywhere, exactly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# elevation band of the surveys (m above the vertical datum)
Z_MIN_M = 32.0
Z_MAX_M = 118.0


@dataclass(frozen=True)
class Terrain:
    """Terrain z(x, y) = z0 + plane + sum of cosine waves, all in CRS metres.

    Attributes
    ----------
    xc, yc:
        Reference point (survey centre), CRS metres.
    z0:
        Elevation at the reference point before the waves, metres.
    gx, gy:
        Regional slope, metres per metre (east, north).
    kx, ky, amp, phase:
        Wave vectors (rad/m), amplitudes (m) and phases (rad) of the waves.
    """

    xc: float
    yc: float
    z0: float
    gx: float
    gy: float
    kx: np.ndarray
    ky: np.ndarray
    amp: np.ndarray
    phase: np.ndarray

    def elevation(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain elevation (m) at points ``x, y`` (CRS m, broadcastable arrays)."""
        x = np.asarray(x, np.float64) - self.xc
        y = np.asarray(y, np.float64) - self.yc
        z = self.z0 + self.gx * x + self.gy * y
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phase
        return z + (self.amp * np.cos(arg)).sum(axis=-1)

    def grid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Terrain elevation (m, float32) on the outer product of ``ys`` (rows), ``xs`` (cols)."""
        x = xs - self.xc
        y = ys - self.yc
        px = x[:, None] * self.kx
        py = y[:, None] * self.ky + self.phase
        # cos(a + b) = cos a cos b - sin a sin b: two small matrix products instead of a
        # cosine per pixel and wave
        z = np.cos(py) @ (self.amp * np.cos(px)).T - np.sin(py) @ (self.amp * np.sin(px)).T
        z += self.z0 + self.gy * y[:, None] + self.gx * x[None, :]
        return z.astype(np.float32)


def make_terrain(rng: np.random.Generator, xc: float, yc: float, extent_m: float) -> Terrain:
    """Draw a terrain for a survey of ``extent_m`` centred on ``(xc, yc)`` (CRS metres).

    Relief is a few metres to a few tens of metres over 400 m: a regional slope up to 4 %,
    waves of 60-900 m wavelength with a red spectrum, and the whole shifted into
    [``Z_MIN_M``, ``Z_MAX_M``].
    """
    n_waves = 24
    wavelength = np.exp(rng.uniform(np.log(60.0), np.log(900.0), n_waves))
    direction = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    k = 2.0 * np.pi / wavelength
    amp = wavelength * rng.uniform(0.5, 1.0, n_waves)
    relief_sd = rng.uniform(1.5, 5.0)
    amp *= relief_sd * np.sqrt(2.0 / np.sum(amp**2))
    slope = rng.uniform(0.005, 0.04)
    slope_dir = rng.uniform(0.0, 2.0 * np.pi)
    terrain = Terrain(
        xc=xc,
        yc=yc,
        z0=0.0,
        gx=slope * np.cos(slope_dir),
        gy=slope * np.sin(slope_dir),
        kx=k * np.cos(direction),
        ky=k * np.sin(direction),
        amp=amp,
        phase=rng.uniform(0.0, 2.0 * np.pi, n_waves),
    )
    s = np.linspace(-extent_m / 2, extent_m / 2, 65)
    z = terrain.grid(xc + s, yc + s)
    lo, hi = float(z.min()), float(z.max())
    span = hi - lo
    scale = min(1.0, (Z_MAX_M - Z_MIN_M) / span) if span > 0 else 1.0
    base = rng.uniform(Z_MIN_M, max(Z_MIN_M, Z_MAX_M - span * scale))
    return Terrain(
        xc=xc,
        yc=yc,
        z0=base - lo * scale,
        gx=terrain.gx * scale,
        gy=terrain.gy * scale,
        kx=terrain.kx,
        ky=terrain.ky,
        amp=terrain.amp * scale,
        phase=terrain.phase,
    )
