"""One case end to end: scene -> anatomy -> mesh -> FEM -> truth fields -> images -> bundle.

``build_case(scene, out_dir)`` writes ``out_dir/<suite>/<case_id>.h5`` and returns its
path. The mesh level is chosen by the discretization estimate: the scene lists fine
sizes (voxels) from coarse to fine (a size below one voxel refines only near the prostate,
solver/mesh.py). Levels are solved coarse to fine; after each solve every solved level gets a
per-region estimate of its mean error (domain, prostate, bladder, rectum; ``level_estimates``):
Richardson from its difference with the next level, with the rate observed from the two
differences around it clamped to [1, 2] (a difference x2 when no rate is observed), or, for the
finest solved level, the last difference extrapolated the same way. A local (prostate-only)
level speaks only for the prostate; other regions keep the extrapolation of the last uniform
pair. The coarsest level whose worst region estimate is within ``scene.discretization_tol_mm``
and whose mesh materials agree with the voxel labels (organ Dice >= ``mesh.min_organ_dice``)
is shipped; if none does, the finest is shipped and ``stats["warnings"]`` says so. The report
records every level's region estimates and the kind of each.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, labels as L
from .anatomy import AnatomyVolume, acquisition_noise, build_anatomy
from .bundle import CaseBundle, write_bundle
from .grid import Grid
from .imaging import warp_image, warp_labels
from .loads import BoundaryConditions, boundary_conditions
from .mesh import PelvisMesh, build_mesh, mesh_label_dice

log = logging.getLogger(__name__)

SCORED_REGIONS = ("prostate", "bladder", "rectum")
LINEAR_STRAIN_LIMIT = 0.15   # linear elasticity is honest up to about 10-15 % strain (volume p99 tested)
MIN_RATE = 1.0               # staircase geometry: first order; used when no rate can be observed
MAX_RATE = 2.0               # P1 in L2 at best: observed rates are clamped to [MIN_RATE, MAX_RATE]


@dataclass
class Solution:
    mesh: PelvisMesh
    bc: BoundaryConditions
    u: np.ndarray                 # (N,3) mm
    solve: dict
    timings: dict = field(default_factory=dict)


def lame_per_element(mesh: PelvisMesh, materials: dict) -> tuple[np.ndarray, np.ndarray]:
    from .fem import lame_parameters
    ids = np.unique(mesh.material)
    pos = np.searchsorted(ids, mesh.material)  # one lookup per material, not per element
    E = np.array([materials[int(m)].E_kPa for m in ids])[pos]
    nu = np.array([materials[int(m)].nu for m in ids])[pos]
    return lame_parameters(E, nu)


def solve_level(scene, anat: AnatomyVolume, fine_voxels: float, target_labels=None, load=None,
                target_surfaces=None) -> Solution:
    """Mesh at one fine size, assemble, apply the (scaled) load, solve."""
    from .fem import assemble_elasticity, solve_elasticity

    t = {}
    t0 = time.perf_counter()
    mesh = build_mesh(anat.labels, anat.grid, scene.materials, scene.mesh, fine_voxels)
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


def sample_solution(sol: Solution, grid: Grid, labels: np.ndarray | None = None):
    """P1 field at the voxel centres (Z,Y,X,3) and the inside mask (and, given labels, the mesh Dice)."""
    from .raster import interpolate_p1, locate_voxels
    ti, bary = locate_voxels(sol.mesh.nodes, sol.mesh.tets, grid)
    out = (interpolate_p1(ti, bary, sol.mesh.tets, sol.u), ti >= 0)
    if labels is None:
        return out
    return out, mesh_label_dice(sol.mesh, labels, grid, tet_index=ti)


def _organ_dice_ok(dice: dict, floor: float) -> bool:
    return all((dice.get(o) or 0.0) >= floor for o in SCORED_REGIONS if o in dice)


def field_difference(a: np.ndarray, a_in: np.ndarray, b: np.ndarray, b_in: np.ndarray,
                     labels: np.ndarray) -> dict:
    """Per-region mean / p95 / max of |a - b| on voxels inside both meshes."""
    both = a_in & b_in
    d = np.linalg.norm(a - b, axis=-1)
    out = {}
    regions = {"domain": both}
    name_to_id = {v: k for k, v in L.PELVIS_LABELS.items()}
    for r in SCORED_REGIONS:
        regions[r] = both & (labels == name_to_id[r])
    for r, m in regions.items():
        if m.any():
            x = d[m]
            out[r] = {"mean": float(x.mean()), "p95": float(np.percentile(x, 95)), "max": float(x.max())}
    out["criterion_mm"] = max(v["mean"] for k, v in out.items() if isinstance(v, dict))
    return out


def observed_rate(d_coarse: float | None, d_fine: float) -> tuple[float, float | None]:
    """Convergence rate from two successive differences, clamped to [MIN_RATE, MAX_RATE].

    Returns (rate used, rate observed or None). Without a usable pair the rate is MIN_RATE,
    the pessimistic end (first order, as a staircase geometry gives).
    """
    if d_coarse is None or not (d_coarse > 0 and d_fine > 0):
        return MIN_RATE, None
    obs = float(np.log2(d_coarse / d_fine))
    return float(np.clip(obs, MIN_RATE, MAX_RATE)), obs


def level_estimates(diffs: list[dict], local: list[bool], k: int) -> dict:
    """Estimated error of level k per scored region, from the differences between levels.

    ``diffs[j]`` is ``field_difference`` of levels j and j+1; ``local[j]`` says level j is a
    sub-voxel level refined only near the prostate. With the rate p (observed from the two
    differences around level k, clamped to [1, 2]; 1 with one difference):
    - a level with a finer solve: e_k = d_k 2^p / (2^p - 1)  ("richardson"; "difference x2" at p = 1
      without a rate), since e_k = d_k + e_k+1 and e_k+1 = e_k / 2^p;
    - the finest solved level: e_k = d_k-1 / (2^p - 1)  ("extrapolated").
    A comparison with a local (prostate-only) level speaks only for the prostate; the other regions
    take the extrapolation of the last comparison of two non-local levels.
    """
    regions = ("domain",) + SCORED_REGIONS
    out = {"regions": {}, "kind": {}}
    for r in regions:
        def d(j):
            return diffs[j][r]["mean"] if 0 <= j < len(diffs) and r in diffs[j] else None
        # comparisons that speak for region r: j where level j+1 refines where r is
        ok = [j for j in range(len(diffs)) if r == "prostate" or not local[j + 1]]
        if k in ok and d(k) is not None:
            prev = d(k - 1) if (k - 1) in ok else None
            p, obs = observed_rate(prev, d(k))
            e = d(k) * 2.0 ** p / (2.0 ** p - 1.0)
            kind = f"richardson (rate {p:.2f}, observed {obs:.2f})" if obs is not None else "difference x2 (rate 1)"
            if obs is not None and obs < 0:  # differences grow: no rate to trust, take the larger one x2
                e, kind = 2.0 * max(prev, d(k)), f"not converging (observed rate {obs:.2f}): larger difference x2"
        else:
            below = [j for j in ok if j < k and d(j) is not None]
            if not below:
                continue
            j = below[-1]
            prev = d(j - 1) if (j - 1) in ok else None
            p, obs = observed_rate(prev, d(j))
            # extrapolate level j+1's error, then carry it to k (levels j+1..k did not refine region r)
            e = d(j) / (2.0 ** p - 1.0)
            kind = (f"extrapolated from levels {j}-{j + 1} (0-based; rate {p:.2f}" +
                    (f", observed {obs:.2f})" if obs is not None else ", assumed)"))
            if obs is not None and obs < 0:
                e, kind = 2.0 * max(prev, d(j)), f"not converging (observed rate {obs:.2f}): larger difference x2"
        out["regions"][r] = float(e)
        out["kind"][r] = kind
    if out["regions"]:
        worst = max(out["regions"], key=out["regions"].get)
        out["estimate_mm"] = out["regions"][worst]
        out["worst_region"] = worst
    else:
        out["estimate_mm"] = None
    return out


def solve_with_level_selection(scene, anat: AnatomyVolume, target_labels=None, load=None,
                               progress=None) -> tuple[Solution, dict]:
    """Solve levels coarse to fine until one is eligible (estimate <= tol, organ Dice ok); ship the coarsest."""
    levels = list(scene.mesh.levels)
    tol = scene.discretization_tol_mm
    report = {"tolerance_mm": tol, "levels": [],
              "criterion": "max over domain/prostate/bladder/rectum of the estimated mean |u_k - u| (mm)"}
    if not scene.mesh.select_level or len(levels) == 1:
        sol = solve_level(scene, anat, levels[0], target_labels, load)
        report["levels"].append({"fine_voxels": levels[0], "n_dof": 3 * sol.mesh.n_nodes, "estimate_mm": None})
        report.update(chosen_fine_voxels=levels[0], estimate_mm=None, met=None, kind=None,
                      warning="no discretization estimate (a single mesh level)")
        return sol, report
    local = [h < 1.0 and scene.mesh.subvoxel_margin_mm is not None for h in levels]
    floor = scene.mesh.min_organ_dice
    sols, fields, dices, diffs = [], [], [], []
    chosen = None
    for k, h in enumerate(levels):
        sols.append(solve_level(scene, anat, h, target_labels, load))
        f, dice = sample_solution(sols[-1], anat.grid, anat.labels)
        fields.append(f)
        dices.append(dice)
        if progress is not None:
            progress.set_postfix_str(f"level {h:g} vox: {3 * sols[-1].mesh.n_nodes} dof")
        if k == 0:
            continue
        diffs.append(field_difference(*fields[k - 1], *fields[k], anat.labels))
        fields[k - 1] = None
        # coarsest eligible level among those solved (the finest one by extrapolation)
        for j in range(k + 1):
            est = level_estimates(diffs, local[: k + 1], j)
            ok = _organ_dice_ok(dices[j], floor)
            if est["estimate_mm"] is not None and est["estimate_mm"] <= tol and ok:
                chosen = j
                break
        if chosen is not None:
            break
    last = len(sols) - 1
    for j in range(last + 1):
        est = level_estimates(diffs, local[: last + 1], j)
        entry = {"fine_voxels": levels[j], "n_dof": 3 * sols[j].mesh.n_nodes if sols[j] is not None else None,
                 "local_refinement": local[j], "estimate_mm": est["estimate_mm"],
                 "region_estimates_mm": est["regions"], "kind": est["kind"],
                 "organ_dice": dices[j], "dice_ok": _organ_dice_ok(dices[j], floor)}
        if j < len(diffs):
            entry["difference_to_next"] = diffs[j]
        report["levels"].append(entry)
        if j < last and (chosen is None or j != chosen):
            sols[j] = None
    if chosen is None:
        chosen = last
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
    return sols[chosen], report


def element_strain(nodes: np.ndarray, tets: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Max |principal strain| of the linearised strain per element (M,)."""
    p = nodes[tets]
    D0 = np.transpose(p[:, 1:] - p[:, :1], (0, 2, 1))      # columns x_a - x_0
    q = u[tets]
    Du = np.transpose(q[:, 1:] - q[:, :1], (0, 2, 1))
    G = Du @ np.linalg.inv(D0)                                # grad u
    eps = 0.5 * (G + np.transpose(G, (0, 2, 1)))
    return np.abs(np.linalg.eigvalsh(eps)).max(axis=1)


def volume_percentile(values: np.ndarray, nodes: np.ndarray, tets: np.ndarray, q: float = 0.99) -> float:
    """Volume-weighted ``q`` quantile of a per-element quantity."""
    vol = np.abs(np.linalg.det(nodes[tets[:, 1:]] - nodes[tets[:, :1]])) / 6.0
    order = np.argsort(values)
    cum = np.cumsum(vol[order]) / vol.sum()
    return float(values[order][min(np.searchsorted(cum, q), values.size - 1)])


def case_stats(sol: Solution, anat: AnatomyVolume, dice: dict, level_report: dict, materials: dict) -> dict:
    from .fem import locking_warning, mesh_quality, min_jacobian
    mesh = sol.mesh
    q = mesh_quality(mesh.nodes, mesh.tets)
    detj = min_jacobian(mesh.nodes, mesh.tets, sol.u)
    strain = element_strain(mesh.nodes, mesh.tets, sol.u)
    umag = np.linalg.norm(sol.u, axis=1)
    on_prost = mesh.sets.get("prostate", np.zeros(0, int))
    warnings = []
    folded = bool((detj <= 0).any())
    if folded:
        warnings.append(f"the load folds the mesh: {int((detj <= 0).sum())} elements with det(I+grad u) <= 0")
    vol = np.abs(np.linalg.det(mesh.nodes[mesh.tets[:, 1:]] - mesh.nodes[mesh.tets[:, :1]])) / 6.0
    p99 = volume_percentile(strain, mesh.nodes, mesh.tets, 0.99)
    frac_over = float(vol[strain > LINEAR_STRAIN_LIMIT].sum() / vol.sum())
    linear_ok = p99 <= LINEAR_STRAIN_LIMIT
    if not linear_ok:
        warnings.append(f"principal strain above {LINEAR_STRAIN_LIMIT} in {100 * frac_over:.1f}% of the volume "
                        f"(volume p99 {p99:.3f}, max {strain.max():.3f}): linear elasticity is not honest there")
    if level_report.get("warning"):
        warnings.append(level_report["warning"])
    lw = locking_warning([float(materials[int(m)].nu) for m in np.unique(mesh.material)])
    return {
        "dof": int(3 * mesh.n_nodes),
        "n_nodes": mesh.n_nodes, "n_tets": mesh.n_tets,
        "iterations": int(sol.solve["iterations"]), "residual": float(sol.solve["relative_residual"]),
        "solve": sol.solve,
        "mesh": mesh.info, "mesh_quality": q, "mesh_label_dice": dice,
        "min_det_jacobian": float(detj.min()), "folding": folded,
        "max_principal_strain": float(strain.max()), "p99_principal_strain": p99,
        "strain_over_limit_volume_fraction": frac_over, "strain_limit": LINEAR_STRAIN_LIMIT,
        "linear_regime": bool(linear_ok),
        "max_displacement_mm": float(umag.max()),
        "prostate_max_displacement_mm": float(umag[on_prost].max()) if on_prost.size else None,
        "prostate_mean_displacement_mm": float(umag[on_prost].mean()) if on_prost.size else None,
        "discretization": level_report,
        "estimated_discretization_error_mm": level_report.get("estimate_mm"),
        "loads": sol.bc.info,
        "anatomy": anat.params,
        "warnings": warnings + ([lw] if lw else []),
    }


def validity_mask(meshed: np.ndarray, labels: np.ndarray, materials: dict) -> np.ndarray:
    """Voxels where the truth is a mechanical solution: meshed and labelled with an elastic material.

    Bone interior (rigid), lumen contents and outside-mesh voxels carry a documented extension of
    the field (zero, or the P1 field through a soft lumen fill) and are never scored.
    """
    elastic = [lid for lid, m in materials.items() if m.role == "elastic"]
    return np.asarray(meshed, bool) & np.isin(labels, elastic)


def simulate(scene, progress: bool = True):
    """Everything but the bundle: returns (scene_dict, CaseBundle-ready dict, stats)."""
    from tqdm import tqdm

    from .scoring import CaseTruth, truth_self_score
    from .truth import truth_fields

    stages = ["anatomy", "mesh+solve", "truth fields", "images", "self-score"]
    timings: dict[str, float] = {}
    bar = tqdm(total=len(stages), desc=scene.case_id, disable=not progress, unit="stage", leave=True)
    t_all = time.perf_counter()

    def stage(name):
        bar.set_postfix_str(name)

    stage("anatomy")
    t0 = time.perf_counter()
    anat = build_anatomy(scene)
    grid = anat.grid
    if scene.anatomy.kind == "imported":
        from .scene import GridSpec
        scene = scene.model_copy(update={"grid": GridSpec.from_grid(grid)})
    timings["anatomy"] = time.perf_counter() - t0
    bar.update()

    stage("mesh+solve")
    t0 = time.perf_counter()
    sol, level_report = solve_with_level_selection(scene, anat, progress=bar)
    # model switch (solver/modelswitch.py): neo-Hookean where the linear strain is not small; refuses folds
    from .modelswitch import apply_model
    sol, model_stats = apply_model(sol, *lame_per_element(sol.mesh, scene.materials), scene.solver_settings())
    timings["mesh_and_solve"] = time.perf_counter() - t0
    timings["chosen_level"] = sol.timings
    bar.update()

    stage("truth fields")
    t0 = time.perf_counter()
    zero_mask = np.isin(anat.labels, [lid for lid, m in scene.materials.items() if m.role in ("rigid", "outside")])
    tf = truth_fields(sol.mesh.nodes, sol.mesh.tets, sol.u, grid, zero_mask=zero_mask)
    timings["truth_fields"] = time.perf_counter() - t0
    bar.update()

    stage("images")
    t0 = time.perf_counter()
    rng = np.random.default_rng([int(scene.seed), 4242])
    im = scene.image
    ref_img = (anat.image + acquisition_noise(grid.shape, grid, im.noise_hu, im.noise_corr_mm, rng)).astype(np.float32)
    def_img = (warp_image(anat.image, tf.inverse, grid)
               + acquisition_noise(grid.shape, grid, im.noise_hu, im.noise_corr_mm, rng)).astype(np.float32)
    def_lab = warp_labels(anat.labels, tf.inverse, grid)
    timings["images"] = time.perf_counter() - t0
    bar.update()

    stage("self-score")
    t0 = time.perf_counter()
    fwd32 = tf.forward.astype(np.float32)
    inv32 = tf.inverse.astype(np.float32)
    valid = validity_mask(tf.meshed_ref, anat.labels, scene.materials)
    truth = CaseTruth(grid=grid, forward=fwd32, inverse=inv32, valid=valid,
                      reference_labels=anat.labels.astype(np.uint8), deformed_labels=def_lab.astype(np.uint8),
                      labels_table=dict(anat.labels_table))
    self_score = truth_self_score(truth)
    timings["self_score"] = time.perf_counter() - t0
    dice = mesh_label_dice(sol.mesh, anat.labels, grid, tet_index=tf.tet_index_ref)  # no third location
    bar.update()
    bar.close()

    stats = case_stats(sol, anat, dice, level_report, scene.materials)
    stats.update(model_stats)
    if model_stats["model"] != "linear":  # the strain warning is about the linear model, which was replaced
        stats["warnings"] = [w for w in stats["warnings"] if "linear elasticity is not honest" not in w]
    stats["truth_self_score"] = self_score
    stats["truth_field_timings"] = tf.timings
    timings["total"] = time.perf_counter() - t_all
    stats["timings"] = timings
    mat_table = {str(k): {"name": m.name, "E_kPa": m.E_kPa, "nu": m.nu}
                 for k, m in scene.materials.items() if k in set(int(v) for v in np.unique(sol.mesh.material))}
    case = CaseBundle(
        case_id=scene.case_id, suite=scene.suite, grid=grid, labels_table=dict(anat.labels_table),
        reference_image=ref_img, reference_labels=anat.labels.astype(np.uint8),
        deformed_image=def_img, deformed_labels=def_lab.astype(np.uint8),
        forward=fwd32, inverse=inv32, valid=valid, scene=scene.resolved(), stats=stats,
        solver_version=__version__, mesh_nodes=sol.mesh.nodes, mesh_tets=sol.mesh.tets,
        mesh_material=sol.mesh.material, mesh_displacement=sol.u,
        mesh_constrained=sol.bc.fixed_nodes, mesh_loaded=sol.bc.loaded_nodes, material_table=mat_table,
        mesh_model=model_stats["model"])
    return case, sol, anat


def bundle_path(out_dir: str | Path, scene) -> Path:
    return Path(out_dir) / scene.suite / f"{scene.case_id}.h5"


def build_case(scene, out_dir: str | Path, progress: bool = True) -> Path:
    """Build one case and write its bundle to ``out_dir/<suite>/<case_id>.h5``."""
    case, _, _ = simulate(scene, progress=progress)
    path = write_bundle(bundle_path(out_dir, scene), case)
    log.info("wrote %s (%.1f s, %d dof, self-score domain mean %.3g mm)", path, case.stats["timings"]["total"],
             case.stats["dof"], case.stats["truth_self_score"].get("domain", {}).get("mean", float("nan")))
    return path


def summary(path: Path, stats: dict) -> dict:
    return {"path": str(path), "dof": stats["dof"], "iterations": stats["iterations"],
            "residual": stats["residual"], "time_s": stats["timings"]["total"],
            "estimated_discretization_error_mm": stats["estimated_discretization_error_mm"],
            "discretization_estimate": {k: stats["discretization"].get(k) for k in
                                        ("estimate_region", "kind_worst", "chosen_fine_voxels", "met")},
            "min_det_jacobian": stats["min_det_jacobian"], "max_principal_strain": stats["max_principal_strain"],
            "truth_self_score_domain": stats["truth_self_score"].get("domain"), "warnings": stats["warnings"]}


def build_command(args) -> int:
    """``physreg build SCENE.yaml --out DIR [--json]``."""
    import sys

    from .scene import Scene, SceneError
    try:
        scene = Scene.load(args.scene)
    except SceneError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    case, _, _ = simulate(scene, progress=True)
    path = write_bundle(bundle_path(args.out, scene), case)
    out = {"case_id": scene.case_id, "suite": scene.suite, **summary(path, case.stats)}
    if getattr(args, "json", False):
        import json
        sys.stdout.write(json.dumps(out, sort_keys=True, default=str) + "\n")
    else:
        print(f"{scene.case_id}: {path} ({out['time_s']:.1f} s, {out['dof']} dof, "
              f"est. discretization error {out['estimated_discretization_error_mm']})")
        for w in out["warnings"]:
            print(f"warning: {w}")
    return 0
