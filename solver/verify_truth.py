"""``physreg verify`` checks of the truth's error bar, on one case per experiment type (s0 exp1, s0 exp2).

- ``discretization_estimate``: the shipped level's per-region estimate e_k (solver/levels.py, uniform
  levels, contraction F calibrated per load type and region) against a one-level-finer uniform solve, whose difference d_k =
  |u_k - u_k+1| (region mean) it predicts: e_k = d_k-1 F/(1-F), and d_k = (1 - F) e_k if the
  contraction holds. Passes when ``ratio`` = d_k / ((1 - F) e_k), the actual difference over the
  predicted one, lies in [0.5, 2] in every region. The raw d_k / e_k (``difference_over_estimate``)
  is reported beside it with its expected value 1 - F: a test of it against [0.5, 2] holds an exact
  estimator only when F <= 0.5, and the bladder pressure's F of 0.5 to 0.9 gives 0.1 to 0.5.
  Quick mode: pelvis-quick (4 mm voxels, shipped 4 mm, finer 2 mm); full: pelvis-v1 (2 mm voxels,
  shipped 2 mm, finer 1 mm).
- ``box_sensitivity``: mean |u_M - u_M+32| per region when the mechanical box grows 32 mm on every
  side, at the shipped level and at the coarsest level (the one a build measures per case); passes
  if the shipped level's is within the discretization tolerance in every region.
"""
from __future__ import annotations

import logging
import time

from solver.checks import Check

log = logging.getLogger(__name__)

RATIO_RANGE = (0.5, 2.0)
CASES = ("exp1", "exp2")


def _case(quick: bool, tag: str):
    from solver.anatomy import build_anatomy
    from solver.suites import suite_scenes
    suite = "pelvis-quick" if quick else "pelvis-v1"
    scene = {s.case_id: s for s in suite_scenes(suite)}[f"{suite}-c00-{tag}"]
    return scene, build_anatomy(scene)


def estimate_ratios(estimate: dict, actual: dict, contraction) -> tuple[dict, dict]:
    """({region: actual d_k / predicted (1 - F) e_k}, {region: d_k / e_k}) for the regions with both,
    F the region's contraction (a ``solver.levels.Contraction`` or one float for all)."""
    from solver.levels import as_contraction
    C = as_contraction(contraction)
    raw = {r: actual[r] / estimate[r] for r in estimate if r in actual and estimate[r] > 0}
    return {r: v / (1.0 - C.of(r)) for r, v in raw.items()}, raw


def estimate_against_finer(scene, anat) -> dict:
    """Shipped level's region estimates, the actual difference to the next finer uniform level, and their ratio."""
    from solver.levels import (contraction_for, elastic_mask, field_difference, level_estimates, sample_solution,
                               scene_voxel_mm, solve_level, solve_with_level_selection)
    from solver.loads import day2_targets

    t0 = time.perf_counter()
    targets = day2_targets(scene)  # a match load's day-2 label map (None for other loads)
    sel = solve_with_level_selection(scene, anat, target_labels=targets)
    rep = sel.report
    h = rep["chosen_fine_voxels"]
    est = next(e for e in rep["levels"] if e["fine_voxels"] == h)["region_estimates_mm"]
    shipped = sample_solution(sel.solution, anat.grid)
    uniform = scene.model_copy(update={"mesh": scene.mesh.model_copy(update={"subvoxel_margin_mm": None})})
    finer_sol = solve_level(uniform, anat, h / 2.0, targets)
    finer = sample_solution(finer_sol, anat.grid)
    diff = field_difference(shipped, finer, anat.labels, elastic_mask(anat.labels, scene.materials), anat.labels_table)
    F = contraction_for(scene.load, scene_voxel_mm(scene))
    ratio, raw = estimate_ratios(est, {r: diff[r]["mean"] for r in diff if isinstance(diff[r], dict)}, F)
    # the error of the shipped level as the finer solve sees it: d_k / (1 - F)
    k = [e["fine_voxels"] for e in rep["levels"]].index(h)
    diffs = [e["difference_to_next"] for e in rep["levels"][:k]] + [diff]
    seen = level_estimates(diffs, [False] * (k + 2), k, contraction=F)["regions"]
    lo, hi = RATIO_RANGE
    return {"case_id": scene.case_id, "shipped_fine_voxels": h, "finer_fine_voxels": h / 2.0,
            "shipped_dof": 3 * sel.solution.mesh.n_nodes, "finer_dof": 3 * finer_sol.mesh.n_nodes,
            "estimate_mm": est, "kind": rep.get("kind"),
            "contraction": {"load_type": F.load_type, "voxel_mm": F.voxel_mm, "F": {r: F.of(r) for r in est}},
            "actual_difference_mm": {r: diff[r]["mean"] for r in est if r in diff},
            "predicted_difference_mm": {r: (1.0 - F.of(r)) * est[r] for r in ratio},
            "ratio": ratio, "ratio_range": list(RATIO_RANGE), "ratio_kind": "actual difference / predicted (1 - F) x estimate",
            "difference_over_estimate": raw,
            "difference_over_estimate_expected": {r: 1.0 - F.of(r) for r in raw},
            "richardson_with_finer_mm": seen,
            "passed": bool(ratio) and all(lo <= v <= hi for v in ratio.values()),
            "time_s": time.perf_counter() - t0, "_selection": sel, "_shipped": shipped}


def box_at_levels(scene, anat, sel, shipped) -> dict:
    """Box sensitivity (region means, mm) at the shipped and at the coarsest level."""
    from solver.loads import day2_targets
    from solver.uncertainty import box_sensitivity
    t0 = time.perf_counter()
    h = sel.report["chosen_fine_voxels"]
    targets = day2_targets(scene)
    at_shipped = box_sensitivity(scene, anat, h, shipped, target_labels=targets)
    at_coarse = box_sensitivity(scene, anat, sel.coarsest_voxels, sel.coarsest, target_labels=targets)
    tol = scene.discretization_tol_mm
    mean = {k: {r: v["mean"] for r, v in b["regions"].items()} for k, b in (("shipped", at_shipped),
                                                                               ("coarsest", at_coarse))}
    return {"case_id": scene.case_id, "box_margin_mm": at_shipped["box_margin_mm"],
            "growth_mm": at_shipped["growth_mm"],
            "shipped_fine_voxels": h, "coarsest_fine_voxels": sel.coarsest_voxels,
            "shipped_mm": mean["shipped"], "coarsest_mm": mean["coarsest"], "tolerance_mm": tol,
            "passed": all(v <= tol for v in mean["shipped"].values()), "time_s": time.perf_counter() - t0}


def truth_checks(quick: bool) -> list[Check]:
    """The two checks above over one case per experiment type."""
    est_rows, box_rows = [], []
    try:
        for tag in CASES:
            scene, anat = _case(quick, tag)
            row = estimate_against_finer(scene, anat)
            sel, shipped = row.pop("_selection"), row.pop("_shipped")
            est_rows.append(row)
            box_rows.append(box_at_levels(scene, anat, sel, shipped))
            log.info("%s: estimate ratio %s; box %s", scene.case_id,
                     {r: round(v, 2) for r, v in row["ratio"].items()},
                     {r: round(v, 4) for r, v in box_rows[-1]["shipped_mm"].items()})
    except Exception as exc:  # a crash is a failed check, reported
        log.exception("truth checks failed")
        err = {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
        return [Check("discretization_estimate", False, err), Check("box_sensitivity", False, err)]
    ratios = [v for r in est_rows for v in r["ratio"].values()]
    boxes = [v for r in box_rows for v in r["shipped_mm"].values()]
    return [Check("discretization_estimate", all(r["passed"] for r in est_rows),
                  {"min_ratio": min(ratios), "max_ratio": max(ratios), "cases": est_rows}),
            Check("box_sensitivity", all(r["passed"] for r in box_rows),
                  {"max_shipped_mm": max(boxes), "cases": box_rows})]
