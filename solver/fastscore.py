"""The compiled path of :func:`solver.scoring.score_field`: the same numbers, a few passes per upload.

The numpy path builds ε, |u|, det J and the warped labels as full-size float64 temporaries and then
indexes every region mask for every metric. Here each per-voxel quantity is one kernel of
:mod:`solver.kernels`, and every region is reduced in the same pass: a voxel's regions are the set
bits of a uint64 code, built once per case from the same masks the numpy path uses
(``CaseTruth.regions``) and cached on the truth with everything else that does not depend on the
submission (|u|, the ``truth_disp`` statistics, the labels). Medians and 95th percentiles are exact
order statistics (numpy's linear interpolation), found through a histogram on the float's top bits
and a sort of the few values in the bins that hold the wanted ranks.

Selected by ``kernels="numba"`` (the default) or ``"numpy"``, or the ``PHYSREG_KERNELS`` environment
variable; see :func:`kernels_choice`.
"""
from __future__ import annotations

import logging
import os
from contextlib import contextmanager

import numpy as np

from .fields import check_field, norm

log = logging.getLogger(__name__)

CHOICES = ("numba", "numpy")
MAX_REGIONS = 64  # regions one combo table takes
PARALLEL_MIN_VOXELS = 500_000  # below this the kernels run on the calling thread: a fork-join costs more
QUANTILES = (50.0, 95.0)


def kernels_choice(kernels: str | None = None) -> str:
    """``kernels`` if given, else ``$PHYSREG_KERNELS``, else ``"numba"``; ``"numpy"`` when numba is absent."""
    choice = (kernels or os.environ.get("PHYSREG_KERNELS") or "numba").strip().lower()
    if choice not in CHOICES:
        raise ValueError(f"kernels must be one of {CHOICES}, got {choice!r}")
    if choice == "numba":
        try:
            import numba  # noqa: F401
        except ImportError:  # pragma: no cover - numba is a dependency; a broken install falls back
            log.warning("numba is not importable: scoring with the numpy path")
            return "numpy"
    return choice


def combo_layout(masks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(combo, member): a flat uint16 id per voxel naming the set of masks it lies in (0 = none),
    and member (n_combos, n_masks) bool, member[c, r] = combo c lies in the r-th mask of ``masks``."""
    if len(masks) > MAX_REGIONS:
        raise ValueError(f"{len(masks)} regions, the compiled path takes at most {MAX_REGIONS}")
    if not masks:
        return np.zeros(0, np.uint16), np.zeros((1, 0), bool)
    codes = np.zeros(next(iter(masks.values())).size, np.uint64)
    for r, m in enumerate(masks.values()):
        codes[m.ravel()] |= np.uint64(1) << np.uint64(r)
    u, inv = np.unique(codes, return_inverse=True)
    if u[0] != 0:
        u, inv = np.concatenate([np.zeros(1, np.uint64), u]), inv + 1
    if u.size > np.iinfo(np.uint16).max:
        raise ValueError(f"{u.size} region combinations, the compiled path takes at most 65535")
    member = ((u[:, None] >> np.arange(len(masks), dtype=np.uint64)[None, :]) & np.uint64(1)).astype(bool)
    return inv.astype(np.uint16).ravel(), member


def _combine(member: np.ndarray, n, mean_c, m2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-combo count, mean and centred second moment -> per-region (n, mean, std), ddof 0
    (Chan et al.'s pairwise update: M2 = Σ m2_c + n_c (mean_c - mean)²)."""
    M = member.astype(np.float64)
    nf = n.astype(np.float64)
    nr = nf @ M
    mean = ((mean_c * nf) @ M) / np.maximum(nr, 1.0)
    m2r = ((m2[:, None] + nf[:, None] * (mean_c[:, None] - mean[None, :]) ** 2) * M).sum(axis=0)
    return nr.astype(np.int64), mean, np.sqrt(m2r / np.maximum(nr, 1.0))


def _lerp(a: float, b: float, t: float) -> float:
    """numpy's percentile interpolation (``numpy.lib._function_base_impl._lerp``)."""
    d = b - a
    return b - d * (1.0 - t) if t >= 0.5 else a + d * t


def hist_bin(v: np.ndarray, lo: int, shift: int) -> np.ndarray:
    """numpy twin of the kernels' monotone histogram bin of float64 values (kernels._hbin)."""
    from .kernels import HIST_LOW, HIST_LOW_KEY

    key = np.ascontiguousarray(v, np.float64).view(np.int64).copy()
    key[v <= HIST_LOW] = HIST_LOW_KEY
    return (key - lo) >> shift


def _ranks(n: int) -> tuple[list[int], list[float]]:
    """numpy's 'linear' percentile: the order statistics (lo, hi per quantile) and the weights."""
    ranks, gammas = [], []
    for pct in QUANTILES:
        virt = pct / 100.0 * (n - 1)
        lo = int(np.floor(virt))
        ranks += [min(lo, n - 1), min(lo + 1, n - 1)]
        gammas.append(virt - lo)
    return ranks, gammas


def order_stats(v: np.ndarray, combo: np.ndarray, member: np.ndarray, hist: np.ndarray, lo: int,
                shift: int) -> np.ndarray:
    """(n_regions, len(QUANTILES)) percentiles of ``v`` per region, exactly numpy's linear method:
    the histogram names the bins of the wanted ranks, only their values are gathered and partitioned."""
    from . import kernels as K

    R = member.shape[1]
    hist_r = member.T.astype(np.int64) @ hist  # (R, N_BINS)
    cum = np.cumsum(hist_r, axis=1)
    plan, wanted = [], np.zeros(hist.shape, bool)
    for r in range(R):
        n = int(cum[r, -1])
        if n == 0:
            plan.append(None)
            continue
        ranks, gammas = _ranks(n)
        bins = np.searchsorted(cum[r], ranks, side="right")
        ub = np.unique(bins)
        wanted[np.ix_(member[:, r], ub)] = True
        plan.append((ranks, gammas, bins, ub))
    offsets = np.concatenate([[0], np.cumsum((hist * wanted).sum(axis=1))]).astype(np.int64)
    packed = K.collect_bins(v, combo, wanted, offsets, lo, shift)
    out = np.full((R, len(QUANTILES)), np.nan)
    for r, p in enumerate(plan):
        if p is None:
            continue
        ranks, gammas, bins, ub = p
        vals = np.concatenate([packed[offsets[c]:offsets[c + 1]] for c in np.flatnonzero(member[:, r])])
        if vals.size != hist_r[r, ub].sum():  # the combos also packed bins that other regions want
            vals = vals[np.isin(hist_bin(vals, lo, shift), ub)]
        below = cum[r] - hist_r[r]  # values in the bins below each bin
        pos = [int(hist_r[r, ub[ub < b]].sum()) + int(k - below[b]) for k, b in zip(ranks, bins)]
        vals.partition(sorted(set(pos)))
        for q in range(len(QUANTILES)):
            out[r, q] = _lerp(vals[pos[2 * q]], vals[pos[2 * q + 1]], gammas[q])
    return out


def _labels_for_kernel(labels: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(labels, np.uint8 if labels.max(initial=0) < 256 else np.int32)


def _ref_layout(truth, stats_fn) -> dict:
    """Everything on the reference side that is the same for every submission to this case."""
    masks = truth.regions("reference")
    u = truth.forward
    um = norm(u.astype(np.float64, copy=False)).ravel()
    combo, member = combo_layout(masks)
    return {"names": list(masks), "combo": combo, "member": member, "umag": um, "u": _native_field(u),
            "truth_disp": [stats_fn(um[m.ravel()]) for m in masks.values()],
            "um_mean": [float(um[m.ravel()].mean()) for m in masks.values()],
            "n_voxels": [float(m.sum()) for m in masks.values()]}


def _own_layout(truth, side: str) -> dict:
    masks = truth.regions(side)
    src, own = ((truth.reference_labels, truth.deformed_labels) if side == "deformed"
                else (truth.deformed_labels, truth.reference_labels))
    ok = all(a.dtype.kind in "ui" and a.min(initial=0) >= 0 for a in (src, own))
    n_labels = int(max(src.max(initial=0), own.max(initial=0))) + 1 if ok else 0
    combo, member = combo_layout(masks)
    return {"names": list(masks), "combo": combo, "member": member, "n_labels": n_labels,
            "src": _labels_for_kernel(src) if ok else src, "own": _labels_for_kernel(own) if ok else own}


def _native_field(a: np.ndarray) -> np.ndarray:
    """A field the kernels take as is (native float32/float64, C order), else a float64 copy."""
    return a if a.dtype in (np.float32, np.float64) and a.flags.c_contiguous else np.ascontiguousarray(a, np.float64)


def _ref_metrics(truth, field, convention: str, rel_floor_mm: float, stats_fn) -> tuple[list, list]:
    """Names and per-region dicts of eps_abs, eps_rel, eps_rel_robust, truth_disp on the reference grid."""
    from . import kernels as K

    grid = truth.grid
    ref = truth.cached("fast_ref", lambda: _ref_layout(truth, stats_fn))
    inv = np.linalg.inv(grid.index_to_physical_matrix)
    eps = np.empty(grid.shape)
    if convention == "inverse":
        K.compose_norm(ref["u"], field, inv, eps)
    else:
        K.compose_norm(field, _native_field(truth.inverse), inv, eps)
    eps = eps.ravel()
    combo, member, um = ref["combo"], ref["member"], ref["umag"]
    C = member.shape[0]
    lo, hi = K.key_range(eps, combo)
    shift = K.hist_shape(lo, hi)
    n, mean, m2, mx, hist, nr, meanr, m2r = K.ref_pass(eps, um, rel_floor_mm, combo, C, lo, shift)
    ea = dict(zip(("n", "mean", "std"), _combine(member, n, mean, m2)))
    ea["max"] = np.where(member, mx[:, None], -np.inf).max(axis=0)
    pct = order_stats(eps, combo, member, hist, lo, shift)
    ea["median"], ea["p95"] = pct[:, 0], pct[:, 1]
    rel = dict(zip(("n", "mean", "std"), _combine(member, nr, meanr, m2r)))
    R = member.shape[1]
    out = []
    for r in range(R):
        has = ea["n"][r] > 0
        res = {"eps_abs": ({"mean": float(ea["mean"][r]), "std": float(ea["std"][r]), "median": float(ea["median"][r]),
                            "p95": float(ea["p95"][r]), "max": float(ea["max"][r])} if has else
                           {k: None for k in ("mean", "std", "median", "p95", "max")}),
               "eps_rel": {"mean": float(rel["mean"][r]) if rel["n"][r] else None,
                           "std": float(rel["std"][r]) if rel["n"][r] else None},
               "eps_rel_robust": {"mean": float(ea["mean"][r] / ref["um_mean"][r]) if ref["um_mean"][r] > 0 else None},
               "truth_disp": ref["truth_disp"][r]}
        out.append(res)
    return ref, out


def _own_metrics(truth, field, convention: str) -> tuple[dict, dict, np.ndarray]:
    """fold_fraction and sdlogj per own-grid region name, and the Dice counts (n_labels, 3)."""
    from . import kernels as K
    from .fields import sample_labels_displaced

    grid = truth.grid
    side = "deformed" if convention == "inverse" else "reference"
    own = truth.cached(f"fast_own_{side}", lambda: _own_layout(truth, side))
    inv = np.linalg.inv(grid.index_to_physical_matrix)
    n, nf, ml, m2 = K.jacobian_stats(field, inv, own["combo"], own["member"].shape[0])
    nr, _, sd = _combine(own["member"], n, ml, m2)
    folds = nf @ own["member"].astype(np.int64)
    per = {name: (int(nr[r]), float(folds[r] / nr[r]) if nr[r] else None, float(sd[r]))
           for r, name in enumerate(own["names"])}
    if own["n_labels"]:
        counts = K.label_overlap(own["src"], field, inv, own["own"], own["n_labels"])
    else:  # labels the kernel does not take (negative or not integers): the numpy warp
        warped = sample_labels_displaced(own["src"], grid, field)
        ids = sorted(truth.labels_table)
        counts = {lid: (int((warped == lid).sum()), int((own["own"] == lid).sum()),
                        int(((warped == lid) & (own["own"] == lid)).sum())) for lid in ids}
    return per, own, counts


@contextmanager
def _threads_for(n_voxels: int):
    """One numba thread for small grids (no fork-join, whose wake-ups dominate on a busy machine)."""
    import numba

    before = numba.get_num_threads()
    if n_voxels < PARALLEL_MIN_VOXELS and before > 1:
        numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def score_compiled(truth, field: np.ndarray, convention: str, rel_floor_mm: float, stats_fn) -> dict:
    """:func:`solver.scoring.score_field` with the compiled kernels (same result to rounding)."""
    from .kernels import LAUNCH_LOCK

    with LAUNCH_LOCK, _threads_for(truth.grid.n_voxels):
        return _score_compiled(truth, field, convention, rel_floor_mm, stats_fn)


def _score_compiled(truth, field: np.ndarray, convention: str, rel_floor_mm: float, stats_fn) -> dict:
    check_field(field, truth.grid, "submitted field")
    field = _native_field(field)
    ref, ref_res = _ref_metrics(truth, field, convention, rel_floor_mm, stats_fn)
    per, own, counts = _own_metrics(truth, field, convention)
    name_to_id = {v: k for k, v in truth.labels_table.items()}
    out = {}
    for r, region in enumerate(ref["names"]):
        res = ref_res[r]
        n_own, ff, sd = per.get(region, (0, None, None))
        res["fold_fraction"] = {"mean": ff if n_own else None}
        res["sdlogj"] = {"mean": sd if n_own else None}
        lid = name_to_id.get(region)
        if lid is not None:
            a, b, both = _dice_counts(counts, lid)
            res["dice"] = {"mean": float(2.0 * both / (a + b)) if a + b else None}
        res["n_voxels"] = {"mean": ref["n_voxels"][r]}
        out[region] = res
    return out


def _dice_counts(counts, lid: int) -> tuple[int, int, int]:
    if isinstance(counts, dict):
        return counts.get(lid, (0, 0, 0))
    if not 0 <= lid < counts.shape[1]:
        return 0, 0, 0
    return int(counts[0, lid]), int(counts[1, lid]), int(counts[2, lid])
