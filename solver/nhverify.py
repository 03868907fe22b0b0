"""Verification of the neo-Hookean model (solver.hyperelastic, solver.newton) for ``physreg verify``.

- ``nh_patch_test``: a homogeneous large deformation F0 prescribed on the boundary of a jittered
  cube is reproduced at the interior nodes to 1e-10 by Newton started from a perturbed guess.
- ``nh_sphere``: the thick-walled shell under a follower internal pressure (hoop stretch 1.26)
  against the radial solution of scipy's ``solve_bvp``; relative L2 error <= 0.5 % at the finest
  level of the full run, and an observed rate >= 1.8 (always).
- ``nh_small_load``: the neo-Hookean solution approaches the linear one as the load scale s -> 0,
  with |u_nh(s) - u_lin(s)| = O(s^2): fitted slope in [1.8, 2.2].
- ``nh_path``: near the bladder wall's collapse a pressure case has more than one equilibrium, and
  the one Newton reaches can depend on its path. pelvis-quick c00-exp2's pressure draws (draw 2 had
  two runs reach equilibria 3.2 mm apart before the AMG setups were seeded) are solved with the
  shipped settings and along a quasi-static path (load steps of at most 1/16); the two must agree to
  ``PATH_TOL_MM`` at every node.
"""
from __future__ import annotations

import time

import numpy as np

from solver import fem
from solver.hyperelastic import NeoHookean
from solver.newton import NewtonSettings, solve_neo_hookean
from solver.sphere import LAYER_RATIO, NeoHookeanSphere, fitted_rate, l2_error, octant_mesh

NH_FULL_LEVELS = (12, 16, 24, 32, 48)
NH_QUICK_LEVELS = (4, 6, 8)
NH_L2_MAX = 0.005
NH_RATE_MIN = 1.8
PATCH_TOL = 1e-10
SMALL_LOAD_SCALES = (0.2, 0.1, 0.05, 0.025)
PATH_TOL_MM = 1e-3
PATH_CASE = "pelvis-quick-c00-exp2"
PATH_DRAWS_FULL = (0, 2)
PATH_DRAWS_QUICK = (2,)
PATH_MAX_DT = 1.0 / 16
TIGHT = NewtonSettings(rtol=1e-12, step_rtol=1e-8, linear=fem.SolverSettings(maxiter=2000))


def _cube(n: int, size: float, seed: int, jitter: float = 0.25):
    from skfem import MeshTet
    m = MeshTet.init_tensor(*[np.linspace(0.0, size, n)] * 3)
    p = m.p.T.copy()
    t = fem.orient_tets(p, m.t.T)
    interior = np.all((p > 1e-9) & (p < size - 1e-9), axis=1)
    h = size / (n - 1)
    p[interior] += np.random.default_rng(seed).uniform(-jitter * h, jitter * h, (interior.sum(), 3))
    return p, t, interior, h


def _dofs(nodes_idx):
    return (3 * np.asarray(nodes_idx)[:, None] + np.arange(3)).ravel()


def patch(seed: int = 0) -> dict:
    """Homogeneous stretch + shear (det F0 = 1.35) of a 30 mm cube (one material: a homogeneous F
    is in equilibrium only where the material is uniform)."""
    p, t, interior, h = _cube(6, 30.0, seed)
    F0 = np.array([[1.6, 0.3, 0.0], [0.0, 0.7, 0.2], [0.1, 0.0, 1.2]])
    u_exact = p @ (F0 - np.eye(3)).T
    rng = np.random.default_rng(seed + 1)
    nh = NeoHookean(p, t, *fem.lame_parameters(40.0, 0.4))
    bnd = np.flatnonzero(~interior)
    r0 = np.abs(nh.internal_force(nh.state(u_exact)).reshape(-1, 3)[interior]).max()
    guess = u_exact.copy()
    guess[interior] += rng.uniform(-0.1 * h, 0.1 * h, (interior.sum(), 3))
    u, info = solve_neo_hookean(nh, _dofs(bnd), u_exact[bnd].ravel(), guess, settings=TIGHT)
    err = float(np.abs(u[interior] - u_exact[interior]).max() / np.abs(u_exact).max())
    fscale = float(np.abs(nh.internal_force(nh.state(u_exact))).max())
    return {"passed": bool(err <= PATCH_TOL and r0 <= 1e-12 * fscale), "max_rel_error_interior": err, "threshold": PATCH_TOL,
            "det_F0": float(np.linalg.det(F0)), "residual_at_exact_rel": float(r0 / fscale),
            "newton_iterations": info["newton_iterations"], "n_interior_nodes": int(interior.sum())}


def sphere_level(n: int, s: NeoHookeanSphere, exact) -> dict:
    """One octant level: linear predictor, Newton with the follower pressure, L2 error."""
    t0 = time.perf_counter()
    m = octant_mesh(n, max(2, round(LAYER_RATIO * n)), s.a, s.b)
    lam, mu = fem.lame_parameters(s.E, s.nu)
    fixed = np.concatenate([3 * m.symmetry[ax] + ax for ax in range(3)])
    K = fem.assemble_elasticity(m.nodes, m.tets, lam, mu)
    u_lin, _ = fem.solve_elasticity(K, fem.pressure_load(m.nodes, m.inner_faces, s.p), fixed, 0.0, nodes=m.nodes)
    u, info = solve_neo_hookean(NeoHookean(m.nodes, m.tets, lam, mu), fixed, 0.0, u_lin, faces=m.inner_faces,
                                pressure=s.p, settings=NewtonSettings(rtol=1e-10))
    err, ref = l2_error(m.nodes, m.tets, u, exact)
    return {"n": n, "dof": int(3 * len(m.nodes)), "l2_rel": err / ref, "load_steps": info["load_steps"],
            "newton_iterations": info["newton_iterations"], "cg_iterations": info["cg_iterations"],
            "min_det_F": info["min_det_F"], "time_s": time.perf_counter() - t0}


def sphere(quick: bool) -> dict:
    """Neo-Hookean thick sphere under follower pressure (kPa): L2 error per level, fitted rate and pass flag."""
    s = NeoHookeanSphere()
    exact = s.displacement_function()
    rows = [sphere_level(n, s, exact) for n in (NH_QUICK_LEVELS if quick else NH_FULL_LEVELS)]
    rate = fitted_rate([r["dof"] for r in rows], [r["l2_rel"] for r in rows])
    ua = float(np.linalg.norm(exact(np.array([s.a, 0.0, 0.0]))))
    passed = rate >= NH_RATE_MIN and (quick or rows[-1]["l2_rel"] <= NH_L2_MAX)
    return {"passed": bool(passed), "levels": rows, "rate": rate, "finest_l2_rel": rows[-1]["l2_rel"],
            "finest_dof": rows[-1]["dof"], "inner_radial_displacement_mm": ua,
            "inner_hoop_stretch": 1.0 + ua / s.a, "pressure_kPa": s.p, "E_kPa": s.E, "nu": s.nu,
            "criteria": {"rate_min": NH_RATE_MIN, "l2_max": NH_L2_MAX, "l2_enforced": not quick},
            "pressure_load": "follower, on the deformed inner surface"}


def small_load(seed: int = 0) -> dict:
    """Bottom of a 10 mm cube fixed, top twisted, sheared and pressed by s times a large motion."""
    p, t, _, _ = _cube(6, 10.0, seed, jitter=0.2)
    lam, mu = fem.lame_parameters(20.0, 0.4)
    bot, top = np.flatnonzero(p[:, 2] < 1e-9), np.flatnonzero(p[:, 2] > 10 - 1e-9)
    x = p[top] - [5.0, 5.0, 10.0]
    c, si = np.cos(0.6), np.sin(0.6)
    g_top = np.stack([c * x[:, 0] - si * x[:, 1] - x[:, 0] + 2.0, si * x[:, 0] + c * x[:, 1] - x[:, 1],
                      -2.5 + 0.1 * x[:, 0]], axis=1)
    nodes = np.concatenate([bot, top])
    g = np.concatenate([np.zeros((len(bot), 3)), g_top]).ravel()
    dofs = _dofs(nodes)
    K = fem.assemble_elasticity(p, t, lam, mu)
    u1, _ = fem.solve_elasticity(K, np.zeros(K.shape[0]), dofs, g, fem.SolverSettings(tol=1e-13), nodes=p)
    nh = NeoHookean(p, t, lam, mu)
    rows = []
    for sc in SMALL_LOAD_SCALES:
        u, info = solve_neo_hookean(nh, dofs, sc * g, sc * u1, settings=TIGHT)
        d = float(np.linalg.norm(u - sc * u1) / np.sqrt(len(p)))
        rows.append({"scale": sc, "rms_difference_mm": d, "relative": d / float(np.linalg.norm(sc * u1) / np.sqrt(len(p))),
                     "newton_iterations": info["newton_iterations"]})
    s_ = np.log([r["scale"] for r in rows])
    rate = float(np.polyfit(s_, np.log([r["rms_difference_mm"] for r in rows]), 1)[0])
    return {"passed": bool(1.8 <= rate <= 2.2), "rate": rate, "rate_range": [1.8, 2.2], "levels": rows}


def path(quick: bool) -> dict:
    """``PATH_CASE``'s pressure draws at its shipped mesh level: the shipped Newton settings against a
    quasi-static path (load steps <= ``PATH_MAX_DT``); max |du| over the nodes <= ``PATH_TOL_MM``."""
    from solver.anatomy import build_anatomy
    from solver.levels import lame_per_element, solve_level
    from solver.modelswitch import pressure_load_of, region_node_means
    from solver.suites import redrawn, suite_scenes

    base = next(sc for sc in suite_scenes(PATH_CASE.rsplit("-c", 1)[0]) if sc.case_id == PATH_CASE)
    anat = build_anatomy(base)
    rows = []
    for draw in (PATH_DRAWS_QUICK if quick else PATH_DRAWS_FULL):
        sc = base if draw == 0 else redrawn(base, draw, None)
        sol = solve_level(sc, anat, sc.mesh.levels[-1])
        m = sol.mesh
        dofs, vals = sol.bc.fixed_dofs()
        faces, p = pressure_load_of(sol)
        nh = NeoHookean(m.nodes, m.tets, *lame_per_element(m, sc.materials))
        shipped = NewtonSettings(linear=sc.solver_settings())
        quasi = shipped.model_copy(update={"max_dt": PATH_MAX_DT, "first_dt_pressure": PATH_MAX_DT})
        u = {}
        row = {"case_id": PATH_CASE, "draw": draw, "dof": int(3 * m.n_nodes)}
        for name, st in (("shipped", shipped), ("quasi_static", quasi)):
            t0 = time.perf_counter()
            u[name], info = solve_neo_hookean(nh, dofs, vals, sol.u, faces=faces, pressure=p, settings=st)
            row[name] = {"load_steps": info["load_steps"], "failed_steps": info["failed_steps"],
                         "newton_iterations": info["newton_iterations"], "time_s": time.perf_counter() - t0}
        d = np.linalg.norm(u["shipped"] - u["quasi_static"], axis=1)
        row.update(max_difference_mm=float(d.max()), mean_difference_mm=region_node_means(m, d))
        rows.append(row)
    worst = max(r["max_difference_mm"] for r in rows)
    return {"passed": bool(worst <= PATH_TOL_MM), "max_difference_mm": worst, "tolerance_mm": PATH_TOL_MM,
            "quasi_static_max_dt": PATH_MAX_DT, "draws": rows}
