"""Per-region error metrics of a recovered field against a case's truth.

ε(x) = |u(x) + ŵ(x + u(x))| for ``convention="inverse"`` (the paper's d̂'(d(x)) − x),
ε(x) = |v̂(x) + w(x + v̂(x))| for ``convention="forward"``, at reference-grid voxels x,
with the submitted field interpolated trilinearly. The service and the solver's
``truth_self_score`` both call :func:`score_field`, so they agree by construction.

Regions (``REGIONS``; every one inside the validity mask): ``domain``, each organ of the label
table, ``periprostatic`` (outside the prostate, within ``PERIPROSTATIC_MM`` of it) and ``moving``
(true |u| > ``MOVING_MM``). On the submitted map's own grid (fold fraction, sdlogj) they are taken
from the deformed labels and |w| for the inverse convention.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .fields import (check_field, composition_residual, jacobian_determinant, norm, sample_field,
                     sample_labels_displaced)
from .fastscore import MAX_REGIONS, kernels_choice, score_compiled
from .grid import Grid

log = logging.getLogger(__name__)

REL_FLOOR_MM = 0.5  # ε_rel is taken over voxels with |u| above this floor
PERIPROSTATIC_MM = 10.0  # the periprostatic region's reach from the prostate
MOVING_MM = 1.0          # the moving region's floor on the true |u|
CONVENTIONS = ("inverse", "forward")
STAT_KEYS = ("mean", "std", "median", "p95", "max")
METRIC_VERSION = 1  # bump when a metric or region changes its definition: `physreg admin rescore` redoes older rows


@dataclass(frozen=True)
class Metric:
    name: str
    unit: str
    better: str  # "lower" | "higher"
    description: str


METRICS: dict[str, Metric] = {m.name: m for m in (
    Metric("eps_abs", "mm", "lower", "absolute correspondence error |d̂'(d(x)) − x| per voxel"),
    Metric("eps_rel", "1", "lower", f"paper's relative error ε_abs/|u| per voxel, over voxels with |u| > {REL_FLOOR_MM} mm"),
    Metric("eps_rel_robust", "1", "lower", "mean ε_abs / mean |u| over the region"),
    Metric("fold_fraction", "1", "lower", "fraction of voxels where det J of the submitted map is ≤ 0"),
    Metric("sdlogj", "1", "lower", "standard deviation of log det J of the submitted map (J clipped at 1e-9 after counting folds)"),
    Metric("dice", "1", "higher", "Dice of warped reference labels against deformed labels (overlap, not correspondence)"),
    Metric("truth_disp", "mm", "higher", "|u|, magnitude of the true displacement (context, not a score)"),
)}


@dataclass(frozen=True)
class Region:
    name: str
    description: str


# Regions every case may have besides its organs (one region per name of its label table,
# restricted to the validity mask); the service and leaderboard take them from the scores.
REGIONS: dict[str, Region] = {r.name: r for r in (
    Region("domain", "all mechanically simulated voxels (the validity mask)"),
    Region("periprostatic", f"valid voxels outside the prostate whose centre lies within {PERIPROSTATIC_MM:g} mm "
                            "of a prostate voxel centre (the tissue around the prostate, where local features "
                            "are hard to track)"),
    Region("moving", f"valid voxels whose true displacement |u| exceeds {MOVING_MM:g} mm"),
)}


@dataclass
class CaseTruth:
    grid: Grid
    forward: np.ndarray
    inverse: np.ndarray
    valid: np.ndarray
    reference_labels: np.ndarray
    deformed_labels: np.ndarray
    labels_table: dict[int, str]

    @classmethod
    def from_bundle(cls, reader) -> "CaseTruth":
        """The truth of a case (grid, forward and inverse fields in mm, valid mask, labels) from a BundleReader."""
        return cls(grid=reader.grid, forward=reader.array("truth/forward"), inverse=reader.array("truth/inverse"),
                   valid=reader.array("truth/valid").astype(bool),
                   reference_labels=reader.array("reference/labels"),
                   deformed_labels=reader.array("deformed/labels"), labels_table=reader.labels_table)

    def cached(self, key: str, build):
        """A per-case value built once by ``build()`` and kept on this truth (the scorer's layouts)."""
        cached = self.__dict__.get("_" + key)
        if cached is None:
            cached = build()
            self.__dict__["_" + key] = cached
        return cached

    def deformed_valid(self) -> np.ndarray:
        """Validity mask carried to the deformed grid through the exact inverse (cached)."""
        cached = self.__dict__.get("_deformed_valid")
        if cached is None:
            cached = sample_labels_displaced(self.valid.astype(np.uint8), self.grid, self.inverse) > 0
            self.__dict__["_deformed_valid"] = cached
        return cached

    def regions(self, side: str) -> dict[str, np.ndarray]:
        """Region masks on the ``"reference"`` grid (labels, valid, |u|) or the ``"deformed"`` one
        (deformed labels, deformed valid, |w|; |w(x + u(x))| = |u(x)|), cached."""
        key = f"_regions_{side}"
        cached = self.__dict__.get(key)
        if cached is None:
            if side == "reference":
                args = (self.reference_labels, self.valid, self.forward)
            elif side == "deformed":
                args = (self.deformed_labels, self.deformed_valid(), self.inverse)
            else:
                raise ValueError(f"side must be 'reference' or 'deformed', got {side!r}")
            cached = region_masks(args[0], self.labels_table, args[1], grid=self.grid, displacement=args[2])
            self.__dict__[key] = cached
        return cached


def periprostatic_mask(labels: np.ndarray, prostate_id: int, grid: Grid,
                       reach_mm: float = PERIPROSTATIC_MM) -> np.ndarray:
    """Voxels outside the prostate whose centre is within ``reach_mm`` of a prostate voxel centre.

    Euclidean distance in mm on the grid's spacing (the direction is orthonormal, so it keeps
    distances). (Z,Y,X) bool; all False without a prostate.
    """
    from scipy import ndimage

    outside = labels != prostate_id
    if outside.all():
        return np.zeros(labels.shape, bool)
    d = ndimage.distance_transform_edt(outside, sampling=np.asarray(grid.spacing, float)[::-1])
    return outside & (d <= reach_mm)


def region_masks(labels: np.ndarray, labels_table: dict[int, str], valid: np.ndarray, grid: Grid | None = None,
                 displacement: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``domain`` (all mechanically simulated voxels), every labelled region inside it, and (given
    the grid) ``periprostatic`` and (given the true displacement (Z,Y,X,3), mm) ``moving``.

    See ``REGIONS``; a region with no voxel is left out.
    """
    out = {"domain": valid}
    for lid, name in sorted(labels_table.items()):
        m = (labels == lid) & valid
        if m.any():
            out[name] = m
    prostate = [lid for lid, name in labels_table.items() if name == "prostate"]
    if grid is not None and prostate:
        m = periprostatic_mask(labels, prostate[0], grid) & valid
        if m.any():
            out["periprostatic"] = m
    if displacement is not None:
        m = (norm(np.asarray(displacement, np.float64)) > MOVING_MM) & valid
        if m.any():
            out["moving"] = m
    return out


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {k: None for k in STAT_KEYS}
    med, p95 = np.percentile(x, [50.0, 95.0])
    return {"mean": float(x.mean()), "std": float(x.std()), "median": float(med), "p95": float(p95),
            "max": float(x.max())}


def score_field(truth: CaseTruth, field: np.ndarray, convention: str = "inverse",
                rel_floor_mm: float = REL_FLOOR_MM, kernels: str | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """Score a canonical field (Z, Y, X, 3), mm, LPS, on the case grid.

    Returns ``{region: {metric: {stat: value}}}``; scalar metrics carry only ``mean``. ``kernels``:
    ``"numba"`` (compiled, :mod:`solver.fastscore`) or ``"numpy"``; default ``$PHYSREG_KERNELS`` or numba.
    Both give the same numbers to rounding (tests/solver/test_kernels.py).
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    if kernels_choice(kernels) == "numba" and len(truth.regions("reference")) <= MAX_REGIONS:
        return score_compiled(truth, field, convention, rel_floor_mm, _stats)
    return _score_numpy(truth, field, convention, rel_floor_mm)


def _score_numpy(truth: CaseTruth, field: np.ndarray, convention: str, rel_floor_mm: float) -> dict:
    """The pure-numpy scorer: full-size temporaries and a boolean index per region and metric."""
    grid = truth.grid
    check_field(field, grid, "submitted field")
    field = np.asarray(field, dtype=np.float64)
    u = truth.forward.astype(np.float64, copy=False)
    if convention == "inverse":
        resid = composition_residual(u, grid, field, grid)
    else:
        resid = composition_residual(field, grid, truth.inverse, grid)
    eps = norm(resid)
    del resid
    umag = norm(u)

    ref_masks = truth.regions("reference")

    # The submitted map's own grid: deformed for inverse, reference for forward.
    jac = jacobian_determinant(field, grid)
    if convention == "inverse":
        own_labels, own_masks = truth.deformed_labels, truth.regions("deformed")
        warped = sample_labels_displaced(truth.reference_labels, grid, field)
    else:
        own_labels, own_masks = truth.reference_labels, ref_masks
        warped = sample_labels_displaced(truth.deformed_labels, grid, field)
    name_to_id = {v: k for k, v in truth.labels_table.items()}

    out: dict[str, dict[str, dict[str, float]]] = {}
    for region, m in ref_masks.items():
        e = eps[m]
        um = umag[m]
        rel_sel = um > rel_floor_mm
        rel = e[rel_sel] / um[rel_sel]
        res = {
            "eps_abs": _stats(e),
            "eps_rel": {"mean": float(rel.mean()) if rel.size else None,
                        "std": float(rel.std()) if rel.size else None},
            "eps_rel_robust": {"mean": float(e.mean() / um.mean()) if um.mean() > 0 else None},
            "truth_disp": _stats(um),
        }
        om = own_masks.get(region)
        if om is not None and om.any():
            j = jac[om]
            folds = j <= 0.0  # counted before any clipping
            res["fold_fraction"] = {"mean": float(folds.mean())}
            res["sdlogj"] = {"mean": float(np.log(np.clip(j, 1e-9, None)).std())}
        else:
            res["fold_fraction"] = {"mean": None}
            res["sdlogj"] = {"mean": None}
        lid = name_to_id.get(region)
        if lid is not None:
            a = warped == lid
            b = own_labels == lid
            denom = int(a.sum()) + int(b.sum())
            res["dice"] = {"mean": float(2.0 * np.logical_and(a, b).sum() / denom) if denom else None}
        res["n_voxels"] = {"mean": float(m.sum())}
        out[region] = res
    return out


def summarize_self_score(scores: dict) -> dict:
    """The ``truth_self_score`` record of DESIGN.md: mean, p95 and max of ε per region."""
    return {region: {k: r["eps_abs"][k] for k in ("mean", "p95", "max")} for region, r in scores.items()}


def truth_self_score(truth: CaseTruth) -> dict:
    """Score the truth's own inverse field against itself: mean, p95 and max of ε (mm) per region."""
    return summarize_self_score(score_field(truth, truth.inverse, "inverse"))


__all__ = ["METRICS", "MOVING_MM", "PERIPROSTATIC_MM", "REGIONS", "REL_FLOOR_MM", "CaseTruth", "Region",
           "periprostatic_mask", "region_masks", "score_field", "truth_self_score",
           "summarize_self_score", "sample_field"]
