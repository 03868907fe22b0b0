"""Physics experiments on pelvis cases, called by ``physreg verify``.

- ``verification_experiment``: the paper's section 3.1 without the inverse crime. The "day 2"
  anatomy is the same patient redrawn by the anatomy generator at another bladder and rectum
  filling, its prostate placed by a rigid geometric rule (pushed by the rectal wall, turned about
  its apex), not by the FEM; day 1 is simulated with Dirichlet data on the bladder and rectum
  surfaces matched to day 2, and the prostate surface distance to its day-2 position is reported
  before and after, beside the paper's 0.44 -> 0.17 cm.
- ``anatomy_slices``: orthogonal slices of one synthetic pelvis and its prostate contrast.
- ``pelvis_convergence``: field error of a pelvis case against the finest mesh level, as
  a function of DOF and time (the solver's own speed-against-accuracy chart).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from solver import labels as L
from solver.anatomy import build_anatomy
from solver.loads import dense_surface_points
from solver.scene import GridSpec, MatchLoad, MeshSettings, Scene

log = logging.getLogger(__name__)

PAPER_BEFORE_CM = (0.44, 0.24)  # mean, std of the prostate surface distance (Lee et al. 2008, 3.1)
PAPER_AFTER_CM = (0.17, 0.08)
REQUIRED_REDUCTION = 0.50   # issue 6: the distance drops by at least half
REQUIRED_BEFORE_MM = 4.0    # and starts at >= 4 mm (paper: 4.4 mm)


def _grid(quick: bool) -> GridSpec:
    return GridSpec(size=(48, 36, 44), spacing=(4.0,) * 3) if quick else GridSpec(size=(96, 72, 88), spacing=(2.0,) * 3)


def _displace_points(sol, pts: np.ndarray) -> np.ndarray:
    from solver.raster import interpolate_p1, locate_points
    ti, bary = locate_points(sol.mesh.nodes, sol.mesh.tets, pts)
    if (ti < 0).any():
        log.warning("%d of %d points outside the mesh; they do not move", int((ti < 0).sum()), len(pts))
    return pts + interpolate_p1(ti, bary, sol.mesh.tets, sol.u)


def _dist_stats(d: np.ndarray) -> dict:
    return {"mean_mm": float(d.mean()), "std_mm": float(d.std()), "max_mm": float(d.max())}


def _posed(pts: np.ndarray, pose: dict) -> np.ndarray:
    R, t, piv = (np.asarray(pose[k], float) for k in ("R", "t_mm", "pivot_mm"))
    return (pts - piv) @ R.T + piv + t


def _mechanics(sol) -> dict:
    """Folds and strain of a solution: min det F, folded tets, volume p99 principal strain, a warning."""
    from solver.casestats import element_strain, volume_percentile
    from solver.meshcheck import min_jacobian

    detj = min_jacobian(sol.mesh.nodes, sol.mesh.tets, sol.u)
    roi = sol.mesh.tets if sol.mesh.in_roi is None else sol.mesh.tets[sol.mesh.in_roi]  # image ROI, not box padding
    strain = element_strain(sol.mesh.nodes, roi, sol.u)
    folded = int((detj <= 0).sum())
    return {"min_det_jacobian": float(detj.min()), "n_folded": folded,
            "p99_principal_strain": volume_percentile(strain, sol.mesh.nodes, roi, 0.99), "folded": bool(folded),
            "warnings": ([f"the field folds {folded} tets (min det F {float(detj.min()):.3f}): it is no "
                          "evidence"] if folded else [])}


def verification_experiment(quick: bool = True, seed: int = 0, day2: dict | None = None) -> dict:
    """Paper 3.1 without the inverse crime: the day-2 anatomy is the same patient redrawn by the anatomy
    generator at another bladder and rectum filling (``MatchLoad.day2``), its prostate moved by a rigid
    geometric rule (solver.anatomy.organs.day2_pose), never by the FEM. Day 1 is then simulated with the
    bladder and rectum surfaces matched to day 2 (closest point, smoothed; solver.loads), and the
    prostate surface distance to its day-2 position is reported before and after.

    Passed if the distance before is >= 4 mm and drops by >= 50 % (paper: 4.4 -> 1.7 mm). The 2 mm
    pelvis-v1 grid in both modes; the mesh is 4 mm at interfaces (quick) or 2 mm (full); the model is the
    one the builder would choose (solver.modelswitch: neo-Hookean where the linear field folds or strains
    too much), and a folded field fails the check.
    """
    from solver.anatomy import build_day2
    from solver.anatomy.report import prostate_contrast
    from solver.levels import lame_per_element, solve_level
    from solver.matching import day2_load
    from solver.modelswitch import apply_model

    t0 = time.perf_counter()
    load = day2_load(None, day2) if day2 is not None else MatchLoad()
    scene = Scene(case_id="verification", suite="verify", grid=_grid(False),
                  anatomy={"kind": "synthetic", "seed": seed}, load=load, mesh=MeshSettings(coarse_voxels=8, levels=[1.0], select_level=False))
    anat = build_anatomy(scene)
    d2 = build_day2(scene)
    pose = d2.params["day2_prostate_pose"]
    fine = 2.0 if quick else 1.0
    sol = solve_level(scene, anat, fine, target_labels=d2.labels)
    # the model the case needs, as the builder chooses it: a folded linear field is no evidence
    sol, model = apply_model(sol, *lame_per_element(sol.mesh, scene.materials), scene.solver_settings())
    grid = anat.grid
    prost = anat.labels == L.PROSTATE
    pts = dense_surface_points(prost, grid, sub=2)
    # day-2 prostate surface: the day-1 surface under the generator's rigid pose (8 x 8 per face)
    tree = cKDTree(_posed(dense_surface_points(prost, grid, sub=8), pose))
    moved = _displace_points(sol, pts)
    before, after = tree.query(pts)[0], tree.query(moved)[0]
    b, a = _dist_stats(before), _dist_stats(after)
    reduction = 1.0 - a["mean_mm"] / b["mean_mm"] if b["mean_mm"] > 0 else 0.0
    mech = _mechanics(sol)
    res = {
        "name": "paper 3.1 verification (generator day 2, no inverse crime)",
        "quick": quick, "voxel_mm": float(grid.spacing[0]), "h_mm": fine * float(grid.spacing[0]),
        "dof": 3 * sol.mesh.n_nodes, "model": model["model"], "model_reason": model["model_reason"],
        "load": load.model_dump(),
        "day1_filling": scene.anatomy.filling.model_dump(), "day2_prostate_pose": pose,
        "generator_prostate_motion_mm": _dist_stats(np.linalg.norm(_posed(pts, pose) - pts, axis=1)),
        "fem_prostate_motion_mm": _dist_stats(np.linalg.norm(moved - pts, axis=1)),
        "fem_point_error_mm": _dist_stats(np.linalg.norm(moved - _posed(pts, pose), axis=1)),
        "before": b, "after": a, "reduction": reduction,
        "required": {"before_mm": REQUIRED_BEFORE_MM, "reduction": REQUIRED_REDUCTION},
        "paper_cm": {"before": {"mean": PAPER_BEFORE_CM[0], "std": PAPER_BEFORE_CM[1]},
                     "after": {"mean": PAPER_AFTER_CM[0], "std": PAPER_AFTER_CM[1]}},
        **mech,
        "matching": sol.bc.info, "anatomy_contrast": prostate_contrast(anat.labels, anat.image),
        "passed": bool(b["mean_mm"] >= REQUIRED_BEFORE_MM and reduction >= REQUIRED_REDUCTION
                       and not mech["folded"]),
        "time_s": time.perf_counter() - t0,
    }
    log.info("verification: prostate surface distance %.2f -> %.2f mm (paper 4.4 -> 1.7 mm), min det F %.3f, %s",
             b["mean_mm"], a["mean_mm"], res["min_det_jacobian"], "passed" if res["passed"] else "FAILED")
    return res


def anatomy_slices(path: str | Path, seed: int = 0, quick: bool = True) -> dict:
    """Axial / coronal / sagittal PNG of one synthetic pelvis with its acquisition noise, and the
    prostate's contrast against its neighbour voxels (``physreg verify --plot``)."""
    from .anatomy import acquisition_noise
    from .anatomy.report import plot_slices, prostate_contrast

    scene = Scene(case_id="slices", suite="verify", grid=_grid(quick), anatomy={"kind": "synthetic", "seed": seed})
    anat = build_anatomy(scene)
    im = scene.image
    noisy = anat.image + acquisition_noise(anat.grid.shape, anat.grid, im.noise_hu, im.noise_corr_mm,
                                           np.random.default_rng(seed), im.noise_nps, im.noise_cutoff)
    out = plot_slices(anat, path, image=noisy, title=f"synthetic pelvis seed {seed}, {anat.grid.spacing[0]:g} mm "
                      f"voxels, {im.noise_nps} noise {im.noise_hu:g} HU (top: W400/L40; bottom: bone window, contours)")
    return {"plot": str(out), "contrast": prostate_contrast(anat.labels, anat.image)}


def pelvis_convergence(quick: bool = True, plot_path: str | Path | None = None, seed: int = 0) -> dict:
    """Field error of exp1 against the finest level vs DOF and time; passed if it decreases monotonically."""
    from solver.levels import field_difference, sample_solution, solve_level

    levels = [2.0, 1.0, 0.5] if quick else [4.0, 2.0, 1.0]
    scene = Scene(case_id="convergence", suite="verify", grid=_grid(quick), anatomy={"kind": "synthetic", "seed": seed},
                  mesh=MeshSettings(coarse_voxels=4 if quick else 8, levels=levels, subvoxel_margin_mm=None))
    anat = build_anatomy(scene)
    rows, fields = [], []
    for h in levels:
        t = time.perf_counter()
        sol = solve_level(scene, anat, h)
        elapsed = time.perf_counter() - t
        fields.append(sample_solution(sol, anat.grid))
        rows.append({"fine_voxels": h, "h_fine_mm": h * float(min(anat.grid.spacing)), "dof": 3 * sol.mesh.n_nodes,
                     "time_s": elapsed, "iterations": sol.solve["iterations"], "timings": sol.timings})
        del sol
    ref = fields[-1]
    for r, f in zip(rows[:-1], fields[:-1]):
        d = field_difference(f, ref, anat.labels)
        r["error_mm"] = d["domain"]["mean"]
        r["error_prostate_mm"] = d.get("prostate", {}).get("mean")
        r["error_p95_mm"] = d["domain"]["p95"]
    errs = [r["error_mm"] for r in rows[:-1]]
    monotone = all(e1 > e2 for e1, e2 in zip(errs[:-1], errs[1:])) if len(errs) > 1 else bool(errs)
    rate = None
    if len(errs) >= 2 and errs[-1] > 0:
        rate = float(np.log2(errs[-2] / errs[-1]))
    res = {"name": "pelvis convergence under refinement", "quick": quick, "reference": rows[-1], "levels": rows[:-1],
           "observed_rate": rate, "passed": bool(monotone and len(errs) >= 2), "monotone": bool(monotone)}
    if plot_path is not None:
        res["plot"] = str(_plot(rows, plot_path))
    return res


def _plot(rows: list[dict], path: str | Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [r for r in rows if "error_mm" in r]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for a, key, label in ((ax[0], "dof", "degrees of freedom"), (ax[1], "time_s", "mesh + assemble + solve time (s)")):
        a.loglog([r[key] for r in pts], [r["error_mm"] for r in pts], "o-", label="domain mean")
        a.loglog([r[key] for r in pts], [r["error_prostate_mm"] for r in pts], "s--", label="prostate mean")
        for r in pts:
            a.annotate(f"{r['h_fine_mm']:g} mm", (r[key], r["error_mm"]), textcoords="offset points", xytext=(4, 4))
        a.set_xlabel(label)
        a.set_ylabel("field error vs finest level (mm)")
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    fig.suptitle(f"pelvis exp1 convergence (reference: {rows[-1]['dof']} dof)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m solver.experiments convergence --out results/pelvis_convergence.png [--full] [--json]``.

    ``convergence`` writes the solver's speed-against-accuracy chart (field error against DOF and
    against wall time on the pelvis exp1 case); ``verification`` runs the paper's 3.1 experiment.
    Exits 1 if the experiment does not pass.
    """
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(prog="python -m solver.experiments", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convergence", help="pelvis convergence chart (field error vs DOF and time)")
    c.add_argument("--out", default="results/pelvis_convergence.png", help="PNG path")
    v = sub.add_parser("verification", help="paper 3.1 synthetic verification experiment")
    for p in (c, v):
        p.add_argument("--full", action="store_true", help="full resolution (default: quick levels)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if args.cmd == "convergence":
        res = pelvis_convergence(quick=not args.full, plot_path=args.out, seed=args.seed)
        summary = "; ".join(f"{r['h_fine_mm']:g} mm: {r['dof']} dof, {r['time_s']:.1f} s, error {r['error_mm']:.3g} mm"
                            for r in res["levels"])
        text = f"pelvis convergence ({summary}; reference {res['reference']['dof']} dof) -> {res['plot']}"
    else:
        res = verification_experiment(quick=not args.full, seed=args.seed)
        text = (f"prostate surface distance {res['before']['mean_mm']:.2f} -> {res['after']['mean_mm']:.2f} mm "
                f"(paper 4.4 -> 1.7 mm)")
    if args.json:
        sys.stdout.write(json.dumps(res, sort_keys=True, default=float) + "\n")
    else:
        print(("passed: " if res["passed"] else "FAILED: ") + text)
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
