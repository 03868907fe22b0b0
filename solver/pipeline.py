"""One case end to end: scene -> anatomy -> mesh -> FEM -> truth fields -> images -> bundle.

``build_case(scene, out_dir)`` writes ``out_dir/<suite>/<case_id>.h5`` and returns its path;
``simulate(scene)`` does everything but the write and returns a ``SimulatedCase``; its stats
carry ``truth_uncertainty_mm`` per scored region (solver/uncertainty.py). This module
only orchestrates: the mesh level and its discretization estimate come from solver/levels.py,
the case statistics from solver/casestats.py, the truth fields from solver/truth.py.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solver import __version__
from solver.anatomy import AnatomyVolume, acquisition_noise, build_anatomy
from solver.bundle import CaseBundle, write_bundle
from solver.casestats import case_stats
from solver.imaging import warp_image, warp_labels
from solver.levels import Solution, solve_with_level_selection
from solver.mesh import mesh_label_dice
from solver.uncertainty import box_sensitivity, estimate_kind, truth_uncertainty

log = logging.getLogger(__name__)


@dataclass
class SimulatedCase:
    """A simulated case: the bundle to write, the shipped solution and the anatomy it was built on."""
    case: CaseBundle
    solution: Solution
    anatomy: AnatomyVolume


def validity_mask(meshed: np.ndarray, labels: np.ndarray, materials: dict) -> np.ndarray:
    """Voxels where the truth is a mechanical solution: meshed and labelled with an elastic material.

    Bone interior (rigid), lumen contents and outside-mesh voxels carry a documented extension of
    the field (zero, or the P1 field through a soft lumen fill) and are never scored.
    """
    elastic = [lid for lid, m in materials.items() if m.role == "elastic"]
    return np.asarray(meshed, bool) & np.isin(labels, elastic)


def _images(scene, anat: AnatomyVolume, inverse: np.ndarray):
    """(reference image, deformed image, deformed labels), each image with its own acquisition noise."""
    grid, im = anat.grid, scene.image
    rng = np.random.default_rng([int(scene.seed), 4242])
    noise = (im.noise_hu, im.noise_corr_mm, rng, im.noise_nps, im.noise_cutoff)
    ref_img = (anat.image + acquisition_noise(grid.shape, grid, *noise)).astype(np.float32)
    def_img = (warp_image(anat.image, inverse, grid) + acquisition_noise(grid.shape, grid, *noise)).astype(np.float32)
    return ref_img, def_img, warp_labels(anat.labels, inverse, grid).astype(np.uint8)


def _anatomy(scene):
    """(scene, anatomy); an imported anatomy fixes the scene's grid to the imported one."""
    anat = build_anatomy(scene)
    if scene.anatomy.kind == "imported":
        from solver.scene import GridSpec
        scene = scene.model_copy(update={"grid": GridSpec.from_grid(anat.grid)})
    return scene, anat


def simulate(scene, progress: bool = True) -> SimulatedCase:
    """Everything but writing the bundle (anatomy, level selection, truth fields, images, self-score)."""
    from tqdm import tqdm

    from solver.scoring import CaseTruth, truth_self_score
    from solver.truth import truth_fields

    timings: dict = {}
    bar = tqdm(total=6, desc=scene.case_id, disable=not progress, unit="stage", leave=True)
    t_all = time.perf_counter()

    def stage(name, key, fn, *a, **kw):
        bar.set_postfix_str(name)
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        timings[key] = time.perf_counter() - t0
        bar.update()
        return out

    scene, anat = stage("anatomy", "anatomy", _anatomy, scene)
    grid = anat.grid
    from solver.loads import day2_targets

    targets = day2_targets(scene)  # day-2 label map of a surface-matching (match) load, else None
    sel = stage("mesh+solve", "mesh_and_solve", solve_with_level_selection, scene, anat, target_labels=targets,
                progress=bar)
    # model switch (solver/modelswitch.py): neo-Hookean where the linear strain is not small; refuses folds
    from solver.levels import lame_per_element
    from solver.modelswitch import apply_model
    t0 = time.perf_counter()
    sol, model_stats = apply_model(sel.solution, *lame_per_element(sel.solution.mesh, scene.materials),
                                   scene.solver_settings())
    timings["model"] = time.perf_counter() - t0
    timings["chosen_level"] = sol.timings
    box = stage("box sensitivity", "box_sensitivity", box_sensitivity, scene, anat, sel.coarsest_voxels, sel.coarsest,
                target_labels=targets)
    zero_mask = np.isin(anat.labels, [lid for lid, m in scene.materials.items() if m.role in ("rigid", "outside")])
    tf = stage("truth fields", "truth_fields", truth_fields, sol.mesh.nodes, sol.mesh.tets, sol.u, grid,
               zero_mask=zero_mask)
    ref_img, def_img, def_lab = stage("images", "images", _images, scene, anat, tf.inverse)
    fwd32, inv32 = tf.forward.astype(np.float32), tf.inverse.astype(np.float32)
    valid = validity_mask(tf.meshed_ref, anat.labels, scene.materials)
    truth = CaseTruth(grid=grid, forward=fwd32, inverse=inv32, valid=valid,
                      reference_labels=anat.labels.astype(np.uint8), deformed_labels=def_lab,
                      labels_table=dict(anat.labels_table))
    self_score = stage("self-score", "self_score", truth_self_score, truth)
    bar.close()
    dice = mesh_label_dice(sol.mesh, anat.labels, grid, tet_index=tf.tet_index_ref)  # no third location

    stats = _stats(scene, sol, anat, sel, dice, model_stats, self_score, box)
    stats["truth_field_timings"] = tf.timings
    timings["total"] = time.perf_counter() - t_all
    stats["timings"] = timings
    case = _bundle(scene, anat, sol, (ref_img, def_img, def_lab), (fwd32, inv32, valid), stats, model_stats["model"])
    return SimulatedCase(case=case, solution=sol, anatomy=anat)


def _stats(scene, sol, anat, sel, dice, model_stats: dict, self_score: dict, box: dict) -> dict:
    """The case's stats: mesh and strain statistics, the model switch, self-score and truth uncertainty."""
    stats = case_stats(sol, anat, dice, sel.report, scene.materials)
    stats.update(model_stats)
    if model_stats["model"] != "linear":  # the strain warning is about the linear model, which was replaced
        stats["warnings"] = [w for w in stats["warnings"] if "linear elasticity is not honest" not in w]
    stats["truth_self_score"] = self_score
    stats["box_sensitivity"] = box
    stats["truth_uncertainty_mm"], stats["truth_uncertainty_parts_mm"] = truth_uncertainty(
        self_score, sel.report, box, self_score)
    stats["discretization_estimate_kind"] = estimate_kind(sel.report)
    return stats


def _bundle(scene, anat: AnatomyVolume, sol: Solution, images: tuple, fields: tuple, stats: dict, model: str) -> CaseBundle:
    """The case bundle: images, labels and truth (forward, inverse, valid) on the grid, the mesh solution, materials."""
    ref_img, def_img, def_lab = images
    forward, inverse, valid = fields
    used = set(int(v) for v in np.unique(sol.mesh.material))
    mat_table = {str(k): {"name": m.name, "E_kPa": m.E_kPa, "nu": m.nu}
                 for k, m in scene.materials.items() if k in used}
    return CaseBundle(
        case_id=scene.case_id, suite=scene.suite, grid=anat.grid, labels_table=dict(anat.labels_table),
        reference_image=ref_img, reference_labels=anat.labels.astype(np.uint8),
        deformed_image=def_img, deformed_labels=def_lab,
        forward=forward, inverse=inverse, valid=valid, scene=scene.resolved(), stats=stats,
        solver_version=__version__, mesh_nodes=sol.mesh.nodes, mesh_tets=sol.mesh.tets,
        mesh_material=sol.mesh.material, mesh_displacement=sol.u,
        mesh_constrained=sol.bc.fixed_nodes, mesh_loaded=sol.bc.loaded_nodes, material_table=mat_table,
        mesh_model=model)


def bundle_path(out_dir: str | Path, scene) -> Path:
    """Where a scene's bundle lives under ``out_dir``: ``<suite>/<case_id>.h5``."""
    return Path(out_dir) / scene.suite / f"{scene.case_id}.h5"


def build_case(scene, out_dir: str | Path, progress: bool = True) -> Path:
    """Build one case and write its bundle to ``out_dir/<suite>/<case_id>.h5``."""
    case = simulate(scene, progress=progress).case
    path = write_bundle(bundle_path(out_dir, scene), case)
    log.info("wrote %s (%.1f s, %d dof, self-score domain mean %.3g mm)", path, case.stats["timings"]["total"],
             case.stats["dof"], case.stats["truth_self_score"].get("domain", {}).get("mean", float("nan")))
    return path


def summary(path: Path, stats: dict) -> dict:
    """The figures ``physreg build`` prints (or emits as JSON) for one written case."""
    return {"path": str(path), "dof": stats["dof"], "iterations": stats["iterations"],
            "residual": stats["residual"], "time_s": stats["timings"]["total"],
            "estimated_discretization_error_mm": stats["estimated_discretization_error_mm"],
            "discretization_estimate": {k: stats["discretization"].get(k) for k in
                                        ("estimate_region", "kind_worst", "chosen_fine_voxels", "met")},
            "truth_uncertainty_mm": stats.get("truth_uncertainty_mm"),
            "min_det_jacobian": stats["min_det_jacobian"], "max_principal_strain": stats["max_principal_strain"],
            "truth_self_score_domain": stats["truth_self_score"].get("domain"), "warnings": stats["warnings"]}


def build_command(args) -> int:
    """``physreg build SCENE.yaml --out DIR [--json]``."""
    import sys

    from solver.scene import Scene, SceneError
    try:
        scene = Scene.from_file(args.scene)
    except SceneError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    case = simulate(scene, progress=True).case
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
