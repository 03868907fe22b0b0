"""Which mechanical model a case needs: P1 linear elasticity where strain is small, else neo-Hookean.

The linear solution decides. When its p99 principal strain over the image ROI's volume (the box
padding excluded: it would dilute the figure) exceeds STRAIN_THRESHOLD or
any element has det F <= DETF_THRESHOLD, the case is re-solved on the same mesh with the same
boundary data by the compressible neo-Hookean model (solver.hyperelastic, solver.newton), with
the same E and nu per element (so the two agree at small strain). A pressure load is then a
follower load on the deformed surface. The shipped field must have det F > 0 everywhere.
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np

log = logging.getLogger(__name__)

STRAIN_THRESHOLD = 0.15   # volume p99 principal strain: linear elasticity is honest to ~10-15 % strain
DETF_THRESHOLD = 0.2      # any element this compressed (or folded) is far outside the linear regime
# linear cases also record the linear model's error estimated by one Newton correction (about one
# linear solve); the switch does not use it, the truth error bar can
ESTIMATE_LINEAR_MODEL_ERROR = True
REGIONS = ("prostate", "bladder", "rectum")


def region_node_means(mesh, values: np.ndarray) -> dict:
    """Mean of a nodal quantity (N,) over all nodes ("domain") and the nodes of each organ's tets."""
    from . import labels as L
    ids = {v: k for k, v in L.PELVIS_LABELS.items()}
    out = {"domain": float(values.mean())}
    for r in REGIONS:
        nodes = np.unique(mesh.tets[mesh.material == ids[r]])
        if nodes.size:
            out[r] = float(values[nodes].mean())
    return out


def pressure_load_of(sol) -> tuple:
    """(lumen faces, pressure per face kPa) of a pressure load's solution, (None, 0.0) otherwise: the
    drawn pressure per face (its gradient too), as in the linear load vector."""
    if sol.bc.info.get("kind") == "pressure":
        return sol.mesh.faces["bladder_lumen"], sol.bc.face_pressure
    return None, 0.0


def model_decision(p99_strain: float, min_det_f: float) -> tuple[str, str]:
    """(model, reason) for a linear solution with this volume p99 principal strain and min det F."""
    over = []
    if p99_strain > STRAIN_THRESHOLD:
        over.append(f"volume p99 principal strain {p99_strain:.3f} > {STRAIN_THRESHOLD}")
    if min_det_f <= DETF_THRESHOLD:
        over.append(f"min det F {min_det_f:.3f} <= {DETF_THRESHOLD}")
    if over:
        return "neo-hookean", "linear solution: " + " and ".join(over)
    return "linear", (f"linear solution: volume p99 principal strain {p99_strain:.3f} <= {STRAIN_THRESHOLD} "
                      f"and min det F {min_det_f:.3f} > {DETF_THRESHOLD}")


def apply_model(sol, lam, mu, linear_settings, newton_settings=None):
    """Choose the model for a linear pipeline ``Solution`` and re-solve it if needed.

    Returns (solution, stats) where stats has ``model``, ``model_reason``, ``model_criteria``
    and, for neo-Hookean, ``nonlinear_solve`` (Newton report) and the linear field's figures for
    comparison. Raises solver.hyperelastic.FoldedFieldError when the final field folds, and
    solver.newton.NewtonError when Newton fails.
    """
    from .hyperelastic import NeoHookean, require_unfolded
    from .meshcheck import min_jacobian
    from .newton import NewtonSettings, first_correction, solve_neo_hookean
    from .casestats import element_strain, volume_percentile

    m = sol.mesh
    roi = m.tets if m.in_roi is None else m.tets[m.in_roi]  # the image ROI: the box padding would dilute it
    p99 = volume_percentile(element_strain(m.nodes, roi, sol.u), m.nodes, roi, 0.99)
    jmin = float(min_jacobian(m.nodes, m.tets, sol.u).min())
    model, reason = model_decision(p99, jmin)
    prost = m.sets.get("prostate", np.zeros(0, int))
    stats = {"model": model, "model_reason": reason,
             "model_criteria": {"strain_threshold": STRAIN_THRESHOLD, "det_f_threshold": DETF_THRESHOLD,
                                "linear_p99_principal_strain": p99, "linear_min_det_F": jmin,
                                "strain_volume": "image ROI" if m.in_roi is not None else "whole mesh"}}
    t0 = time.perf_counter()
    nh = NeoHookean(m.nodes, m.tets, lam, mu)
    dofs, vals = sol.bc.fixed_dofs()
    faces, p = pressure_load_of(sol)
    s = newton_settings or NewtonSettings(linear=linear_settings)
    if model == "linear":
        require_unfolded(m.nodes, m.tets, sol.u, "linear field")
        if faces is not None:
            stats["pressure_load"] = "on the reference surface (small-strain linear model)"
        if ESTIMATE_LINEAR_MODEL_ERROR:
            du = first_correction(nh, dofs, vals, sol.u, faces=faces, pressure=p, settings=s)
            stats["linear_model_error_estimate_mm"] = {
                **region_node_means(m, np.linalg.norm(du, axis=1)), "time_s": time.perf_counter() - t0,
                "kind": "mean |du| over each region's nodes, du = one neo-Hookean Newton correction from the linear "
                        "field (= u_neo-Hookean - u_linear to relative O(load))"}
        return sol, stats
    u, info = solve_neo_hookean(nh, dofs, vals, sol.u, faces=faces, pressure=p, settings=s)
    require_unfolded(m.nodes, m.tets, u, "neo-Hookean field")
    umag_lin = np.linalg.norm(sol.u[prost], axis=1) if prost.size else None
    stats["nonlinear_solve"] = info
    stats["model_difference_mm"] = {**region_node_means(m, np.linalg.norm(u - sol.u, axis=1)),
                                    "kind": "mean |u_neo-Hookean - u_linear| over each region's nodes"}
    stats["linear_field"] = {"min_det_F": jmin, "n_folded": int((min_jacobian(m.nodes, m.tets, sol.u) <= 0).sum()),
                             "prostate_mean_displacement_mm": float(umag_lin.mean()) if umag_lin is not None else None,
                             "solve": sol.solve}
    if faces is not None:
        stats["pressure_load"] = ("follower load on the deformed surface (its mean over the lumen faces; the drawn "
                                  "variation about it a dead load on the reference faces)")
    timings = dict(sol.timings, neo_hookean=time.perf_counter() - t0)
    solve = dict(sol.solve, iterations=info["cg_iterations"], relative_residual=info["relative_residual"],
                 model="neo-hookean", newton_iterations=info["newton_iterations"], load_steps=info["load_steps"])
    log.info("neo-Hookean: %d load steps, %d Newton, %d CG iterations, min det F %.3f (%s)", info["load_steps"],
             info["newton_iterations"], info["cg_iterations"], info["min_det_F"], reason)
    return replace(sol, u=u, solve=solve, timings=timings), stats
