"""Warn when another reading of an upload scores far better than the declared one.

Run on PUBLIC cases only (the caller checks): on a hidden suite the warnings would leak
information about the truth. The upload is re-scored with
:func:`solver.scoring.score_field` under each alternative reading (negated, RAS<->LPS,
voxel<->mm, positions -> displacements, reversed components, forward<->inverse) and a warning is returned for every reading whose mean
ε_abs over the ``domain`` region is at least ``ratio`` times smaller than the declared
reading's. Two more readings name common mistakes that no declaration covers: positions
x + u stored instead of displacements u, and components stored in (z, y, x) order.

Speed: on grids above ``full_voxels`` voxels every reading (the declared one too) is
scored on every ``stride``-th voxel along each axis: the truth and the field are both
decimated to that sub-grid, so the submitted field is interpolated from the decimated
samples. That changes ε slightly, but identically for every reading, and the warnings
compare readings with each other only; the published scores come from the full grid.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from solver.fields import mm_to_voxel, ras_to_lps, voxel_to_mm
from solver.grid import Grid
from solver.scoring import CaseTruth, score_field

log = logging.getLogger(__name__)

RATIO = 3.0  # warn when a reading is at least this many times better
MIN_GAIN_MM = 0.05  # ... and better by at least this much (ignores noise near the resolution floor)
FULL_VOXELS = 300_000  # grids above this size are decimated by STRIDE for the diagnostic
STRIDE = 2


@dataclass(frozen=True)
class Reading:
    name: str
    code: str
    apply: Callable  # (field, grid, declared) -> (field, convention, reading label)
    explain: str


def _negated(f, grid, d):
    return -f, d.convention, "negated"


def _frame(f, grid, d):
    return ras_to_lps(f), d.convention, "frame=" + ("ras" if d.frame == "lps" else "lps")


def _units(f, grid, d):
    if d.units == "mm":
        raw = ras_to_lps(f) if d.frame == "ras" else f  # undo the declared frame: voxels carry none
        return voxel_to_mm(raw, grid), d.convention, "units=voxel"
    return mm_to_voxel(f, grid), d.convention, "units=mm"


def _convention(f, grid, d):
    other = "forward" if d.convention == "inverse" else "inverse"
    return f, other, "convention=" + other


def _undo_declared(f, grid, d):
    """The values as the participant stored them (before the declared frame/units conversion)."""
    if d.units == "voxel":
        return mm_to_voxel(f, grid)
    return ras_to_lps(f) if d.frame == "ras" else f


def _redo_declared(raw, grid, d):
    if d.units == "voxel":
        return voxel_to_mm(raw, grid)
    return ras_to_lps(raw) if d.frame == "ras" else raw


def _positions(f, grid, d):
    # Stored positions x + u (in the declared frame; in voxel units the index i + u) read as displacements
    # become, once converted, x + u (mm) or x + u - origin (voxel): subtract the voxel centres back.
    centres = grid.voxel_centers()
    if d.units == "voxel":
        centres -= np.asarray(grid.origin)
    return f - centres, d.convention, "displacement = field - x"


def _reversed(f, grid, d):
    return _redo_declared(_undo_declared(f, grid, d)[..., ::-1], grid, d), d.convention, "components (z, y, x)"


READINGS = (
    Reading("negated", "sign_flip_suspected", _negated,
            "the field scores {ratio:.1f}x better negated: it may point the other way (x - u instead of x + u)"),
    Reading("frame", "frame_suspected", _frame,
            "the field scores {ratio:.1f}x better read as {reading}: its x and y components may be in the other "
            "frame (NiftyReg and nibabel-native tools give RAS; ITK, ANTs and elastix give LPS)"),
    Reading("units", "units_suspected", _units,
            "the field scores {ratio:.1f}x better read as {reading}: VoxelMorph, MONAI and Learn2Reg give voxel "
            "units, ITK-based tools give mm"),
    Reading("positions", "positions_suspected", _positions,
            "the field scores {ratio:.1f}x better with the voxel positions subtracted: it may hold positions "
            "x + u (a deformation or coordinate map) instead of displacements u"),
    Reading("component_order", "component_order_suspected", _reversed,
            "the field scores {ratio:.1f}x better with its components reversed: they may be stored in (z, y, x) "
            "order (array-axis order) instead of the physical (x, y, z) order"),
    Reading("convention", "convention_suspected", _convention,
            "the field scores {ratio:.1f}x better read as {reading}: fixed and moving images may be swapped "
            "(inverse = fixed is the deformed image, moving the reference image)"),
)


def _decimate(truth: CaseTruth, field: np.ndarray, stride: int) -> tuple[CaseTruth, np.ndarray]:
    """Every ``stride``-th voxel of the truth and field, on the matching sub-grid. Only the
    ``domain`` region is kept (labels_table empty), since that is all the diagnostic reads."""
    g = truth.grid
    s = (slice(None, None, stride),) * 3
    sub = Grid(size=tuple(-(-n // stride) for n in g.size), spacing=tuple(stride * x for x in g.spacing),
               origin=g.origin, direction=g.direction)
    t = CaseTruth(grid=sub, forward=truth.forward[s], inverse=truth.inverse[s], valid=truth.valid[s],
                  reference_labels=truth.reference_labels[s], deformed_labels=truth.deformed_labels[s],
                  labels_table={})
    return t, np.ascontiguousarray(field[s])


def _domain_eps(truth: CaseTruth, field: np.ndarray, convention: str) -> float | None:
    return score_field(truth, field, convention)["domain"]["eps_abs"]["mean"]


def diagnose(truth: CaseTruth, field: np.ndarray | None = None, raw=None, declared=None, *,
             path=None, filename: str | None = None, scores: dict | None = None, ratio: float = RATIO,
             min_gain_mm: float = MIN_GAIN_MM, stride: int | None = None,
             full_voxels: int = FULL_VOXELS) -> list[dict]:
    """Warnings (best reading first) for readings ≥ ``ratio``x better than the declared one.

    ``field`` is the canonical field (mm, LPS, case grid) as ingest produced it from the
    declared reading; ``raw`` (the file as read) only refines the messages. Without
    ``field``, the upload is read again from ``path`` (uploaded as ``filename``). ``scores``
    (the published full-grid scores) is accepted and not needed: the declared reading is
    re-scored on the same (possibly decimated) voxels as the alternatives."""
    from service.ingest import Declared, canonicalize, default_max_bytes, read_field

    declared = declared or Declared()
    if field is None:
        if path is None:
            raise ValueError("diagnose needs the canonical field or the upload's path")
        name = filename or str(path)
        raw = read_field(path, name, default_max_bytes(truth.grid))
        field = canonicalize(raw, truth.grid, declared, name)
    if stride is None:
        stride = STRIDE if truth.grid.n_voxels > full_voxels else 1
    t, f = (truth, np.asarray(field, np.float64)) if stride == 1 else _decimate(truth, field, stride)
    base = _domain_eps(t, f, declared.convention)
    if base is None:
        return []
    out = []
    for r in READINGS:
        alt_field, convention, label = r.apply(f, t.grid, declared)
        alt = _domain_eps(t, alt_field, convention)
        log.debug("diagnostic %s: %.4g mm (declared %.4g mm)", label, alt, base)
        if alt is None or alt * ratio > base or base - alt < min_gain_mm:
            continue
        msg = r.explain.format(ratio=base / max(alt, 1e-12), reading=label)
        if raw is not None and getattr(raw, "format", None):
            msg += f" (uploaded as {raw.format})"
        out.append({"code": r.code, "message": msg + f"; mean ε over the domain is {alt:.3g} mm against "
                    f"{base:.3g} mm as declared", "reading": label, "eps_abs_mean": float(alt),
                    "declared_eps_abs_mean": float(base)})
    out.sort(key=lambda w: w["eps_abs_mean"])
    return out
