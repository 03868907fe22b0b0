"""Warn when an upload's declared reading is likely wrong: other readings, and the zero field.

Run on PUBLIC cases only (the caller checks): on a hidden suite the warnings would leak
information about the truth. The declared reading is compared, by its mean ε over the voxels
that really move (valid voxels with true |u| > ``MOVING_FLOOR_MM``; the whole domain only when
none does), with

- the zero field ("doing nothing"): a declared reading that scores worse ALWAYS warns
  (``worse_than_zero``), in plain words with both numbers;
- every alternative reading (negated, RAS<->LPS, voxel<->mm, forward<->inverse, and two mistakes
  that no declaration covers: positions x + u stored instead of displacements u, components
  stored in (z, y, x) order): one that is at least ``ratio`` times better warns.

Restricting to moving voxels matters: over the whole domain, the still voxels (ε about 0 for
every reading of a near-zero field) dilute the differences (real ANTs fields read the wrong way
came out 2.2-2.65x worse over the domain, worse than the zero field over the moving voxels).
ε is evaluated at those voxels only, exactly as :func:`solver.scoring.score_field` does there
(trilinear sampling at x + a(x)); the published scores still come from ``score_field``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field as dc_field
from typing import Callable

import numpy as np

from solver.fields import mm_to_voxel, norm, ras_to_lps, sample_field, voxel_to_mm
from solver.scoring import CaseTruth

log = logging.getLogger(__name__)

RATIO = 1.5  # warn when a reading is at least this many times better than the declared one
MIN_GAIN_MM = 0.05  # ... and better by at least this much (ignores noise near the resolution floor)
MOVING_FLOOR_MM = 0.5  # the voxels compared: true |u| above this


@dataclass(frozen=True)
class Reading:
    name: str
    code: str
    apply: Callable  # (field, grid, declared) -> (field, convention, reading label)
    explain: str
    question: str  # the plain question asked when the declared reading is worse than doing nothing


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
            "the field scores {ratio:.1f}x better negated: it may point the other way (x - u instead of x + u)",
            "is the sign flipped?"),
    Reading("frame", "frame_suspected", _frame,
            "the field scores {ratio:.1f}x better read as {reading}: its x and y components may be in the other "
            "frame (NiftyReg and nibabel-native tools give RAS; ITK, ANTs and elastix give LPS)",
            "are its x and y components in the other frame (RAS/LPS)?"),
    Reading("units", "units_suspected", _units,
            "the field scores {ratio:.1f}x better read as {reading}: VoxelMorph, MONAI and Learn2Reg give voxel "
            "units, ITK-based tools give mm (if the units are right, the field {scale})",
            "is it in the other units (voxel/mm)?"),
    Reading("positions", "positions_suspected", _positions,
            "the field scores {ratio:.1f}x better with the voxel positions subtracted: it may hold positions "
            "x + u (a deformation or coordinate map) instead of displacements u",
            "does it hold positions x + u instead of displacements?"),
    Reading("component_order", "component_order_suspected", _reversed,
            "the field scores {ratio:.1f}x better with its components reversed: they may be stored in (z, y, x) "
            "order (array-axis order) instead of the physical (x, y, z) order",
            "are its components in (z, y, x) order?"),
    Reading("convention", "convention_suspected", _convention,
            "the field scores {ratio:.1f}x better read as {reading}: fixed and moving images may be swapped "
            "(inverse = fixed is the deformed image, moving the reference image)",
            "did you swap fixed and moving?"),
)
GENERIC_QUESTION = ("did you swap fixed and moving, or flip the sign? If the declaration is right, the "
                    "registration moved the image away from its match")


@dataclass
class Assessment:
    """Mean ε (mm) over the compared voxels: the declared reading, the zero field, each alternative."""
    declared_eps: float
    zero_eps: float
    n_voxels: int
    moving_floor_mm: float
    readings: list[dict] = dc_field(default_factory=list)  # {"reading", "code", "eps_abs_mean"}
    warnings: list[dict] = dc_field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON form (the validate endpoint's ``diagnostics``)."""
        return {"voxels": f"valid voxels with true |u| > {self.moving_floor_mm:g} mm", "n_voxels": self.n_voxels,
                "declared_eps_abs_mean": self.declared_eps, "zero_field_eps_abs_mean": self.zero_eps,
                "readings": self.readings, "warnings": self.warnings}


class _Compare:
    """ε(x) at the compared voxels x only: |a(x) + b(x + a(x))| as solver.scoring composes it."""

    def __init__(self, truth: CaseTruth, floor_mm: float):
        self.truth = truth
        u = truth.forward.astype(np.float64, copy=False)
        mask = truth.valid & (norm(u) > floor_mm)
        if not mask.any():
            mask = truth.valid
        self.mask = mask
        self.x = truth.grid.voxel_centers()[mask]
        self.u = u[mask]

    def eps(self, f: np.ndarray, convention: str) -> float:
        """Mean error magnitude (mm) of field ``f`` (Z, Y, X, 3) against the truth over the mask, in ``convention``."""
        g = self.truth.grid
        if convention == "inverse":
            a, b = self.u, f
        else:
            a, b = np.asarray(f, np.float64)[self.mask], self.truth.inverse
        r = a + sample_field(b, g, self.x + a)
        return float(norm(r).mean())


def assess(truth: CaseTruth, field: np.ndarray, declared, *, raw=None, ratio: float = RATIO,
           min_gain_mm: float = MIN_GAIN_MM, floor_mm: float = MOVING_FLOOR_MM) -> Assessment:
    """Compare the declared reading of a canonical field (Z,Y,X,3 mm LPS) with the others."""
    f = np.asarray(field, np.float64)
    cmp = _Compare(truth, floor_mm)
    base = cmp.eps(f, declared.convention)
    zero = cmp.eps(np.zeros_like(f), declared.convention)
    out = Assessment(base, zero, int(cmp.mask.sum()), floor_mm)
    alts = []
    for r in READINGS:
        alt_field, convention, label = r.apply(f, truth.grid, declared)
        alt = cmp.eps(alt_field, convention)
        log.debug("diagnostic %s: %.4g mm (declared %.4g mm)", label, alt, base)
        out.readings.append({"reading": label, "code": r.code, "eps_abs_mean": alt})
        if alt * ratio <= base and base - alt >= min_gain_mm:
            alts.append(_alt_warning(r, label, alt, base, out.n_voxels, floor_mm, raw, _scale(f, alt_field)))
    alts.sort(key=lambda w: w["eps_abs_mean"])
    if base > zero:
        question = next(r.question for r in READINGS if alts and r.code == alts[0]["code"]) if alts \
            else GENERIC_QUESTION
        out.warnings.append({
            "code": "worse_than_zero", "reading": "declared",
            "message": f"worse than doing nothing: {base:.2f} mm against {zero:.2f} mm for the zero field "
                       f"(mean ε over the {out.n_voxels} voxels that move more than {floor_mm:g} mm); {question}",
            "eps_abs_mean": zero, "declared_eps_abs_mean": base})
    out.warnings += alts
    return out


def _scale(f: np.ndarray, alt_field: np.ndarray) -> str:
    """How the declared field's size compares with the better-reading one (median |f| / |alt|), in words."""
    a, b = norm(f), norm(alt_field)
    keep = b > 1e-9
    ratio = float(np.median(a[keep] / b[keep])) if keep.any() else 1.0
    return f"recovers only about {100 * ratio:.0f} % of the motion" if ratio < 1 else \
        f"moves about {ratio:.1f}x as far as the motion"


def _alt_warning(r: Reading, label: str, alt: float, base: float, n: int, floor_mm: float, raw,
                 scale: str = "") -> dict:
    msg = r.explain.format(ratio=base / max(alt, 1e-12), reading=label, scale=scale)
    if raw is not None and getattr(raw, "format", None):
        msg += f" (uploaded as {raw.format})"
    msg += (f"; mean ε over the {n} voxels that move more than {floor_mm:g} mm is {alt:.2f} mm against "
            f"{base:.2f} mm as declared")
    return {"code": r.code, "message": msg, "reading": label, "eps_abs_mean": float(alt),
            "declared_eps_abs_mean": float(base)}


def diagnose(truth: CaseTruth, field: np.ndarray | None = None, raw=None, declared=None, *,
             path=None, filename: str | None = None, scores: dict | None = None, ratio: float = RATIO,
             min_gain_mm: float = MIN_GAIN_MM) -> list[dict]:
    """The warnings of :func:`assess` (worse-than-zero first, then the better readings, best first).

    ``field`` is the canonical field (mm, LPS, case grid) as ingest produced it from the
    declared reading; ``raw`` (the file as read) only refines the messages. Without
    ``field``, the upload is read again from ``path`` (uploaded as ``filename``). ``scores``
    (the published scores) is accepted and not needed."""
    from service.ingest import Declared, canonicalize, default_max_bytes, read_field

    declared = declared or Declared()
    if field is None:
        if path is None:
            raise ValueError("diagnose needs the canonical field or the upload's path")
        name = filename or str(path)
        raw = read_field(path, name, default_max_bytes(truth.grid))
        field = canonicalize(raw, truth.grid, declared, name)
    return assess(truth, field, declared, raw=raw, ratio=ratio, min_gain_mm=min_gain_mm).warnings
