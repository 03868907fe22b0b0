"""``physreg verify``: physics verification of the FEM engine.

One module on purpose: it is the table of checks that ``physreg verify`` runs and reports.

Checks (each reports name, passed, figures):
1. ``lame_sphere``: hollow sphere under internal pressure against Lame's solution, relative L2
   displacement error over refinement levels; observed rate >= 1.8 (log-log least squares of
   error against h = DOF^(-1/3), as scikit-fem's tests/test_convergence.py) and, on the full run,
   error <= 0.5 % at the finest level. nu = 0.3 is enforced; nu = 0.4 (prostate) and the locking
   case nu = 0.49 are reported.
2. ``patch_test``: a random linear field prescribed on the boundary of a jittered mesh is
   reproduced at interior nodes to round-off, and K times each rigid-body mode vanishes.
3.-5. ``nh_patch_test``, ``nh_sphere``, ``nh_small_load``: the neo-Hookean model (solver/nhverify.py).
6./7. ``verification_experiment`` and ``pelvis_convergence`` from ``solver.experiments`` when
   that module exists; otherwise they are reported as not available and count as failed.
5./6. ``discretization_estimate`` and ``box_sensitivity`` (solver/verify_truth.py).
"""
from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from solver import fem
from solver.checks import Check
from solver.sphere import LAYER_RATIO, LameSphere, fitted_rate, l2_error, octant_mesh  # noqa: F401

log = logging.getLogger(__name__)

FULL_LEVELS = (16, 24, 32, 48, 64)
QUICK_LEVELS = (6, 8, 12, 16)
P2_FULL_LEVELS = (6, 8, 12, 16)  # informational: P2 at nu = 0.49 (scikit-fem generic assembly)
P2_QUICK_LEVELS = (4, 6)
RATE_MIN = 1.8
L2_MAX = 0.005


def lame_level(n: int, sphere: LameSphere, settings: fem.SolverSettings | None = None) -> dict:
    """Solve one refinement level of the octant shell and return its error and costs."""
    t0 = time.perf_counter()
    mesh = octant_mesh(n, max(2, round(LAYER_RATIO * n)), sphere.a, sphere.b)
    t_mesh = time.perf_counter() - t0
    lam, mu = fem.lame_parameters(sphere.E, sphere.nu)
    t = time.perf_counter()
    K = fem.assemble_elasticity(mesh.nodes, mesh.tets, lam, mu)
    t_asm = time.perf_counter() - t
    f = fem.pressure_load(mesh.nodes, mesh.inner_faces, sphere.p)
    fixed = np.concatenate([3 * mesh.symmetry[ax] + ax for ax in range(3)])  # u_n = 0 on x_ax = 0
    u, info = fem.solve_elasticity(K, f, fixed, 0.0, settings, nodes=mesh.nodes)
    elapsed = time.perf_counter() - t0  # mesh + assembly + load + solve (not the error evaluation)
    err, ref = l2_error(mesh.nodes, mesh.tets, u, sphere.displacement)
    q = fem.mesh_quality(mesh.nodes, mesh.tets)
    return {
        "n": n, "dof": int(3 * len(mesh.nodes)), "n_tets": int(len(mesh.tets)),
        "l2_rel": err / ref, "iterations": info.iterations, "relative_residual": info.relative_residual,
        "time_s": elapsed,
        "times": {"mesh": t_mesh, "assembly": t_asm, **info.times},
        "min_dihedral_deg": q["min_dihedral_deg"], "n_inverted": q["n_inverted"],
    }


def lame_level_p2(n: int, sphere: LameSphere) -> dict:
    """The same octant with quadratic (P2) displacements on straight-sided tets, by scikit-fem's
    generic assembly: a reference for how much of the P1 error near incompressibility is locking."""
    from skfem import Basis, ElementTetP2, ElementVector, FacetBasis, Functional, LinearForm, MeshTet, asm
    from skfem import condense, solve
    from skfem.helpers import dot
    from skfem.models.elasticity import linear_elasticity

    t0 = time.perf_counter()
    m = octant_mesh(n, max(2, round(LAYER_RATIO * n)), sphere.a, sphere.b)
    mesh = MeshTet(m.nodes.T.copy(), m.tets.T.copy())
    elem = ElementVector(ElementTetP2())
    basis = Basis(mesh, elem, intorder=4)
    K = asm(linear_elasticity(*fem.lame_parameters(sphere.E, sphere.nu)), basis)
    inner = mesh.facets_satisfying(lambda x: np.linalg.norm(x, axis=0) < sphere.a * (1 + 1e-6))

    @LinearForm
    def load(v, w):  # the facet normal points out of the solid, into the cavity: traction -p n
        return -sphere.p * dot(w.n, v)

    f = asm(load, FacetBasis(mesh, elem, facets=inner, intorder=4))
    D = np.unique(np.concatenate([
        basis.get_dofs(mesh.facets_satisfying(lambda x, ax=ax: np.abs(x[ax]) < 1e-9)).all(f"u^{ax + 1}")
        for ax in range(3)]))
    u = solve(*condense(K, f, D=D))
    elapsed = time.perf_counter() - t0

    def exact(x):
        return np.moveaxis(sphere.displacement(np.moveaxis(x, 0, -1)), -1, 0)

    @Functional
    def err2(w):
        ue = exact(w.x)
        return sum((w["uh"][i] - ue[i]) ** 2 for i in range(3))

    @Functional
    def ref2(w):
        ue = exact(w.x)
        return sum(ue[i] ** 2 for i in range(3))

    e = np.sqrt(err2.assemble(basis, uh=basis.interpolate(u)))
    r = np.sqrt(ref2.assemble(basis))
    return {"n": n, "dof": int(K.shape[0]), "l2_rel": float(e / r), "time_s": elapsed}


def lame_series(levels, nu: float) -> dict:
    """Lamé sphere at Poisson ratio ``nu`` over mesh ``levels``: L2 error per level and fitted rate."""
    sphere = LameSphere(nu=nu)
    rows = [lame_level(n, sphere) for n in levels]
    rate = fitted_rate([r["dof"] for r in rows], [r["l2_rel"] for r in rows])
    return {"nu": nu, "levels": rows, "rate": rate, "finest_l2_rel": rows[-1]["l2_rel"],
            "finest_dof": rows[-1]["dof"]}


def lame_check(quick: bool) -> Check:
    """The Lamé sphere convergence check (nu 0.3 enforced; 0.4 and the 0.49 locking case with P2 reported)."""
    levels = QUICK_LEVELS if quick else FULL_LEVELS
    main = lame_series(levels, 0.3)
    prostate = lame_series(levels, 0.4)
    lock_level = lame_level(levels[-1], LameSphere(nu=0.49))
    p2_levels = P2_QUICK_LEVELS if quick else P2_FULL_LEVELS
    p2 = [lame_level_p2(n, LameSphere(nu=0.49)) for n in p2_levels]
    passed = main["rate"] >= RATE_MIN and (quick or main["finest_l2_rel"] <= L2_MAX)
    figures = {
        "nu_0.3": main, "nu_0.4": prostate,
        "nu_0.49_locking": {"l2_rel": lock_level["l2_rel"], "dof": lock_level["dof"],
                            "warning": fem.locking_warning([0.49]),
                            "p2_reference": p2, "p2_rate": fitted_rate([r["dof"] for r in p2], [r["l2_rel"] for r in p2])},
        "criteria": {"rate_min": RATE_MIN, "l2_max": L2_MAX,
                     "l2_enforced": not quick, "enforced_nu": 0.3},
    }
    return Check("lame_sphere", passed, figures)


def patch_check(seed: int = 0) -> Check:
    """Linear displacement on the boundary of an irregular mesh is reproduced inside."""
    from skfem import MeshTet

    rng = np.random.default_rng(seed)
    n, size = 7, 30.0
    m = MeshTet.init_tensor(*[np.linspace(0.0, size, n)] * 3)
    p = m.p.T.copy()
    t = fem.orient_tets(p, m.t.T)  # before jittering, so an inverted element would be counted
    interior = np.all((p > 1e-9) & (p < size - 1e-9), axis=1)
    h = size / (n - 1)
    p[interior] += rng.uniform(-0.25 * h, 0.25 * h, (interior.sum(), 3))
    K = fem.assemble_elasticity(p, t, *fem.lame_parameters(40.0, 0.4))
    A = rng.normal(scale=0.02, size=(3, 3))
    c = rng.normal(size=3)
    u_lin = p @ A.T + c
    bnd = np.flatnonzero(~interior)
    fixed = (3 * bnd[:, None] + np.arange(3)).ravel()
    u, info = fem.solve_elasticity(K, np.zeros(K.shape[0]), fixed, u_lin[bnd].ravel(),
                                   fem.SolverSettings(tol=1e-13), nodes=p)
    patch_err = float(np.abs(u[interior] - u_lin[interior]).max() / np.abs(u_lin).max())
    B = fem.rigid_body_modes(p)
    rbm = float(np.abs(K @ B).max() / (abs(K).max() * np.abs(B).max()))
    q = fem.mesh_quality(p, t)
    passed = patch_err <= 1e-9 and rbm <= 1e-12 and q["n_inverted"] == 0
    return Check("patch_test", passed, {
        "max_rel_error_interior": patch_err, "K_rigid_modes_rel": rbm, "n_interior_nodes": int(interior.sum()),
        "iterations": info.iterations, "min_dihedral_deg": q["min_dihedral_deg"], "n_inverted": q["n_inverted"], "thresholds": [1e-9, 1e-12]})


def experiment_checks(quick: bool, pelvis_plot: str | None = None) -> list[Check]:
    """The solver.experiments checks (verification experiment, pelvis convergence); a missing or crashing one fails."""
    try:
        from solver import experiments
    except ImportError as exc:
        return [Check(name, False, {"status": "not available", "reason": str(exc)})
                for name in ("verification_experiment", "pelvis_convergence")]
    out = []
    for name in ("verification_experiment", "pelvis_convergence"):
        fn = getattr(experiments, name, None)
        if fn is None:
            out.append(Check(name, False, {"status": "not available", "reason": f"solver.experiments.{name} missing"}))
            continue
        t = time.perf_counter()
        try:
            res = fn(quick, plot_path=pelvis_plot) if name == "pelvis_convergence" and pelvis_plot else fn(quick)
        except Exception as exc:  # a crash is a failed check, reported, not a traceback
            log.exception("%s failed", name)
            out.append(Check(name, False, {"status": "error", "error": f"{type(exc).__name__}: {exc}"}))
            continue
        figures = {k: v for k, v in res.items() if k != "passed"}
        figures["time_s"] = time.perf_counter() - t
        out.append(Check(name, bool(res.get("passed", False)), figures))
    return out


def nonlinear_checks(quick: bool) -> list[Check]:
    """The neo-Hookean verification (solver.nhverify); each figure is named in its check."""
    from solver import nhverify

    return [_timed_check(name, fn) for name, fn in (
        ("nh_patch_test", nhverify.patch), ("nh_sphere", lambda: nhverify.sphere(quick)),
        ("nh_small_load", nhverify.small_load))]


def path_check(quick: bool) -> Check:
    """``nh_path`` (solver.nhverify.path): a pressure case's equilibrium does not depend on Newton's path."""
    from solver import nhverify

    return _timed_check("nh_path", lambda: nhverify.path(quick))


def _timed_check(name: str, fn) -> Check:
    """A Check from ``fn()``'s figures (its ``passed`` popped into the verdict) and its wall time."""
    t = time.perf_counter()
    res = fn()
    return Check(name, bool(res.pop("passed")), {**res, "time_s": time.perf_counter() - t})


def run_checks(quick: bool, experiments: bool = True, pelvis_plot: str | None = None) -> list[Check]:
    """All verification checks: Lamé, patch, neo-Hookean and, if ``experiments``, the experiments and truth checks."""
    checks = [lame_check(quick), patch_check()] + nonlinear_checks(quick)
    if experiments:
        checks += experiment_checks(quick, pelvis_plot)
        checks.append(path_check(quick))
        from solver.verify_truth import truth_checks  # the truth's error bar (solver/verify_truth.py)
        checks += truth_checks(quick)
    return checks


def plot_lame(check: Check, path: str) -> None:
    """Plot the Lamé check's L2 error against DOF (nu 0.3 and 0.4) to the PNG at ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for key, marker in (("nu_0.3", "o"), ("nu_0.4", "s")):
        s = check.figures[key]
        dof = [r["dof"] for r in s["levels"]]
        err = [100 * r["l2_rel"] for r in s["levels"]]
        tim = [r["time_s"] for r in s["levels"]]
        lbl = f"nu = {s['nu']} (rate {s['rate']:.2f})"
        ax1.loglog(dof, err, marker + "-", label=lbl)
        ax2.loglog(tim, err, marker + "-", label=lbl)
    lock = check.figures["nu_0.49_locking"]
    p2 = lock["p2_reference"]
    ax1.loglog([r["dof"] for r in p2], [100 * r["l2_rel"] for r in p2], "^-", label="nu = 0.49, P2 (scikit-fem)")
    ax1.loglog([lock["dof"]], [100 * lock["l2_rel"]], "kx", ms=8, label="nu = 0.49, P1 (locks)")
    s = check.figures["nu_0.3"]
    d0, e0 = s["levels"][0]["dof"], 100 * s["levels"][0]["l2_rel"]
    d = np.array([d0, s["levels"][-1]["dof"]], dtype=float)
    ax1.loglog(d, e0 * (d / d0) ** (-2.0 / 3.0), "k--", lw=0.8, label="O(h^2)")
    ax1.axhline(100 * L2_MAX, color="r", lw=0.8, ls=":", label="0.5 % target")
    ax1.set_xlabel("DOF")
    ax2.set_xlabel("wall time per level (s): mesh + assembly + AMG-CG")
    for ax in (ax1, ax2):
        ax.set_ylabel("relative L2 displacement error (%)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Lame hollow sphere: P1 engine (P2 reference at nu = 0.49)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _summary_line(c: Check) -> str:
    f = c.figures
    if c.name == "lame_sphere":
        a, b = f["nu_0.3"], f["nu_0.4"]
        return (f"nu=0.3: L2 {100 * a['finest_l2_rel']:.3f} % at {a['finest_dof']} DOF, rate {a['rate']:.2f}; "
                f"nu=0.4: {100 * b['finest_l2_rel']:.3f} %, rate {b['rate']:.2f}; "
                f"nu=0.49 (locking): {100 * f['nu_0.49_locking']['l2_rel']:.2f} % at {f['nu_0.49_locking']['dof']} DOF, "
                f"P2 {100 * f['nu_0.49_locking']['p2_reference'][-1]['l2_rel']:.2f} % at "
                f"{f['nu_0.49_locking']['p2_reference'][-1]['dof']} DOF")
    if c.name == "patch_test":
        return f"interior error {f['max_rel_error_interior']:.1e} (rel), K*RBM {f['K_rigid_modes_rel']:.1e}"
    if c.name == "nh_patch_test":
        return f"homogeneous F (det {f['det_F0']:.2f}) interior error {f['max_rel_error_interior']:.1e} (rel)"
    if c.name == "nh_sphere":
        return (f"follower pressure {f['pressure_kPa']} kPa, hoop stretch {f['inner_hoop_stretch']:.3f}: "
                f"L2 {100 * f['finest_l2_rel']:.3f} % at {f['finest_dof']} DOF, rate {f['rate']:.2f}")
    if c.name == "nh_small_load":
        return f"|u_nh - u_lin| ~ s^{f['rate']:.3f} over s = {[r['scale'] for r in f['levels']]}"
    if f.get("status") in ("not available", "error"):
        return f"{f['status']}: {f.get('reason') or f.get('error')}"
    return ", ".join(f"{k}={v}" for k, v in f.items() if isinstance(v, (int, float, str)))[:300]


def verify_command(args) -> int:
    """The ``physreg verify`` command: run the checks, print or write JSON, optional charts; exit code 0 if all pass."""
    quick = bool(getattr(args, "quick", False))
    t = time.perf_counter()
    plot = getattr(args, "plot", None)
    # --plot PNG: the Lame chart there, the pelvis speed-against-accuracy chart beside it (<stem>_pelvis.png)
    pelvis_plot = str(Path(plot).with_name(Path(plot).stem + "_pelvis.png")) if plot else None
    checks = run_checks(quick, experiments=getattr(args, "experiments", True), pelvis_plot=pelvis_plot)
    passed = all(c.passed for c in checks)
    if plot:
        plot_lame(checks[0], plot)
        from solver.experiments import anatomy_slices  # axial/coronal/sagittal anatomy view beside the charts
        anatomy_slices(Path(plot).with_name(Path(plot).stem + "_anatomy.png"), quick=quick)
    if getattr(args, "json", False):
        obj = {"passed": passed, "quick": quick, "time_s": time.perf_counter() - t,
               "checks": [c.to_dict() for c in checks]}
        sys.stdout.write(json.dumps(obj, sort_keys=True, default=_json_default) + "\n")
        sys.stdout.flush()
    else:
        for c in checks:
            print(f"[{'PASS' if c.passed else 'FAIL'}] {c.name}: {_summary_line(c)}")
        print(f"verify {'passed' if passed else 'FAILED'} ({'quick' if quick else 'full'}, "
              f"{time.perf_counter() - t:.1f} s)" + (f"; charts: {plot}, {pelvis_plot}" if plot else ""))
    return 0 if passed else 1


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
