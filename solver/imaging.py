"""Deformed images: I'_m(y) = I_m(y + w(y)) through the exact inverse w (DESIGN.md).

Intensities are interpolated trilinearly, labels by nearest neighbour; each image then
gets its own acquisition noise (``ct_noise``) in the pipeline.

CT noise: filtered backprojection shapes the noise power spectrum (NPS) in the axial plane as
the ramp filter times the reconstruction window, NPS(f) ~ |f| W(f) with f the in-plane radial
frequency (Hanson, Med Phys 1979; Kijewski & Judy, Phys Med Biol 1987): zero at DC, a peak at mid
frequencies, and blotchy, anti-correlated neighbours instead of white pixels. Here W is a Hann
window reaching zero at ``cutoff`` x the in-plane Nyquist frequency; slices are independent (no
correlation along z).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .fields import check_field
from .grid import Grid


def ramp_nps(grid: Grid, cutoff: float = 1.0) -> np.ndarray:
    """In-plane NPS |f| W(f) (unnormalised) on the rfftn frequency grid of the (Z,Y,X) volume."""
    sx, sy = float(grid.spacing[0]), float(grid.spacing[1])
    fy = np.fft.fftfreq(grid.shape[1], d=sy)[None, :, None]
    fx = np.fft.rfftfreq(grid.shape[2], d=sx)[None, None, :]
    f = np.sqrt(fx ** 2 + fy ** 2)
    fc = cutoff * 0.5 / max(sx, sy)
    w = np.where(f < fc, 0.5 * (1.0 + np.cos(np.pi * f / fc)), 0.0)
    return np.broadcast_to(f * w, (grid.shape[0],) + f.shape[1:]).copy()


def ct_noise(grid: Grid, sigma_hu: float, rng: np.random.Generator, nps: str = "ramp", cutoff: float = 1.0,
             corr_mm: float = 0.0) -> np.ndarray:
    """(Z,Y,X) float32 noise of standard deviation ``sigma_hu``: ``ramp`` (CT-like NPS), ``white``, or
    ``smooth`` (Gaussian-correlated over ``corr_mm``)."""
    if sigma_hu <= 0:
        return np.zeros(grid.shape, np.float32)
    white = rng.standard_normal(grid.shape)
    if nps == "white":
        n = white
    elif nps == "smooth":
        n = ndimage.gaussian_filter(white, corr_mm / np.asarray(grid.spacing, float)[::-1], mode="wrap")
    elif nps == "ramp":
        spec = np.fft.rfftn(white, axes=(0, 1, 2)) * np.sqrt(ramp_nps(grid, cutoff))
        n = np.fft.irfftn(spec, s=grid.shape, axes=(0, 1, 2))
    else:
        raise ValueError(f"unknown noise spectrum {nps!r} (ramp, white, smooth)")
    s = n.std()
    return (sigma_hu * n / (s if s > 0 else 1.0)).astype(np.float32)


def warp_image(image: np.ndarray, inverse: np.ndarray, grid: Grid, order: int = 1) -> np.ndarray:
    """I(y + w(y)) on the deformed grid (trilinear; border values beyond the grid)."""
    check_field(inverse, grid, "inverse field")
    c = grid.displaced_coordinates(inverse)
    out = ndimage.map_coordinates(np.asarray(image, np.float64), c, order=order, mode="nearest", prefilter=False)
    return out.astype(np.float32)


def warp_labels(labels: np.ndarray, inverse: np.ndarray, grid: Grid) -> np.ndarray:
    """Nearest-neighbour label warp L(y + w(y)); beyond the grid the border label, as for the image."""
    check_field(inverse, grid, "inverse field")
    k = np.rint(grid.displaced_coordinates(inverse)).astype(np.intp)
    for a, n in enumerate(grid.shape):
        np.clip(k[a], 0, n - 1, out=k[a])
    return labels[k[0], k[1], k[2]].astype(labels.dtype)
