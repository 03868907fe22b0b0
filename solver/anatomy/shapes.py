"""Geometric primitives on (..., 3) arrays of physical points (mm)."""
from __future__ import annotations

import numpy as np
from scipy import ndimage


def jitter(rng: np.random.Generator, value, rel: float):
    """``value`` times (1 + rel * U(-1, 1)), elementwise."""
    v = np.asarray(value, dtype=float)
    return v * (1.0 + rel * rng.uniform(-1.0, 1.0, size=v.shape))


def rot_x(deg: float) -> np.ndarray:
    """Rotation matrix about the LR (x) axis."""
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def segment_distance(p: np.ndarray, a, b) -> np.ndarray:
    """Distance (mm) of points p (..., 3) to the segment a-b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return np.sqrt(np.einsum("...i,...i->...", d, d))


def capsule(p: np.ndarray, a, b, r: float) -> np.ndarray:
    """Points within r of the segment a-b."""
    return segment_distance(p, a, b) <= r


def ellipsoid(p: np.ndarray, c, semi) -> np.ndarray:
    """Normalised squared radius sum(((p - c) / semi)^2); <= 1 inside."""
    q = (p - np.asarray(c, float)) / np.asarray(semi, float)
    return np.einsum("...i,...i->...", q, q)


def smooth_noise(rng: np.random.Generator, shape, sigma_vox) -> np.ndarray:
    """Unit-variance Gaussian-filtered white noise (periodic boundary)."""
    n = rng.standard_normal(shape)
    if np.max(sigma_vox) > 0:
        n = ndimage.gaussian_filter(n, sigma_vox, mode="wrap")
    s = n.std()
    return n / s if s > 0 else n


def smooth_profile(rng: np.random.Generator, z: np.ndarray, corr_mm: float) -> np.ndarray:
    """A smooth random unit-variance function of z (mm), from a few random Fourier modes."""
    k = rng.uniform(0.3, 1.0, 4) / corr_mm
    ph = rng.uniform(0, 2 * np.pi, 4)
    w = rng.standard_normal(4)
    f = sum(wi * np.cos(ki * z + pi) for wi, ki, pi in zip(w, k, ph))
    return f / np.sqrt(0.5 * (w ** 2).sum())


def edt_outside(mask: np.ndarray, spacing_zyx) -> np.ndarray:
    """Distance (mm) from each voxel to ``mask`` (0 inside)."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    return ndimage.distance_transform_edt(~mask, sampling=spacing_zyx)


def edt_inside(mask: np.ndarray, spacing_zyx) -> np.ndarray:
    """Depth (mm) of each voxel of ``mask`` below its surface (0 outside)."""
    return ndimage.distance_transform_edt(mask, sampling=spacing_zyx)
