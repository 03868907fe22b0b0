"""Cost of the neo-Hookean model against the linear one on the same case, side by side in one run.

    python -m benchmarks.nonlinear_cost [--case pelvis-quick-s0-ladder-x4] [--fine-voxels 1.0]
                                        [--out results/nonlinear_cost.json]

Two views of one pelvis case (a scene of a named suite):
1. ``case_end_to_end``: the whole case build (solver.pipeline.simulate: anatomy, linear level
   selection, model switch, truth fields, images, self-score) with the switch and with the linear
   field kept, run one after the other; ``ratio`` is the first over the second.
2. The solve stage on one mesh level (the suite's finest by default); both share the anatomy and
   the mesh, and each is timed from the mesh:
- linear: mesh + assembly + boundary data + AMG-CG solve + truth fields (forward + exact inverse);
- neo-Hookean: the same, then Newton with load stepping from the linear solution, then the truth
  fields of the neo-Hookean field.
The ratio is neo-Hookean / linear end to end. Also reported: load steps, Newton and CG iterations,
AMG setups and reuses, min det F and inverted elements of both fields, prostate mean |u| of both,
and the Newton run without AMG reuse (a fresh hierarchy per Newton step) for comparison.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _field_figures(mesh, u) -> dict:
    from solver.meshcheck import min_jacobian
    J = min_jacobian(mesh.nodes, mesh.tets, u)
    prost = mesh.sets["prostate"]
    return {"min_det_F": float(J.min()), "n_inverted": int((J <= 0).sum()),
            "prostate_mean_u_mm": float(np.linalg.norm(u[prost], axis=1).mean()),
            "max_u_mm": float(np.linalg.norm(u, axis=1).max())}


def case_end_to_end(scene) -> dict:
    """``solver.pipeline.simulate`` (anatomy, level selection, model, truth fields, images, self-score)
    twice: with the model switch (neo-Hookean here) and with the linear field kept as it is (the
    switch bypassed, for timing only: a folded linear field is never written)."""
    from solver import modelswitch, pipeline

    out = {}
    real = modelswitch.apply_model
    for mode in ("linear", "auto"):
        if mode == "linear":
            modelswitch.apply_model = lambda sol, *a, **k: (sol, {"model": "linear", "model_reason": "forced (benchmark)"})
        try:
            t = time.perf_counter()
            case, sol, _ = pipeline.simulate(scene, progress=False)
            out[mode] = {"time_s": time.perf_counter() - t, "model": case.stats["model"],
                         "timings": case.stats["timings"], **_field_figures(sol.mesh, sol.u)}
        finally:
            modelswitch.apply_model = real
    out["ratio"] = out["auto"]["time_s"] / out["linear"]["time_s"]
    return out


def run(case_id: str, fine_voxels: float | None) -> dict:
    from solver.anatomy import build_anatomy
    from solver.hyperelastic import NeoHookean
    from solver.newton import NewtonSettings, solve_neo_hookean
    from solver.pipeline import lame_per_element, solve_level
    from solver.suites import suite_scenes
    from solver.truth import truth_fields

    suite = case_id.rsplit("-s", 1)[0]
    scene = next(s for s in suite_scenes(suite) if s.case_id == case_id)
    h = fine_voxels if fine_voxels is not None else scene.mesh.levels[-1]
    anat = build_anatomy(scene)
    t0 = time.perf_counter()
    sol = solve_level(scene, anat, h)
    t_solve = time.perf_counter() - t0
    t = time.perf_counter()
    truth_fields(sol.mesh.nodes, sol.mesh.tets, sol.u, anat.grid)
    t_truth_lin = time.perf_counter() - t
    lam, mu = lame_per_element(sol.mesh, scene.materials)
    dofs, vals = sol.bc.fixed_dofs()
    runs = {}
    for reuse in (True, False):
        s = NewtonSettings(linear=scene.solver_settings(), reuse_amg=reuse)
        t = time.perf_counter()
        nh = NeoHookean(sol.mesh.nodes, sol.mesh.tets, lam, mu)
        u, info = solve_neo_hookean(nh, dofs, vals, sol.u, settings=s)
        runs[reuse] = (u, info, time.perf_counter() - t)
    u, info, t_newton = runs[True]
    t = time.perf_counter()
    truth_fields(sol.mesh.nodes, sol.mesh.tets, u, anat.grid)
    t_truth_nh = time.perf_counter() - t
    linear_total = t_solve + t_truth_lin
    nh_total = t_solve + t_newton + t_truth_nh
    steps = [{k: r[k] for k in ("t", "dt", "newton_iterations", "residuals", "line_search")} for r in info["steps"]]
    return {
        "case_id": case_id, "fine_voxels": h, "dof": int(3 * sol.mesh.n_nodes), "n_free": info["n_free"],
        "n_tets": int(sol.mesh.n_tets),
        "linear": {"time_s": {"mesh_assemble_bc_solve": t_solve, "stages": sol.timings, "truth_fields": t_truth_lin,
                              "end_to_end": linear_total},
                   "cg_iterations": int(sol.solve["iterations"]), **_field_figures(sol.mesh, sol.u)},
        "neo_hookean": {"time_s": {"newton": t_newton, "newton_stages": info["times"], "truth_fields": t_truth_nh,
                                   "end_to_end": nh_total},
                        "load_steps": info["load_steps"], "failed_steps": info["failed_steps"],
                        "newton_iterations": info["newton_iterations"], "cg_iterations": info["cg_iterations"],
                        "amg_setups": info["amg_setups"], "amg_reuses": info["amg_reuses"], "steps": steps,
                        "relative_residual": info["relative_residual"], **_field_figures(sol.mesh, u)},
        "neo_hookean_without_amg_reuse": {"newton_s": runs[False][2], "cg_iterations": runs[False][1]["cg_iterations"],
                                          "amg_setups": runs[False][1]["amg_setups"]},
        "ratio_end_to_end": nh_total / linear_total,
        "case_end_to_end": case_end_to_end(scene),
        "target_ratio_max": 3.0,
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="pelvis-quick-s0-ladder-x4")
    ap.add_argument("--fine-voxels", type=float, default=None)
    ap.add_argument("--out", default="results/nonlinear_cost.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    res = run(args.case, args.fine_voxels)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2, sort_keys=True, default=float))
    print(json.dumps({k: res[k] for k in ("case_id", "dof", "ratio_end_to_end")}
                     | {"case_ratio": res["case_end_to_end"]["ratio"]}
                     | {m: {k: v for k, v in res[m].items() if k not in ("steps", "time_s")} | {"end_to_end_s": res[m]["time_s"]["end_to_end"]}
                        for m in ("linear", "neo_hookean")}, indent=1, default=float))
    return res


if __name__ == "__main__":
    main()
