"""Physics experiments on pelvis cases, called by ``physreg verify``.

- ``verification_experiment``: the paper's section 3.1 done synthetically. A "day 2"
  anatomy is simulated from the smooth parametric bladder and rectum change (the default
  surface load x2, so the prostate moves several mm; its strain is reported) on a finer mesh; the day-1
  anatomy is then rebuilt with Dirichlet data on the bladder and rectum surfaces only,
  matched (closest point) to the day-2 bladder and rectum surfaces, and the prostate surface
  distance to day 2 is reported before and after, beside the paper's 0.44 -> 0.17 cm.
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
from solver.loads import ORGANS, dense_surface_points
from solver.scene import GridSpec, MeshSettings, Scene, SurfaceLoad

log = logging.getLogger(__name__)

PAPER_BEFORE_CM = (0.44, 0.24)  # mean, std of the prostate surface distance (Lee et al. 2008, 3.1)
PAPER_AFTER_CM = (0.17, 0.08)
REQUIRED_REDUCTION = 0.40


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


def verification_experiment(quick: bool = True, seed: int = 0, load_scale: float = 2.0,
                            match_lumens: bool = True) -> dict:
    """Paper 3.1: day 2 from the default smooth parametric load x ``load_scale`` on a finer mesh,
    rebuilt from day 1 with Dirichlet data matched to the day-2 bladder and rectum surfaces.

    The whole region of interest at 2 mm (the pelvis-v1 grid, bladder dome included) in both modes;
    quick simulates day 2 at 2 mm and rebuilds at 4 mm, full at 2 mm + 1 mm near the prostate and 2 mm.
    """
    from solver.casestats import element_strain, volume_percentile
    from solver.fem import min_jacobian
    from solver.levels import solve_level

    t0 = time.perf_counter()
    # closest-point matching needs voxels well below the motion: 2 mm in both modes
    grid_spec = _grid(False)
    coarse = 8
    load = SurfaceLoad(scale=load_scale)
    scene = Scene(case_id="verification", suite="verify", grid=grid_spec,
                  anatomy={"kind": "synthetic", "seed": seed}, load=load,
                  mesh=MeshSettings(coarse_voxels=coarse, levels=[1.0], select_level=False))
    anat = build_anatomy(scene)
    grid = anat.grid
    # day 2: parametric bladder filling and rectal distension on a finer mesh
    day2_fine, rebuild_fine = (1.0, 2.0) if quick else (0.5, 1.0)
    day2 = solve_level(scene, anat, day2_fine)
    roi = day2.mesh.tets[day2.mesh.in_roi]  # the image ROI, not the mechanical box's padding
    strain = element_strain(day2.mesh.nodes, roi, day2.u)
    day2_strain = {"p99": volume_percentile(strain, day2.mesh.nodes, roi, 0.99),
                   "max": float(strain.max()),
                   "min_det_jacobian": float(min_jacobian(day2.mesh.nodes, day2.mesh.tets, day2.u).min())}
    # day-2 "segmentation": the bladder and rectum surface meshes of day 2 (day-1 surfaces
    # carried by the day-2 motion, 4 x 4 points per voxel face), as the paper matched
    # surface meshes extracted from segmented CT
    surfaces = {}
    for organ, (wall, lumen) in ORGANS.items():
        pairs = [(f"{organ}_outer", np.isin(anat.labels, (wall, lumen)))]
        if match_lumens:
            pairs.append((f"{organ}_lumen", anat.labels == lumen))
        for key, region in pairs:
            surfaces[key] = _displace_points(day2, dense_surface_points(region, grid))
    # rebuild from day 1 with Dirichlet data on the bladder and rectum surfaces only
    rebuilt = solve_level(scene, anat, rebuild_fine, load=SurfaceLoad(), target_surfaces=surfaces)
    # prostate surface: day-1 surface points, their exact day-2 positions, and the rebuilt ones
    # (day-2 surface sampled 8 x 8 per voxel face, so its sampling floor is ~0.05 voxel)
    prost = anat.labels == L.PROSTATE
    pts = dense_surface_points(prost, grid, sub=2)
    true2 = _displace_points(day2, pts)
    tree = cKDTree(_displace_points(day2, dense_surface_points(prost, grid, sub=8)))
    before = tree.query(pts)[0]
    after = tree.query(_displace_points(rebuilt, pts))[0]
    b, a = _dist_stats(before), _dist_stats(after)
    reduction = 1.0 - a["mean_mm"] / b["mean_mm"] if b["mean_mm"] > 0 else 0.0
    res = {
        "name": "paper 3.1 verification (synthetic day 2)",
        "quick": quick, "voxel_mm": float(grid.spacing[0]),
        "day2_dof": 3 * day2.mesh.n_nodes, "rebuilt_dof": 3 * rebuilt.mesh.n_nodes,
        "day2_h_mm": day2_fine * float(grid.spacing[0]), "rebuilt_h_mm": rebuild_fine * float(grid.spacing[0]),
        "load": load.model_dump(), "day2_strain": day2_strain,
        "day2_folded": bool(day2_strain["min_det_jacobian"] <= 0),
        "prostate_true_motion_mm": _dist_stats(np.linalg.norm(true2 - pts, axis=1)),
        "before": b, "after": a, "reduction": reduction, "required_reduction": REQUIRED_REDUCTION,
        "paper_cm": {"before": {"mean": PAPER_BEFORE_CM[0], "std": PAPER_BEFORE_CM[1]},
                     "after": {"mean": PAPER_AFTER_CM[0], "std": PAPER_AFTER_CM[1]}},
        "matching": rebuilt.bc.info,
        "passed": bool(reduction >= REQUIRED_REDUCTION),
        "time_s": time.perf_counter() - t0,
    }
    log.info("verification: prostate surface distance %.2f -> %.2f mm (paper 4.4 -> 1.7 mm), %s",
             b["mean_mm"], a["mean_mm"], "passed" if res["passed"] else "FAILED")
    return res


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
