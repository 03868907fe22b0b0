"""Geometry and unit conversions that bring a submitted field into the canonical form.

Canonical form (DESIGN.md): float64 (Z, Y, X, 3), physical components (x, y, z) in mm, LPS, on
the case grid. The readers in ``service.ingest`` produce the raw values and the grid a file
declares; everything geometric after that lives here, beside the scorer's field math:

- :func:`grid_from_header`: an N-D ITK-style geometry (size, spacing, origin, direction)
  reduced to a 3-D :class:`~solver.grid.Grid`.
- :func:`grid_from_ras_affine`: a NIfTI (RAS) affine -> LPS grid, as ITK reads it.
- :func:`flip_geometry_to_lps`: origin and axis directions given in RAS or LAS -> LPS (NRRD ``space``).
- :func:`half_resolution_grid` / :func:`is_half_resolution`: Learn2Reg-style half-resolution arrays.
- :func:`to_canonical`: declared units and frame applied, then resampled onto the case grid.
"""
from __future__ import annotations

import numpy as np

from .fields import ras_to_lps, resample_field, voxel_to_mm
from .grid import Grid

# Sign of the x, y, z axes of an anatomical space relative to LPS (ITK's world frame).
SPACE_SIGNS = {"lps": (1.0, 1.0, 1.0), "ras": (-1.0, -1.0, 1.0), "las": (1.0, -1.0, 1.0)}


def grid_from_header(size, spacing, origin, direction) -> Grid:
    """The first three axes of an N-D geometry as a Grid; ``direction`` is N x N (row-major, columns
    are the axis directions as ITK stores them). Raises ValueError on a degenerate geometry."""
    d = len(size)
    m = np.asarray(direction, dtype=float).reshape(d, d)[:3, :3]
    return Grid(size=tuple(size[:3]), spacing=tuple(spacing[:3]), origin=tuple(origin[:3]), direction=m.ravel())


def grid_from_ras_affine(affine: np.ndarray, size) -> Grid:
    """A NIfTI voxel-to-RAS affine (4x4, mm) and size (X, Y, Z) -> LPS Grid. Raises ValueError."""
    m = np.diag([-1.0, -1.0, 1.0]) @ np.asarray(affine, dtype=float)[:3]
    spacing = np.linalg.norm(m[:, :3], axis=0)
    if np.any(spacing <= 0):
        raise ValueError("degenerate NIfTI affine (an axis of zero length)")
    return grid_from_header(tuple(size), spacing, m[:, 3], (m[:, :3] / spacing).ravel())


def flip_geometry_to_lps(space: str, origin, axes) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and axis vectors (3, 3) (one axis per row) given in ``space`` ('lps', 'ras' or
    'las') -> the same in LPS. Component values of a field are not touched (ITK does not either)."""
    s = np.asarray(SPACE_SIGNS[space])
    return np.asarray(origin, dtype=float) * s, np.asarray(axes, dtype=float) * s


def half_resolution_grid(grid: Grid, shape_zyx: tuple[int, int, int]) -> Grid:
    """The grid of a bare half-resolution array (each axis ceil or floor of n/2), placed as
    ``scipy.ndimage.zoom(field_c, 2)`` upsamples it in Learn2Reg's evaluation: corner-aligned,
    the first and last coarse samples on the first and last case voxels (spacing
    (n - 1)/(m - 1) case voxels; exactly every other voxel for odd n with ceil)."""
    m = np.array(shape_zyx[::-1], dtype=float)
    n = np.array(grid.size, dtype=float)
    step = np.where(m > 1, (n - 1.0) / np.maximum(m - 1.0, 1.0), 1.0)
    return Grid(size=tuple(int(s) for s in m), spacing=tuple(step * np.asarray(grid.spacing)),
                origin=grid.origin, direction=grid.direction)


def is_half_resolution(shape_zyx, grid: Grid) -> bool:
    """True when every axis of ``shape_zyx`` is floor or ceil of half the case grid's (and not all equal)."""
    return all(s in (n // 2, (n + 1) // 2) and s >= 1 for s, n in zip(shape_zyx, grid.shape)) and \
        tuple(shape_zyx) != grid.shape


def to_canonical(values: np.ndarray, src: Grid, grid: Grid, units: str = "mm", frame: str = "lps") -> np.ndarray:
    """(Z, Y, X, 3) values on ``src`` in the declared units/frame -> float64 mm LPS on ``grid``.

    ``units='voxel'``: components along the case grid's index axes, in case-grid voxels (also at half
    resolution, as Learn2Reg's ``zoom(disp, 2)`` leaves them). ``frame='ras'``: x and y negated.
    A field on another grid than ``grid`` is resampled trilinearly."""
    out = np.ascontiguousarray(values, dtype=np.float64)
    if units == "voxel":
        out = voxel_to_mm(out, grid)
    if frame == "ras":
        out = ras_to_lps(out)
    if src is not grid:
        out = resample_field(out, src, grid, order=1)
    return out
