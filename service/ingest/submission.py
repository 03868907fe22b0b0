"""From a file as read to the canonical field: declared conventions, content checks, conversion.

Canonical form: float64 (Z, Y, X, 3), physical components (x, y, z) in mm, LPS, on the case grid.
Declared conversions are explicit, never guessed (the math is :func:`solver.conversions.to_canonical`):
- ``units=voxel``: components along the case grid's index axes (i, j, k), in case-grid voxels; at
  half resolution too (Learn2Reg upsamples with ``zoom(disp, 2)`` and does not rescale).
- ``frame=ras``: physical components in RAS. ITK/ANTs/elastix store LPS components in every
  format (also in NIfTI), so the default is lps.
- Half resolution (each axis ``ceil`` or ``floor`` of n/2): upsampled trilinearly onto the case
  grid. NIfTI/MHA/NRRD/HDF5-with-attributes carry their own grid; a bare array gets
  :func:`solver.conversions.half_resolution_grid`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solver.conversions import half_resolution_grid, is_half_resolution, to_canonical
from solver.grid import Grid

from .common import check_float
from .errors import IngestError
from .raw import RawField
from .readers import read_field

log = logging.getLogger(__name__)

CONVENTIONS = ("inverse", "forward")
FRAMES = ("lps", "ras")
UNITS = ("mm", "voxel")
LIMIT_FACTOR = 4  # load_submission's limit: 4x the float32 field bytes of the case grid
_HINT = "resample the field onto the deformed image's grid (or give it at half resolution)"


@dataclass(frozen=True)
class Declared:
    """How the participant says the field is to be read (DESIGN.md "Submission conventions")."""
    convention: str = "inverse"
    frame: str = "lps"
    units: str = "mm"

    def __post_init__(self):
        for name, allowed in (("convention", CONVENTIONS), ("frame", FRAMES), ("units", UNITS)):
            value = getattr(self, name)
            if value not in allowed:
                raise IngestError("bad_declaration", f"{name}={value!r} is not one of {', '.join(allowed)}",
                                  f"send {name} as one of: {', '.join(allowed)}")
        if self.units == "voxel" and self.frame == "ras":
            raise IngestError("bad_declaration", "units=voxel with frame=ras: voxel components run along the "
                              "grid's index axes (i, j, k) and carry no physical frame",
                              "send frame=lps (the default) with units=voxel")


def default_max_bytes(grid: Grid) -> int:
    """The decoded-array byte limit for a case: LIMIT_FACTOR x its float32 field bytes."""
    return LIMIT_FACTOR * grid.n_voxels * 3 * 4


def _half_grid(raw: RawField, grid: Grid, shape, filename: str) -> Grid:
    if raw.grid is None:
        return half_resolution_grid(grid, shape)
    src = raw.grid
    if not np.allclose(src.direction, grid.direction, atol=1e-4):
        raise IngestError("wrong_grid", f"{filename}: half-resolution field direction is {src.direction}, "
                          f"expected {grid.direction}", _HINT)
    lo, hi = grid.bounds()
    slo, shi = src.bounds()
    tol = np.asarray(src.spacing) + 1e-6
    if np.any(np.abs(slo - lo) > tol) or np.any(np.abs(shi - hi) > tol):
        raise IngestError("wrong_grid", f"{filename}: half-resolution field covers {np.round(slo, 3).tolist()} .. "
                          f"{np.round(shi, 3).tolist()} mm, expected about {np.round(lo, 3).tolist()} .. "
                          f"{np.round(hi, 3).tolist()} mm (within one coarse voxel)", _HINT)
    return src


def source_grid(raw: RawField, grid: Grid, filename: str) -> Grid:
    """The grid the values live on: ``grid`` itself, or a half-resolution grid covering it."""
    shape = tuple(raw.values.shape[:3])
    if shape == grid.shape:
        diffs = grid.mismatch(raw.grid) if raw.grid is not None else []
        if diffs:
            raise IngestError("wrong_grid", f"{filename}: " + "; ".join(diffs), _HINT)
        return grid
    if not is_half_resolution(shape, grid):
        half = tuple(sorted({n // 2, (n + 1) // 2}) for n in grid.shape)
        expected = f"the case grid (Z,Y,X)={grid.shape} (size X,Y,Z={grid.size}, spacing {grid.spacing} mm, " \
                   f"origin {grid.origin} mm, direction {grid.direction})"
        raise IngestError("wrong_grid", f"{filename} has grid shape (Z,Y,X)={shape}, expected {grid.shape} "
                          f"or half resolution {half}", _HINT + "; " + expected)
    return _half_grid(raw, grid, shape, filename)


def check_raw(raw: RawField, grid: Grid, filename: str = "field") -> Grid:
    """Every content check of a field as read; returns the grid its values live on."""
    v = raw.values
    if v.ndim != 4 or v.shape[-1] != 3:
        raise IngestError("bad_components", f"{filename} has shape {v.shape}; a field needs 3 components "
                          f"on the case grid, shape {grid.shape + (3,)} (Z, Y, X, 3)",
                          "store the field as (Z, Y, X, 3), as SimpleITK.GetArrayFromImage gives it")
    check_float(filename, v.dtype)
    src = source_grid(raw, grid, filename)
    step = max(1, (1 << 22) // max(1, v[0].size))  # slabs of ~4 M values: no full-size temporaries
    for z in range(0, v.shape[0], step):
        if not np.isfinite(v[z:z + step]).all():
            raise IngestError("non_finite", f"{filename} contains NaN or Inf values (first in slice z={z}..)",
                              "replace non-finite values (e.g. outside the mask) with 0")
    return src


def canonicalize(raw: RawField, grid: Grid, declared: Declared, filename: str = "field",
                 keep_float32: bool = False) -> np.ndarray:
    """Checked and converted: float64 (Z, Y, X, 3) mm LPS on ``grid``. With ``keep_float32``, a
    native float32 field that needs no conversion is returned as float32 (C order) instead of a
    float64 copy: the same values, half the bytes (the compiled scorer reads either)."""
    src = check_raw(raw, grid, filename)
    if src is not grid:
        log.info("%s: upsampling a %s field onto the case grid %s", filename, src.size, grid.size)
    elif keep_float32 and raw.values.dtype == np.dtype(np.float32) and (declared.units, declared.frame) == ("mm", "lps"):
        return np.ascontiguousarray(raw.values)
    return to_canonical(raw.values, src, grid, declared.units, declared.frame)


def validate_submission(path: Path, filename: str, grid: Grid,
                        max_bytes: int | None = None) -> RawField:
    """All the checks of :func:`load_submission` without building the float64 canonical copy:
    what an upload route needs before it queues."""
    limit = default_max_bytes(grid) if max_bytes is None else max_bytes
    raw = read_field(Path(path), filename, limit)
    check_raw(raw, grid, filename)
    return raw


def load_submission(path: Path, filename: str, grid: Grid, declared: Declared,
                    max_bytes: int | None = None, keep_float32: bool = False) -> np.ndarray:
    """Read, validate and convert one uploaded file. Raises IngestError.

    ``max_bytes`` bounds the decoded array (default: 4x the float32 field bytes of ``grid``);
    ``keep_float32``: see :func:`canonicalize`."""
    limit = default_max_bytes(grid) if max_bytes is None else max_bytes
    return canonicalize(read_field(Path(path), filename, limit), grid, declared, filename, keep_float32)
