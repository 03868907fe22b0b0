"""The truth's error bar per region: discretization, outer box, interpolation floor.

``truth_uncertainty_mm[region]`` is the largest of
- the discretization estimate of the shipped level (solver/levels.py, uniform levels only);
- the outer-box sensitivity: mean |u_M - u_M+32| when the mechanical box (the image ROI grown by
  ``mesh.box_margin_mm`` on every side, fixed on its faces) grows by ``BOX_GROWTH_MM`` more on every
  side, measured on the coarsest level (the box's effect is a smooth far field; ``physreg verify``
  compares it with the shipped level's on one case per experiment type);
- the interpolation floor: the p95 of the truth's own score (``truth_self_score``), what the
  stored float32 grids and trilinear interpolation cost an exact submission.
A difference between two methods' scores below it is not significant.
"""
from __future__ import annotations

from solver.anatomy import AnatomyVolume
from solver.levels import SampledField, elastic_mask, field_difference, sample_solution, solve_level

BOX_GROWTH_MM = 32.0


def box_sensitivity(scene, anat: AnatomyVolume, fine_voxels: float, base: SampledField | None = None,
                    load=None, growth_mm: float = BOX_GROWTH_MM, target_labels=None) -> dict:
    """Per-region mean / p95 / max of |u_M - u_M+growth| (mm) at one level, M = ``scene.mesh.box_margin_mm``.

    ``base`` is the level's field with the scene's box if already solved; otherwise it is solved.
    ``target_labels``: the day-2 label map of a surface-matching load (as the level selection gets it).
    """
    margin = float(scene.mesh.box_margin_mm)
    if base is None:
        base = sample_solution(solve_level(scene, anat, fine_voxels, target_labels, load=load, box_margin_mm=margin),
                               anat.grid)
    grown = sample_solution(solve_level(scene, anat, fine_voxels, target_labels, load=load,
                                        box_margin_mm=margin + growth_mm), anat.grid)
    diff = field_difference(base, grown, anat.labels, elastic_mask(anat.labels, scene.materials), anat.labels_table)
    return {"box_margin_mm": margin, "growth_mm": growth_mm, "fine_voxels": float(fine_voxels),
            "regions": {r: v for r, v in diff.items() if isinstance(v, dict)}}


def truth_uncertainty(regions, level_report: dict, box: dict | None, self_score: dict) -> tuple[dict, dict]:
    """(``truth_uncertainty_mm`` {region: mm}, its parts {region: {term: mm}}) for each of ``regions``.

    A region without its own discretization or box figure takes the largest over the regions that
    have one (never a smaller one).
    """
    disc = _chosen_estimates(level_report)
    boxr = {r: v["mean"] for r, v in (box or {}).get("regions", {}).items()}
    out, parts = {}, {}
    for r in regions:
        terms = {"discretization": disc.get(r, max(disc.values()) if disc else None),
                 "box": boxr.get(r, max(boxr.values()) if boxr else None),
                 "interpolation_p95": (self_score.get(r) or {}).get("p95")}
        known = [v for v in terms.values() if v is not None]
        out[r] = float(max(known)) if known else None
        parts[r] = terms
    return out, parts


def _chosen_estimates(level_report: dict) -> dict:
    """{region: estimate mm} of the shipped level, empty without an estimate."""
    chosen = level_report.get("chosen_fine_voxels")
    for entry in level_report.get("levels", []):
        if entry.get("fine_voxels") == chosen and entry.get("region_estimates_mm"):
            return dict(entry["region_estimates_mm"])
    return {}


def estimate_kind(level_report: dict) -> str:
    """One line: how the shipped level's discretization estimate was made."""
    if level_report.get("estimate_mm") is None:
        return "none (a single mesh level): the error bar holds only the box and interpolation terms"
    n = len(level_report.get("levels", []))
    return (f"uniform refinement ({n} levels solved); worst region {level_report.get('estimate_region')}: "
            f"{level_report.get('kind_worst')}")
