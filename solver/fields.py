"""Displacement-field math shared by the solver and the scoring service.

Conventions (DESIGN.md): a field is an array (Z, Y, X, 3) of physical displacement
components (x, y, z) in mm, LPS, on a :class:`~solver.grid.Grid`. Interpolation is
trilinear; outside the grid the field is extended by its nearest border value and the
points are flagged.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from .grid import Grid

log = logging.getLogger(__name__)


def check_field(field: np.ndarray, grid: Grid, name: str = "field") -> None:
    """Raise ValueError unless ``field`` has shape (Z, Y, X, 3) on ``grid``."""
    expected = grid.shape + (3,)
    if field.shape != expected:
        raise ValueError(f"{name} has shape {field.shape}, expected {expected} (Z, Y, X, 3)")


def sample_field(field: np.ndarray, grid: Grid, points: np.ndarray, order: int = 1,
                 return_inside: bool = False):
    """Interpolate a vector field at physical points (..., 3).

    Returns values of shape (..., 3) in float64; with ``return_inside`` also a boolean
    mask of points that fall inside the grid's voxel-centre box.
    """
    check_field(field, grid)
    pts = np.asarray(points, dtype=np.float64)
    idx = grid.physical_to_index(pts.reshape(-1, 3))
    coords = idx[:, ::-1].T  # (k, j, i) = array axes (z, y, x)
    out = np.empty((idx.shape[0], 3), dtype=np.float64)
    for c in range(3):
        out[:, c] = ndimage.map_coordinates(field[..., c], coords, order=order, mode="nearest",
                                            prefilter=False)
    out = out.reshape(pts.shape)
    if not return_inside:
        return out
    hi = np.asarray(grid.size, dtype=float) - 1.0
    inside = np.all((idx >= -1e-9) & (idx <= hi + 1e-9), axis=1).reshape(pts.shape[:-1])
    return out, inside


def sample_labels(labels: np.ndarray, grid: Grid, points: np.ndarray, outside: int = 0) -> np.ndarray:
    """Nearest-neighbour lookup of a (Z, Y, X) integer volume at physical points (..., 3)."""
    pts = np.asarray(points, dtype=np.float64)
    idx = np.rint(grid.physical_to_index(pts.reshape(-1, 3))).astype(np.int64)
    size = np.asarray(grid.size)
    inside = np.all((idx >= 0) & (idx < size), axis=1)
    out = np.full(idx.shape[0], outside, dtype=labels.dtype)
    ii = idx[inside]
    out[inside] = labels[ii[:, 2], ii[:, 1], ii[:, 0]]
    return out.reshape(pts.shape[:-1])


def _map(field_c: np.ndarray, coords: np.ndarray, order: int) -> np.ndarray:
    return ndimage.map_coordinates(field_c, coords, order=order, mode="nearest", prefilter=False)


def sample_displaced(field: np.ndarray, grid: Grid, displacement: np.ndarray, order: int = 1) -> np.ndarray:
    """field(x + displacement(x)) at every voxel x of ``grid`` (both on ``grid``), (Z, Y, X, 3) float64."""
    check_field(field, grid)
    coords = grid.displaced_coordinates(displacement)
    out = np.empty(grid.shape + (3,), dtype=np.float64)
    for c in range(3):
        out[..., c] = _map(field[..., c], coords, order)
    return out


def sample_labels_displaced(labels: np.ndarray, grid: Grid, displacement: np.ndarray, outside: int = 0) -> np.ndarray:
    """Nearest-neighbour labels(x + displacement(x)) at every voxel x of ``grid``."""
    coords = grid.displaced_coordinates(displacement)
    idx = np.rint(coords).astype(np.intp)
    inside = np.ones(grid.shape, dtype=bool)
    for a, n in enumerate(grid.shape):
        inside &= (idx[a] >= 0) & (idx[a] < n)
        np.clip(idx[a], 0, n - 1, out=idx[a])
    out = labels[idx[0], idx[1], idx[2]]
    out[~inside] = outside
    return out


def composition_residual(first: np.ndarray, first_grid: Grid, second: np.ndarray,
                         second_grid: Grid) -> np.ndarray:
    """r(x) = a(x) + b(x + a(x)) at the voxels x of ``first_grid``.

    With a = u (truth forward) and b = ŵ (submitted inverse) this is the paper's
    d̂'(d(x)) - x; with a = v̂ (submitted forward) and b = w (exact inverse) it scores a
    forward submission. Returns (Z, Y, X, 3) float64 in mm.
    """
    check_field(first, first_grid, "first field")
    if first_grid == second_grid:
        b = sample_displaced(second, second_grid, first)
    else:
        x = first_grid.voxel_centers()
        x += first
        b = sample_field(second, second_grid, x)
    b += first
    return b


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis: (..., 3) -> (...), in the input's units."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def jacobian_determinant(field: np.ndarray, grid: Grid) -> np.ndarray:
    """det(I + ∇u) with central differences (one-sided at borders) in physical coordinates, (Z, Y, X)."""
    check_field(field, grid)
    inv = np.linalg.inv(grid.index_to_physical_matrix)  # d idx / d p
    # m[c][b] = d(x_c + u_c)/d p_b = delta_cb + sum_a d u_c/d idx_a * inv[a, b]
    m = [[None] * 3 for _ in range(3)]
    for c in range(3):
        comp = field[..., c].astype(np.float64, copy=False)
        # derivative along index a = (i, j, k) is along array axis (2, 1, 0)
        d_idx = [np.gradient(comp, axis=2 - a) if grid.shape[2 - a] > 1 else np.zeros(grid.shape) for a in range(3)]
        for b in range(3):
            acc = np.full(grid.shape, 1.0 if b == c else 0.0)
            for a in range(3):
                if inv[a, b] != 0.0:
                    acc += d_idx[a] * inv[a, b]
            m[c][b] = acc
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


# -- conversions of submitted fields to the canonical form --------------------------

def ras_to_lps(field: np.ndarray) -> np.ndarray:
    """Flip the x and y components (RAS <-> LPS is its own inverse)."""
    out = np.array(field, dtype=np.float64, copy=True)
    out[..., 0] *= -1.0
    out[..., 1] *= -1.0
    return out


def voxel_to_mm(field: np.ndarray, grid: Grid) -> np.ndarray:
    """Components given in voxel units along the grid axes (i, j, k) -> physical mm."""
    return np.asarray(field, dtype=np.float64) @ grid.index_to_physical_matrix.T


def mm_to_voxel(field: np.ndarray, grid: Grid) -> np.ndarray:
    """Convert a vector field (..., 3) from mm to voxel index units (i, j, k) on ``grid``."""
    return np.asarray(field, dtype=np.float64) @ np.linalg.inv(grid.index_to_physical_matrix).T


def resample_field(field: np.ndarray, src: Grid, dst: Grid, order: int = 1) -> np.ndarray:
    """Resample a physical-unit vector field from ``src`` onto the voxel centres of ``dst``."""
    return sample_field(field, src, dst.voxel_centers(), order=order)
