"""Inverse of the Navier–Lamé operator on a box, by discrete sine and cosine transforms.

Solves  -(μ ∇²v + (λ + μ) ∇(∇·v)) = f  for v on a regular grid whose voxel centres sit at
(j + 1/2) h inside a box [0, N h] per axis, with *sliding* walls: the normal component of v
is zero on each wall (Dirichlet) and its tangential components have zero normal derivative
(Neumann). In that basis, component c of v expands in sines along axis c and cosines along
the other two axes (DST-II / DCT-II share the voxel-centre samples), the operator is a 3×3
matrix per wavenumber k, and its inverse is closed-form:

    v̂(k) = (f̂ − γ k (k·f̂)/|k|²) / (μ |k|²),   γ = (λ + μ)/(λ + 2μ).

This is the construction of Cahill's npReg (sine/cosine transforms instead of the periodic
FFT of Bro-Nielsen & Gramkow): no wrap-around across the box. Vectors are in the grid's
index frame (component c along index axis c = x, y, z), lengths in mm. The public functions take
(Z, Y, X, 3) fields; the ``*_cf`` ones take component-first (3, Z, Y, X) arrays, which the fluid
iteration uses because per-component work on contiguous arrays is faster.
"""
from __future__ import annotations

import numpy as np
from scipy import fft

WORKERS = 2


def _axes(comp: int) -> tuple[int, tuple[int, ...]]:
    """(sine array axis, cosine array axes) of index component ``comp`` (x=0 is array axis 2)."""
    s = 2 - comp
    return s, tuple(a for a in range(3) if a != s)


def _slices(comp: int, shape) -> tuple[slice, ...]:
    s, _ = _axes(comp)
    return tuple(slice(1, n + 1) if a == s else slice(0, n) for a, n in enumerate(shape))


def wavenumbers(shape: tuple[int, int, int], spacing: tuple[float, float, float]) -> list[np.ndarray]:
    """k_x, k_y, k_z (rad/mm) on the padded (Z+1, Y+1, X+1) spectrum, broadcastable; n = 0..N."""
    out = []
    for comp in range(3):
        a = 2 - comp
        n = shape[a]
        k = np.pi * np.arange(n + 1) / (n * spacing[comp])
        sh = [1, 1, 1]
        sh[a] = n + 1
        out.append(k.reshape(sh))
    return out


def transform(field: np.ndarray) -> np.ndarray:
    """Mixed DST/DCT coefficients (3, Z+1, Y+1, X+1) of a component-last (Z, Y, X, 3) field (see transform_cf)."""
    return transform_cf(np.moveaxis(field, -1, 0))


def transform_cf(field: np.ndarray) -> np.ndarray:
    """Mixed DST/DCT coefficients (3, Z+1, Y+1, X+1) of a (Z, Y, X, 3) field (see module doc).

    The sine Nyquist mode (n = N along a component's own axis) is dropped: its cosine partners
    in the other components vanish on the samples, so the 3×3 coupling cannot be represented
    there. Dropping it makes :func:`solve` and :func:`apply` exact inverses on what remains.
    """
    shape = field.shape[1:]
    out = np.zeros((3,) + tuple(n + 1 for n in shape), dtype=np.result_type(field.dtype, np.float32))
    for c in range(3):
        s, cos_axes = _axes(c)
        t = fft.dctn(field[c], type=2, axes=cos_axes, workers=WORKERS)
        out[c][_slices(c, shape)] = fft.dst(t, type=2, axis=s, workers=WORKERS)
        nyq = [slice(None)] * 3
        nyq[s] = shape[s]
        out[c][tuple(nyq)] = 0.0
    return out


def inverse_transform(coef: np.ndarray) -> np.ndarray:
    """The field (Z, Y, X, 3) of mixed DST/DCT coefficients (3, Z+1, Y+1, X+1)."""
    return np.moveaxis(inverse_transform_cf(coef), 0, -1)


def inverse_transform_cf(coef: np.ndarray) -> np.ndarray:
    """Component-first field (3, Z, Y, X) of mixed DST/DCT coefficients."""
    shape = tuple(n - 1 for n in coef.shape[1:])
    out = np.empty((3,) + shape, dtype=coef.dtype)
    for c in range(3):
        s, cos_axes = _axes(c)
        t = fft.idst(coef[c][_slices(c, shape)], type=2, axis=s, workers=WORKERS)
        out[c] = fft.idctn(t, type=2, axes=cos_axes, workers=WORKERS)
    return out


def solve(force: np.ndarray, spacing, mu: float = 1.0, lam: float = 1.0) -> np.ndarray:
    """v with -(μ∇²v + (λ+μ)∇(∇·v)) = f, sliding walls; ``force`` (Z, Y, X, 3) index frame."""
    return np.moveaxis(solve_cf(np.moveaxis(force, -1, 0), spacing, mu, lam), 0, -1)


def solve_cf(force: np.ndarray, spacing, mu: float = 1.0, lam: float = 1.0) -> np.ndarray:
    """:func:`solve` on a component-first (3, Z, Y, X) force; returns (3, Z, Y, X), same dtype."""
    if mu <= 0 or lam + 2 * mu <= 0:
        raise ValueError(f"need μ > 0 and λ + 2μ > 0, got μ={mu}, λ={lam}")
    F = transform_cf(force)
    k = [x.astype(F.dtype) for x in wavenumbers(force.shape[1:], tuple(spacing))]
    k2 = k[0] ** 2 + k[1] ** 2 + k[2] ** 2
    k2[0, 0, 0] = 1.0  # the k = 0 coefficient of every component is zero (each has a sine axis)
    kf = k[0] * F[0] + k[1] * F[1] + k[2] * F[2]
    kf *= (lam + mu) / (lam + 2 * mu) / k2
    inv = 1.0 / (mu * k2)
    for c in range(3):
        F[c] -= k[c] * kf
        F[c] *= inv
    return inverse_transform_cf(F)


def apply(v: np.ndarray, spacing, mu: float = 1.0, lam: float = 1.0) -> np.ndarray:
    """The operator itself, -(μ∇²v + (λ+μ)∇(∇·v)), spectrally (the exact inverse of :func:`solve`)."""
    V = transform(v)
    k = wavenumbers(v.shape[:3], tuple(spacing))
    k2 = k[0] ** 2 + k[1] ** 2 + k[2] ** 2
    kv = k[0] * V[0] + k[1] * V[1] + k[2] * V[2]
    for c in range(3):
        V[c] = mu * k2 * V[c] + (lam + mu) * k[c] * kv
    return inverse_transform(V)
