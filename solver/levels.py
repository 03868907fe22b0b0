"""Mesh levels: solve one level, compare levels, estimate each level's error, pick the one to ship.

The scene lists fine sizes (voxels) from coarse to fine (a size below one voxel refines only near
the prostate when ``subvoxel_margin_mm`` is set, solver/mesh.py; such local levels are skipped: an
audit found a 1 mm uniform re-solve 2.2x further from the shipped field than the local estimate
said). Uniform levels refine every interface; at and below one voxel they share one geometry (organs
and bones at the voxel labels), above it the tets sample the labels.

The error estimate (``level_estimates``, per region: domain and every labelled region). Rates
observed per region from these levels are not usable: the 2 -> 1 voxel step mixes the geometry's
first-order error with the discretization's, so d(1, 0.5) / d(2, 1) ranged 0.14 to 0.85 by region on
pelvis-quick c00 exp1 (and 0.58 to 2.98 on exp2, with bones still changing geometry below a voxel),
and the old estimate's ratio to a one-level-finer solve's difference was 0.14 to 2.98 by region. Instead the finest
level's error is the sum of the differences still to come, each F times the one before (F/(1-F) x
the last one), with a contraction F per load type and region, fitted at each suite's voxel size on 6
anatomies no suite serves and checked on public ones (``CONTRACTION``, ``CALIBRATION``); a coarser level's error is its difference to the finest plus that. The coarsest
level whose worst region estimate is within ``scene.discretization_tol_mm`` and whose mesh materials
agree with the voxel labels (organ Dice >= ``mesh.min_organ_dice``) is shipped; if none does, the
finest is shipped and the report's ``warning`` says so.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from solver import labels as L
from solver.anatomy import AnatomyVolume
from solver.grid import Grid
from solver.loads import BoundaryConditions, boundary_conditions
from solver.mesh import PelvisMesh, build_mesh, mesh_label_dice

SCORED_REGIONS = ("prostate", "bladder", "rectum")
# Contraction F = d(k, k+1) / d(k-1, k) of the per-region mean differences between successive uniform
# levels (2, 1 and 0.5 voxels), per load type and region: the geometric mean over 6 anatomies that no
# served suite uses (the hidden split's generator keyed by the public strings in CALIBRATION), checked
# on the public pelvis-quick cases (python -m benchmarks.contraction_fit). One F per load type was
# fitted before; it put pelvis-quick c00-exp1's prostate at 0.37 of its next difference (its own ratio
# 0.078 against F = 0.21) and c00-exp2's rectus abdominis at 2.5. Regions of a load type range 0.14 to
# 0.40 (surface data) and 0.49 to 1.7 (pressure) in F, so one F cannot hold them all.
# F also depends on the mesh sizes, which are set in voxels: a table holds for the voxel size it was fitted
# at, and a case takes the one fitted nearest its own (``calibrated_voxel_mm``). pelvis-v1 (2 mm) first used
# pelvis-quick's (4 mm): its full verify put fat, pelvic floor, obturator internus and ischiorectal fat at
# 0.35 to 0.47 of their next exp2 difference, whose own ratios at 4/2/1 mm are about half those at 8/4/2 mm.
# A ratio >= 1 (differences that do not shrink: the bladder wall, one or two elements thick, locks in
# bending under the pressure) has no geometric tail; it is capped at F_MAX, an error bar of 9x the
# last difference: a stated rule, not an estimate, and neither a bound (``capped`` in CALIBRATION).
F_MAX = 0.9
CONTRACTION = {  # voxel size (mm) of the suite fitted on -> load type -> F per region, capped at F_MAX
    4.0: {  # pelvis-quick (benchmarks/contraction_fit.py prints these tables)
        "dirichlet": {"bladder": 0.395, "domain": 0.224, "fat": 0.16, "gluteus": 0.262, "iliopsoas": 0.201,
                      "ischiorectal_fat": 0.166, "levator_ani": 0.194, "mesorectal_fat": 0.256,
                      "obturator_internus": 0.201, "pelvic_fat": 0.231, "pelvic_floor": 0.163,
                      "periprostatic_fat": 0.223, "prostate": 0.144, "rectoprostatic_fascia": 0.318,
                      "rectum": 0.279, "rectus_abdominis": 0.205, "soft_tissue": 0.205},
        "pressure": {"bladder": 0.9, "domain": 0.856, "fat": 0.614, "gluteus": 0.517, "iliopsoas": 0.9,
                     "ischiorectal_fat": 0.648, "levator_ani": 0.594, "mesorectal_fat": 0.85,
                     "obturator_internus": 0.494, "pelvic_fat": 0.9, "pelvic_floor": 0.833,
                     "periprostatic_fat": 0.9, "prostate": 0.9, "rectoprostatic_fascia": 0.9, "rectum": 0.9,
                     "rectus_abdominis": 0.9, "soft_tissue": 0.8},
    },
    2.0: {  # pelvis-v1
        "dirichlet": {"bladder": 0.424, "domain": 0.268, "fat": 0.15, "gluteus": 0.219, "iliopsoas": 0.225,
                      "ischiorectal_fat": 0.176, "levator_ani": 0.212, "mesorectal_fat": 0.346,
                      "obturator_internus": 0.109, "pelvic_fat": 0.292, "pelvic_floor": 0.19,
                      "periprostatic_fat": 0.409, "prostate": 0.213, "rectoprostatic_fascia": 0.257, "rectum": 0.344,
                      "rectus_abdominis": 0.381, "soft_tissue": 0.24},
        "pressure": {"bladder": 0.9, "domain": 0.681, "fat": 0.361, "gluteus": 0.269, "iliopsoas": 0.731,
                     "ischiorectal_fat": 0.373, "levator_ani": 0.412, "mesorectal_fat": 0.796,
                     "obturator_internus": 0.268, "pelvic_fat": 0.859, "pelvic_floor": 0.521,
                     "periprostatic_fat": 0.738, "prostate": 0.839, "rectoprostatic_fascia": 0.9, "rectum": 0.846,
                     "rectus_abdominis": 0.9, "soft_tissue": 0.593},
    },
}
CALIBRATION = {  # voxel size (mm) -> how its table was fitted and checked
    4.0: {
        "command": "python -m benchmarks.contraction_fit --suite pelvis-quick",
        "levels_voxels": [2.0, 1.0, 0.5],
        "fitted_on": "pelvis-quick-test-c00..c02 exp1 / exp2 keyed by 'calibration-A' and 'calibration-B' (6 anatomies)",
        "statistic": "geometric mean over the fit cases of d(1, 0.5) / d(2, 1), per region, capped at F_MAX",
        "checked_on": "pelvis-quick-c00..c02 exp1 / exp2 (public, held out)",
        # the held-out (case, region) pairs whose own ratio lies within [F/2, 2F] (what verify tests on c00)
        "check_in_range": {"dirichlet": "49 of 51 (c02: pelvic_floor 2.07, rectoprostatic_fascia 0.40)",
                           "pressure": "51 of 51"},
        # regions whose fitted ratio reached F_MAX (geometric mean >= 0.9; the fit range beside it)
        "capped": {"pressure": {"bladder": [0.74, 1.10], "iliopsoas": [0.57, 1.61], "pelvic_fat": [0.73, 1.23],
                                "periprostatic_fat": [0.51, 2.10], "prostate": [0.65, 3.21],
                                "rectoprostatic_fascia": [0.83, 3.02], "rectum": [0.52, 1.49],
                                "rectus_abdominis": [0.68, 2.12]}},
    },
    2.0: {
        "command": "python -m benchmarks.contraction_fit --suite pelvis-v1 --check 1",
        "levels_voxels": [2.0, 1.0, 0.5],
        "fitted_on": "pelvis-v1-test-c00..c02 exp1 / exp2 keyed by 'calibration-A' and 'calibration-B' (6 anatomies)",
        "statistic": "geometric mean over the fit cases of d(1, 0.5) / d(2, 1), per region, capped at F_MAX",
        "checked_on": "pelvis-v1-c00 exp1 / exp2 (public, held out; the case physics verify tests)",
        "check_in_range": {"dirichlet": "17 of 17 (0.65 to 1.07)", "pressure": "17 of 17 (0.59 to 1.25)"},
        "capped": {"pressure": {"bladder": [0.70, 1.23], "rectoprostatic_fascia": [0.59, 1.67],
                                "rectus_abdominis": [0.50, 1.38]}},
    },
}


@dataclass(frozen=True)
class Contraction:
    """The contraction F of one load type at one calibrated voxel size: per region, and ``default`` for a
    region not fitted (the largest fitted F: never a smaller error bar)."""
    load_type: str
    per_region: dict
    default: float
    voxel_mm: float | None = None  # the calibrated voxel size the table was fitted at (None: not a table)

    def of(self, region: str) -> float:
        """F of ``region`` (``default`` if it was not fitted)."""
        return float(self.per_region.get(region, self.default))

    @classmethod
    def uniform(cls, F: float) -> "Contraction":
        """One F for every region."""
        return cls("uniform", {}, float(F))

    def to_dict(self) -> dict:
        """JSON-ready: the table, its default, the cap, the voxel size it was fitted at and its calibration record."""
        return {"load_type": self.load_type, "F": dict(self.per_region), "default_F": self.default,
                "F_max": F_MAX, "voxel_mm": self.voxel_mm,
                "calibration": CALIBRATION.get(self.voxel_mm)}


@dataclass
class Solution:
    """One solved mesh level: mesh, boundary conditions, nodal displacement u (N,3) mm."""
    mesh: PelvisMesh
    bc: BoundaryConditions
    u: np.ndarray
    solve: dict
    timings: dict = field(default_factory=dict)


@dataclass
class SampledField:
    """A P1 field at the voxel centres: u (Z,Y,X,3) mm, inside (Z,Y,X) bool, tet_index (Z,Y,X) (-1 outside)."""
    u: np.ndarray
    inside: np.ndarray
    tet_index: np.ndarray


@dataclass
class LevelSelection:
    """The shipped level's solution, the report of every level solved (JSON-ready dict), and the
    coarsest level's fine size and sampled field (for the outer-box sensitivity, solver/uncertainty.py)."""
    solution: Solution
    report: dict
    coarsest_voxels: float
    coarsest: SampledField


def lame_per_element(mesh: PelvisMesh, materials: dict) -> tuple[np.ndarray, np.ndarray]:
    """Lamé parameters (lambda, mu) per tet (M,) in kPa from the scene's materials."""
    from solver.fem import lame_parameters
    ids = np.unique(mesh.material)
    pos = np.searchsorted(ids, mesh.material)  # one lookup per material, not per element
    E = np.array([materials[int(m)].E_kPa for m in ids])[pos]
    nu = np.array([materials[int(m)].nu for m in ids])[pos]
    return lame_parameters(E, nu)


def solve_level(scene, anat: AnatomyVolume, fine_voxels: float, target_labels=None, load=None,
                target_surfaces=None, box_margin_mm: float | None = None) -> Solution:
    """Mesh at one fine size (mechanical box grown by ``box_margin_mm``, default the scene's), assemble,
    apply the (scaled) load, solve."""
    from solver.fem import assemble_elasticity, solve_elasticity

    t = {}
    t0 = time.perf_counter()
    mesh = build_mesh(anat.labels, anat.grid, scene.materials, scene.mesh, fine_voxels, box_margin_mm)
    t["mesh"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    lam, mu = lame_per_element(mesh, scene.materials)
    K = assemble_elasticity(mesh.nodes, mesh.tets, lam, mu)
    t["assemble"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bc = boundary_conditions(mesh, anat.labels, anat.grid, load or scene.load, target_labels, target_surfaces)
    t["loads"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    dofs, vals = bc.fixed_dofs()
    u, info = solve_elasticity(K, bc.force, dofs, vals, scene.solver_settings(), nodes=mesh.nodes)
    t["solve"] = time.perf_counter() - t0
    return Solution(mesh=mesh, bc=bc, u=u, solve=info.to_dict(), timings=t)


def sample_solution(sol: Solution, grid: Grid) -> SampledField:
    """The solution's P1 field at the voxel centres of ``grid``."""
    from solver.raster import interpolate_p1, locate_voxels
    ti, bary = locate_voxels(sol.mesh.nodes, sol.mesh.tets, grid)
    return SampledField(u=interpolate_p1(ti, bary, sol.mesh.tets, sol.u), inside=ti >= 0, tet_index=ti)


def region_masks(labels: np.ndarray, inside: np.ndarray, labels_table: dict | None = None) -> dict[str, np.ndarray]:
    """``domain`` (= ``inside``) and every labelled region within it, named as the scorer names them."""
    table = L.PELVIS_LABELS if labels_table is None else labels_table
    out = {"domain": inside}
    for lid, name in sorted(table.items()):
        m = inside & (labels == lid)
        if m.any():
            out[name] = m
    return out


def elastic_mask(labels: np.ndarray, materials: dict) -> np.ndarray:
    """Voxels labelled with an elastic material (the scored tissue), (Z,Y,X) bool."""
    return np.isin(labels, [lid for lid, m in materials.items() if m.role == "elastic"])


def field_difference(a: SampledField, b: SampledField, labels: np.ndarray, scored: np.ndarray | None = None,
                     labels_table: dict | None = None) -> dict:
    """Per-region mean / p95 / max of |a - b| (mm) on voxels inside both meshes (and ``scored``).

    Regions are ``domain`` and each label present; ``criterion_mm`` is the worst region mean.
    """
    d = np.linalg.norm(a.u - b.u, axis=-1)
    both = a.inside & b.inside if scored is None else a.inside & b.inside & scored
    out = {}
    for r, m in region_masks(labels, both, labels_table).items():
        x = d[m]
        out[r] = {"mean": float(x.mean()), "p95": float(np.percentile(x, 95)), "max": float(x.max())}
    out["criterion_mm"] = max(v["mean"] for k, v in out.items() if isinstance(v, dict))
    return out


def calibrated_voxel_mm(voxel_mm: float) -> float:
    """The voxel size with a fitted table nearest ``voxel_mm`` (by ratio): F depends on the mesh sizes, which
    are set in voxels, so a table holds for the voxel size it was fitted at."""
    return min(CONTRACTION, key=lambda v: (abs(math.log(v / float(voxel_mm))), -v))


def scene_voxel_mm(scene) -> float:
    """A scene's voxel size (mm): the geometric mean of its grid spacing."""
    sp = [float(x) for x in scene.grid.spacing]
    return math.prod(sp) ** (1.0 / len(sp))


def contraction_for(load, voxel_mm: float) -> Contraction:
    """The contraction of a load's type (``load_type``: Dirichlet surface data, match or surface, or a
    pressure), from the table fitted at the voxel size nearest ``voxel_mm``."""
    kind = "pressure" if getattr(load, "kind", None) == "pressure" else "dirichlet"
    v = calibrated_voxel_mm(voxel_mm)
    table = CONTRACTION[v][kind]
    return Contraction(kind, dict(table), max(table.values()), v)


def as_contraction(contraction) -> Contraction:
    """A ``Contraction`` from one (a float: the same F for every region; None: F_MAX)."""
    if isinstance(contraction, Contraction):
        return contraction
    return Contraction.uniform(F_MAX if contraction is None else float(contraction))


def _region_estimate(d, ok: list[int], k: int, F: float) -> tuple[float, str] | None:
    """(estimate, kind) of level k for one region; ``d(j)`` its difference j/j+1, ``ok`` the usable j."""
    usable = [j for j in ok if d(j) is not None]
    if not usable:
        return None
    last = usable[-1]                      # the finest uniform pair: e_last+1 = d_last F / (1 - F)
    tail = d(last) * F / (1.0 - F)
    capped = " (capped: this region's differences do not shrink at these levels)" if F >= F_MAX else ""
    if k > last:
        kind = (f"finest: last difference (levels {last}-{last + 1}, 0-based) x F/(1-F), F = {F:g}"
                if k == last + 1 else f"carried from level {last + 1} (a local level refines no surroundings)")
        return float(tail), kind + capped
    between = [d(j) for j in range(k, last + 1) if j in usable]
    return float(sum(between) + tail), f"differences to the finest level + its error (F = {F:g})" + capped


def level_estimates(diffs: list[dict], local: list[bool], k: int, coarse: list[bool] | None = None,
                    contraction: Contraction | float | None = None) -> dict:
    """Estimated mean error of level k per region, from the differences between uniform levels.

    ``diffs[j]`` is ``field_difference`` of levels j and j+1; ``local[j]`` says level j is refined only
    near the prostate (its comparisons speak for no region). With the last uniform difference d_L and
    the region's calibrated contraction F (``CONTRACTION``; each further difference F times the one before), the
    finest level's error is the sum of the differences still to come, e_L+1 = d_L F / (1 - F) (Richardson
    with 2^-p = F), and a coarser level's is e_k = d_k + ... + d_L + e_L+1. ``coarse`` is accepted and
    not used: the contraction was fitted on levels that cross the voxel size (module doc).
    """
    C = as_contraction(contraction)
    out = {"regions": {}, "kind": {}}
    names = {r for dj in diffs for r, v in dj.items() if isinstance(v, dict)}
    ok = [j for j in range(len(diffs)) if not local[j + 1] and not local[j]]
    for r in ["domain"] + sorted(names - {"domain"}):
        def d(j):
            return diffs[j][r]["mean"] if 0 <= j < len(diffs) and r in diffs[j] else None
        est = _region_estimate(d, ok, k, C.of(r))
        if est is not None:
            out["regions"][r], out["kind"][r] = est
    if out["regions"]:
        worst = max(out["regions"], key=out["regions"].get)
        out["estimate_mm"] = out["regions"][worst]
        out["worst_region"] = worst
    else:
        out["estimate_mm"] = None
    return out


def uniform_levels(scene) -> list[float]:
    """The scene's levels that refine every interface (a sub-voxel level with a margin is local)."""
    local = scene.mesh.subvoxel_margin_mm is not None
    out = [h for h in scene.mesh.levels if not (local and h < 1.0)]
    return out or [scene.mesh.levels[0]]


def organ_dice_ok(dice: dict, floor: float) -> bool:
    """True if every scored organ present in ``dice`` reaches ``floor``."""
    return all((dice.get(o) or 0.0) >= floor for o in SCORED_REGIONS if o in dice)


def _first_eligible(diffs, local, coarse, dices, tol, floor, F) -> int | None:
    """The coarsest solved level whose estimate is within ``tol`` with organ Dice ok."""
    for j in range(len(dices)):
        est = level_estimates(diffs, local, j, coarse, F)
        if est["estimate_mm"] is not None and est["estimate_mm"] <= tol and organ_dice_ok(dices[j], floor):
            return j
    return None


def solve_with_level_selection(scene, anat: AnatomyVolume, target_labels=None, load=None,
                               progress=None) -> LevelSelection:
    """Solve levels coarse to fine until one is eligible (estimate <= tol, organ Dice ok); ship the coarsest."""
    tol = scene.discretization_tol_mm
    report = {"tolerance_mm": tol, "levels": [],
              "criterion": "max over the scored regions of the estimated mean |u_k - u| (mm), uniform levels"}
    levels = uniform_levels(scene)
    skipped = [h for h in scene.mesh.levels if h not in levels]
    if skipped:
        report["skipped_local_levels"] = skipped
    if not scene.mesh.select_level or len(levels) == 1:
        sol = solve_level(scene, anat, levels[0], target_labels, load)
        report["levels"].append({"fine_voxels": levels[0], "n_dof": 3 * sol.mesh.n_nodes, "estimate_mm": None})
        report.update(chosen_fine_voxels=levels[0], estimate_mm=None, met=None, kind=None,
                      warning="no discretization estimate (a single mesh level)")
        return LevelSelection(sol, report, levels[0], sample_solution(sol, anat.grid))
    local = [False] * len(levels)
    coarse = [h > 1.0 for h in levels]
    F = contraction_for(load or scene.load, scene_voxel_mm(scene))
    report["contraction"] = F.to_dict()
    floor = scene.mesh.min_organ_dice
    sols, fields, dices, diffs = [], [], [], []
    elastic = elastic_mask(anat.labels, scene.materials)
    chosen = None
    for k, h in enumerate(levels):
        sols.append(solve_level(scene, anat, h, target_labels, load))
        fields.append(sample_solution(sols[-1], anat.grid))
        dices.append(mesh_label_dice(sols[-1].mesh, anat.labels, anat.grid, tet_index=fields[-1].tet_index))
        if progress is not None:
            progress.set_postfix_str(f"level {h:g} vox: {3 * sols[-1].mesh.n_nodes} dof")
        if k == 0:
            continue
        diffs.append(field_difference(fields[k - 1], fields[k], anat.labels, elastic, anat.labels_table))
        if k > 1:
            fields[k - 1] = None  # the coarsest stays for the box sensitivity
        chosen = _first_eligible(diffs, local[: k + 1], coarse, dices, tol, floor, F)
        if chosen is not None:
            break
    last = len(sols) - 1
    chosen = last if chosen is None else chosen
    for j in range(last + 1):
        est = level_estimates(diffs, local[: last + 1], j, coarse, F)
        entry = {"fine_voxels": levels[j], "n_dof": 3 * sols[j].mesh.n_nodes,
                 "local_refinement": local[j], "estimate_mm": est["estimate_mm"],
                 "region_estimates_mm": est["regions"], "kind": est["kind"],
                 "organ_dice": dices[j], "dice_ok": organ_dice_ok(dices[j], floor)}
        if j < len(diffs):
            entry["difference_to_next"] = diffs[j]
        report["levels"].append(entry)
    _summarize(report, levels, chosen, tol)
    return LevelSelection(sols[chosen], report, levels[0], fields[0])


def _summarize(report: dict, levels: list[float], chosen: int, tol: float) -> None:
    """The chosen level's figures and, if it misses the tolerance, a warning (in place)."""
    ch = report["levels"][chosen]
    est = ch["estimate_mm"]
    report.update(chosen_fine_voxels=levels[chosen], estimate_mm=est, met=bool(est is not None and est <= tol),
                  estimate_region=max(ch["region_estimates_mm"], key=ch["region_estimates_mm"].get),
                  kind=ch["kind"])
    report["kind_worst"] = ch["kind"][report["estimate_region"]]
    if not report["met"]:
        report["warning"] = (f"no mesh level meets the discretization tolerance {tol} mm; shipped "
                             f"{levels[chosen]:g} voxels with an estimated error of {est:.3g} mm "
                             f"({report['estimate_region']}: {report['kind_worst']})")
