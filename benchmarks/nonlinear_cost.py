"""Cost of the neo-Hookean model against the linear one on the same case, side by side in one run.

    python -m benchmarks.nonlinear_cost [--case pelvis-quick-c00-ladder-x4] [--fine-voxels 1.0]
                                        [--repeats 2] [--stage-only] [--out results/nonlinear_cost.json]

Two views of one pelvis case (a scene of a named suite), each mode run ``repeats`` times,
alternating, with the minimum wall and CPU (process) time reported; ratios are neo-Hookean over
linear, for wall and CPU time (CPU is the steadier figure on a shared machine):
1. ``solve_stage``, one mesh level (the suite's finest by default), sharing the anatomy:
   linear = mesh + assembly + boundary data + AMG-CG + truth fields (forward + exact inverse);
   neo-Hookean = the same, then Newton with load stepping from the linear solution, then the
   truth fields of the neo-Hookean field.
2. ``case_end_to_end``: the whole case build (solver.pipeline.simulate: anatomy, linear level
   selection, model switch, truth fields, images, self-score) with the switch, against the same
   with the linear field kept.
Also reported: load steps, Newton and CG iterations, AMG setups and reuses, min det F and inverted
elements of both fields, prostate mean |u| of both, and Newton without AMG reuse (a fresh hierarchy
per Newton step).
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


class _Clock:
    """Wall and CPU (process) seconds of a block; CPU time is the steadier figure on a shared machine."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def _best(runs: list[dict]) -> dict:
    return {"wall_s": min(r["wall_s"] for r in runs), "cpu_s": min(r["cpu_s"] for r in runs),
            "runs": [{"wall_s": r["wall_s"], "cpu_s": r["cpu_s"]} for r in runs]}


def _ratios(nh: dict, lin: dict) -> dict:
    return {"wall": nh["wall_s"] / lin["wall_s"], "cpu": nh["cpu_s"] / lin["cpu_s"]}


def case_end_to_end(scene, repeats: int) -> dict:
    """``solver.pipeline.simulate`` (anatomy, level selection, model, truth fields, images, self-score)
    with the model switch (neo-Hookean here) and with the linear field kept as it is (the switch
    bypassed, for timing only: a folded linear field is never written), alternated ``repeats`` times."""
    from solver import modelswitch, pipeline

    real = modelswitch.apply_model
    runs = {"linear": [], "auto": []}
    out = {}
    for _ in range(repeats):
        for mode in ("linear", "auto"):
            if mode == "linear":
                modelswitch.apply_model = lambda sol, *a, **k: (sol, {"model": "linear", "model_reason": "benchmark"})
            try:
                with _Clock() as c:
                    sim = pipeline.simulate(scene, progress=False)
                    case, sol = sim.case, sim.solution
            finally:
                modelswitch.apply_model = real
            runs[mode].append({"wall_s": c.wall, "cpu_s": c.cpu})
            out[mode] = {"model": case.stats["model"], "timings": case.stats["timings"], **_field_figures(sol.mesh, sol.u)}
    for mode in runs:
        out[mode].update(_best(runs[mode]))
    out["ratio"] = _ratios(out["auto"], out["linear"])
    return out


def solve_stage(scene, anat, h: float, repeats: int) -> dict:
    """One mesh level: linear (mesh, assembly, boundary data, AMG-CG, truth fields) against the same
    followed by Newton from the linear solution and the truth fields of the neo-Hookean field."""
    from solver.hyperelastic import NeoHookean
    from solver.newton import NewtonSettings, solve_neo_hookean
    from solver.levels import lame_per_element, solve_level
    from solver.loads import day2_targets
    from solver.modelswitch import pressure_load_of
    from solver.truth import truth_fields

    targets = day2_targets(scene)  # experiment 1's day-2 label map (None for other loads)
    lin_runs, nh_runs = [], []
    for _ in range(repeats):
        with _Clock() as c1:
            sol = solve_level(scene, anat, h, targets)
            truth_fields(sol.mesh.nodes, sol.mesh.tets, sol.u, anat.grid)
        with _Clock() as c2:
            lam, mu = lame_per_element(sol.mesh, scene.materials)
            dofs, vals = sol.bc.fixed_dofs()
            nh = NeoHookean(sol.mesh.nodes, sol.mesh.tets, lam, mu)
            faces, press = pressure_load_of(sol)  # a pressure case's load, as the model switch passes it
            u, info = solve_neo_hookean(nh, dofs, vals, sol.u, faces=faces, pressure=press,
                                        settings=NewtonSettings(linear=scene.solver_settings()))
            truth_fields(sol.mesh.nodes, sol.mesh.tets, u, anat.grid)
        lin_runs.append({"wall_s": c1.wall, "cpu_s": c1.cpu})
        nh_runs.append({"wall_s": c1.wall + c2.wall, "cpu_s": c1.cpu + c2.cpu})
    with _Clock() as c4:
        solve_neo_hookean(nh, dofs, vals, sol.u, faces=faces, pressure=press,
                          settings=NewtonSettings(linear=scene.solver_settings()))
    with _Clock() as c3:
        _, info_fresh = solve_neo_hookean(nh, dofs, vals, sol.u, faces=faces, pressure=press,
                                          settings=NewtonSettings(linear=scene.solver_settings(), reuse_amg=False))
    steps = [{k: r[k] for k in ("t", "dt", "newton_iterations", "residuals", "line_search")} for r in info["steps"]]
    lin, nhb = _best(lin_runs), _best(nh_runs)
    assembly = assembly_speed(nh, sol.u, lam, mu)
    return {
        "fine_voxels": h, "dof": int(3 * sol.mesh.n_nodes), "n_free": info["n_free"], "n_tets": int(sol.mesh.n_tets),
        "linear": {**lin, "stages_last_run_s": sol.timings, "cg_iterations": int(sol.solve["iterations"]),
                   **_field_figures(sol.mesh, sol.u)},
        "neo_hookean": {**nhb, "newton_stages_last_run_s": info["times"], "load_steps": info["load_steps"],
                        "failed_steps": info["failed_steps"], "newton_iterations": info["newton_iterations"],
                        "cg_iterations": info["cg_iterations"], "amg_setups": info["amg_setups"],
                        "amg_reuses": info["amg_reuses"], "steps": steps,
                        "relative_residual": info["relative_residual"], **_field_figures(sol.mesh, u)},
        "newton_without_amg_reuse": {"wall_s": c3.wall, "cpu_s": c3.cpu, "cg_iterations": info_fresh["cg_iterations"],
                                     "amg_setups": info_fresh["amg_setups"],
                                     "newton_iterations": info_fresh["newton_iterations"]},
        "newton_with_amg_reuse": {"wall_s": c4.wall, "cpu_s": c4.cpu, "cg_iterations": info["cg_iterations"],
                                  "amg_setups": info["amg_setups"], "newton_iterations": info["newton_iterations"]},
        "assembly": assembly,
        "ratio": _ratios(nhb, lin),
    }


def assembly_speed(nh, u, lam, mu, repeats: int = 5) -> dict:
    """Best of ``repeats``: the linear stiffness and the neo-Hookean tangent on one pattern, and the
    kinematics (F, J, F^-T G) and internal force the tangent needs, CPU seconds."""
    from solver.fem import assemble_elasticity

    st = nh.state(u)
    nh.tangent(st)   # the constant mu term is assembled once, at the first tangent

    def best(fn):
        out = []
        for _ in range(repeats):
            with _Clock() as c:
                fn()
            out.append(c.cpu)
        return min(out)
    t_lin = best(lambda: assemble_elasticity(nh.nodes, nh.tets, lam, mu, nh.pattern))
    t_tan = best(lambda: nh.tangent(st))
    return {"linear_stiffness_cpu_s": t_lin, "tangent_cpu_s": t_tan, "tangent_over_linear": t_tan / t_lin,
            "state_cpu_s": best(lambda: nh.state(u)), "internal_force_cpu_s": best(lambda: nh.internal_force(st))}


def run(case_id: str, fine_voxels: float | None, repeats: int = 2, stage_only: bool = False) -> dict:
    """Cost of the neo-Hookean solve against the linear one on a case: solve stage, and the whole case unless
    ``stage_only``."""
    from solver.anatomy import build_anatomy
    from solver.suites import suite_scenes

    suite = case_id.rsplit("-c", 1)[0]
    scene = next(s for s in suite_scenes(suite) if s.case_id == case_id)
    h = fine_voxels if fine_voxels is not None else scene.mesh.levels[-1]
    anat = build_anatomy(scene)
    out = {"case_id": case_id, "repeats": repeats, "target_ratio_max": 3.0,
           "solve_stage": solve_stage(scene, anat, h, repeats)}
    if not stage_only:
        out["case_end_to_end"] = case_end_to_end(scene, repeats)
    return out


def main(argv=None) -> dict:
    """Run :func:`run` from the command line and write its results file; returns the results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="pelvis-quick-c00-ladder-x4")
    ap.add_argument("--fine-voxels", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=2, help="alternating runs per mode; the minimum is reported")
    ap.add_argument("--stage-only", action="store_true", help="skip the whole-case runs (large suites)")
    ap.add_argument("--out", default="results/nonlinear_cost.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    res = run(args.case, args.fine_voxels, args.repeats, args.stage_only)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2, sort_keys=True, default=float))
    ss, ce = res["solve_stage"], res.get("case_end_to_end", {})
    print(json.dumps({"case_id": res["case_id"], "dof": ss["dof"], "solve_stage_ratio": ss["ratio"],
                      "case_end_to_end_ratio": ce.get("ratio"),
                      **{m: {k: v for k, v in ss[m].items() if k not in ("steps", "runs") and not k.endswith("_s")}
                         for m in ("linear", "neo_hookean")}}, indent=1, default=float))
    return res


if __name__ == "__main__":
    main()
