"""Seeded fractal terrain (spectral synthesis), like the thesis's generated 50 x 50 m arena (ch. 6).

Heights are the real part of an inverse FFT of white complex noise shaped by a power law,
``|H(k)| ~ |k|^-beta`` (beta = 2 gives a fractional Brownian surface of Hurst exponent 0.5 ...
beta = 2 + 2H in general), then scaled to ``relief_m`` between the lowest and highest cell.
"""

from __future__ import annotations

import numpy as np

from mission_service.core.terrain import Terrain


def fractal_terrain(
    size: int,
    seed: int,
    *,
    cell_m: float = 1.0,
    relief_m: float = 10.0,
    beta: float = 3.6,
) -> Terrain:
    """A ``size`` x ``size`` fractal terrain with cell ``cell_m``; the same seed, the same grid."""
    if size < 2:
        raise ValueError("terrain size must be at least 2")
    rng = np.random.default_rng(seed)
    n = int(size)
    ky = np.fft.fftfreq(n)[:, None]
    kx = np.fft.fftfreq(n)[None, :]
    k = np.hypot(kx, ky)
    k[0, 0] = 1.0
    amplitude = k ** (-beta / 2.0)
    amplitude[0, 0] = 0.0
    # Keep the lowest frequencies: a period longer than the arena makes ridges and valleys.
    noise = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
    field = np.real(np.fft.ifft2(noise * amplitude))
    span = float(field.max() - field.min())
    heights = (field - field.min()) / (span if span > 0 else 1.0) * relief_m
    return Terrain(heights_m=heights, dx_m=cell_m, dy_m=cell_m)
