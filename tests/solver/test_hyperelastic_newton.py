"""Newton with load stepping (solver/newton.py) and the model switch (solver/modelswitch.py)."""
import numpy as np
import pytest

from solver import fem
from solver.hyperelastic import FoldedFieldError, NeoHookean
from solver.modelswitch import DETF_THRESHOLD, STRAIN_THRESHOLD, model_decision
from solver.newton import NewtonError, NewtonSettings, converging, solve_neo_hookean, stuck

from tests.factories import box_surface, jittered_box


def _twist(p, angle, press):
    """Bottom of the 10 mm box fixed; the top rotated by ``angle`` about its centre and pressed down."""
    bot, top = np.flatnonzero(p[:, 2] < 1e-9), np.flatnonzero(p[:, 2] > 10 - 1e-9)
    x = p[top] - [5.0, 5.0, 0.0]
    c, s = np.cos(angle), np.sin(angle)
    g = np.stack([c * x[:, 0] - s * x[:, 1] - x[:, 0], s * x[:, 0] + c * x[:, 1] - x[:, 1],
                  np.full(len(top), -press)], axis=1)
    nodes = np.concatenate([bot, top])
    return (3 * nodes[:, None] + np.arange(3)).ravel(), np.concatenate([np.zeros((len(bot), 3)), g]).ravel()


@pytest.fixture(scope="module")
def twisted():
    p, t = jittered_box(n=7)
    lam, mu = fem.lame_parameters(30.0, 0.4)
    dofs, vals = _twist(p, 1.2, 4.0)
    K = fem.assemble_elasticity(p, t, lam, mu)
    u_lin, _ = fem.solve_elasticity(K, np.zeros(K.shape[0]), dofs, vals, nodes=p)
    return p, t, lam, mu, dofs, vals, u_lin


def test_newton_converges_quadratically_to_equilibrium(twisted):
    p, t, lam, mu, dofs, vals, u_lin = twisted
    nh = NeoHookean(p, t, lam, mu)
    u, info = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(rtol=1e-11))
    st = nh.state(u)
    assert st.J.min() > 0 and info["min_det_F"] == pytest.approx(st.J.min())
    free = np.setdiff1d(np.arange(3 * len(p)), dofs)
    f = nh.internal_force(st)
    assert np.linalg.norm(f[free]) <= 1e-11 * np.linalg.norm(f[dofs])       # equilibrium, independently
    assert np.allclose(u.ravel()[dofs], vals)
    r = info["steps"][-1]["residuals"]
    tail = [x for x in r if x < 1e-2]
    assert any(b < 10 * a ** 1.7 for a, b in zip(tail, tail[1:]))           # the tangent is consistent
    assert info["amg_reuses"] >= 1 and info["amg_setups"] < info["newton_iterations"]
    assert np.abs(u - u_lin).max() > 0.3                                       # not the linear field


def test_pressure_merit_is_the_total_energy_whose_gradient_is_the_residual():
    """A uniform follower pressure on a closed cavity plus a dead load is conservative: the line
    search's merit, W - t p V - t f_dead . u, has the residual as its gradient (central differences
    in two directions, per-face pressure split into mean and variation). An open surface is not
    conservative, and its merit is the residual norm alone."""
    from solver.newton import _Problem

    p, t = jittered_box(n=4)
    faces = box_surface(p, t)
    lam, mu = fem.lame_parameters(30.0, 0.4)
    nh = NeoHookean(p, t, lam, mu)
    c = p[faces].mean(axis=1)
    pf = -0.5 * (1.0 + 0.04 * (c[:, 1] - 5.0))
    bot = np.flatnonzero(p[:, 2] < 1e-9)
    dofs = (3 * bot[:, None] + np.arange(3)).ravel()
    prob = _Problem(nh, dofs, np.zeros(dofs.size), faces, pf)
    assert prob.conservative and prob.dead is not None
    u = 0.05 * np.sin(p / 3.0).ravel()
    u[dofs] = 0.0
    h, tl = 1e-6, 0.7
    R = prob.residual(u, tl, nh.state(u))[0]
    for d in np.random.default_rng(4).normal(size=(2, u.size)):
        d[dofs] = 0.0
        dE = (prob.energy(u + h * d, tl, nh.state(u + h * d)) - prob.energy(u - h * d, tl, nh.state(u - h * d))) / (2 * h)
        assert dE == pytest.approx(R @ d, rel=1e-6)
    assert not _Problem(nh, dofs, np.zeros(dofs.size), faces[1:], pf[1:]).conservative


def test_condensed_tangent_with_a_follower_load_is_k_plus_kp_restricted_to_the_free_dofs():
    """The pressure case's condensed tangent (Kp scattered into K's pattern, then gathered) is exactly
    (K + Kp)[free][:, free], with and without the load stiffness, and when Kp reaches outside K's
    pattern (the general path)."""
    import scipy.sparse as sp

    from solver.hyperelastic import follower_pressure
    from solver.newton import _Problem

    p, t = jittered_box(n=4)
    faces = box_surface(p, t)
    nh = NeoHookean(p, t, *fem.lame_parameters(30.0, 0.4))
    bot = np.flatnonzero(p[:, 2] < 1e-9)
    dofs = (3 * bot[:, None] + np.arange(3)).ravel()
    prob = _Problem(nh, dofs, np.zeros(dofs.size), faces, -0.5)
    u = 0.05 * np.sin(p / 3.0).ravel()
    u[dofs] = 0.0
    st = nh.state(u)
    _, Kp = follower_pressure(p, u, faces, -0.35)
    K = nh.tangent(st)
    free = prob.free
    for extra in (None, Kp, None, Kp):   # the gather is cached across calls, with and without Kp
        want = (K if extra is None else K + extra)[free][:, free].toarray()
        np.testing.assert_array_equal(prob.condensed_tangent(st, extra).toarray(), want)
    far = sp.csr_matrix(([1.0], ([free[0]], [free[-1]])), shape=K.shape)  # two nodes in no common tet
    assert K[free[0], free[-1]] == 0
    np.testing.assert_array_equal(prob.condensed_tangent(st, Kp + far).toarray(),
                                  (K + Kp + far)[free][:, free].toarray())


def test_newton_failure_raises_with_report(twisted):
    p, t, lam, mu, dofs, vals, u_lin = twisted
    nh = NeoHookean(p, t, lam, mu)
    s = NewtonSettings(max_iterations=1, extra_iterations=0, min_dt=0.25, rtol=1e-12, step_rtol=1e-12)
    with pytest.raises(NewtonError, match="did not converge") as exc:
        solve_neo_hookean(nh, dofs, vals, u_lin, settings=s)
    assert exc.value.info["reached_t"] < 1.0 and exc.value.info["failed_steps"] >= 1


def test_a_failed_step_is_never_tried_again_unchanged(twisted):
    """After a quick step dt doubles and is clipped at t = 1; when that step fails, the retry halves
    the step tried (0.5 -> 0.25), not the doubled dt, which would retry t = 1 from t = 0.5 again."""
    p, t, lam, mu, dofs, vals, u_lin = twisted
    nh = NeoHookean(p, t, lam, mu)
    u, info = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(first_dt=0.5, max_iterations=4,
                                                                                  extra_iterations=0))
    tried = [(round(f["t"], 12), round(f["dt"], 12)) for f in info["failed"]]
    assert tried == [(1.0, 0.5)], info["failed"]                 # the clipped step t 0.5 -> 1 failed once
    assert [round(r["t"], 12) for r in info["steps"]] == [0.5, 0.75, 1.0]
    assert info["failed"][0]["residuals"] and info["failed"][0]["failure"].startswith("no convergence")


def test_a_step_still_converging_at_the_cap_goes_on_instead_of_failing(twisted):
    """With a cap of 4, the step t 0.5 -> 1 is at 1.6e-2 after 4 full steps that each cut the residual at
    least in half; it goes on and converges (7 iterations) instead of failing and taking two smaller
    steps (4 + 3 + 4 iterations), to the same field."""
    p, t, lam, mu, dofs, vals, u_lin = twisted
    nh = NeoHookean(p, t, lam, mu)
    u_old, old = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(first_dt=0.5, max_iterations=4,
                                                                                  extra_iterations=0))
    u_new, new = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(first_dt=0.5, max_iterations=4))
    assert [f["failure"] for f in old["failed"]] == ["no convergence in 4 iterations"]
    assert new["failed"] == [] and [round(r["t"], 12) for r in new["steps"]] == [0.5, 1.0]
    last = new["steps"][-1]
    assert last["newton_iterations"] > 4 and all(a == 1.0 for a in last["line_search"])
    assert new["newton_iterations"] < old["newton_iterations"]
    scale = np.abs(u_old).max()
    np.testing.assert_allclose(u_new, u_old, atol=1e-7 * scale)
    # the cap still holds: 4 + 1 allowed, and the step fails at 5 (then is halved)
    _, capped = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(first_dt=0.5, max_iterations=4,
                                                                                 extra_iterations=1))
    assert capped["failed"][0]["failure"] == "no convergence in 5 iterations"


def test_max_dt_bounds_the_load_steps_and_the_path_reaches_the_same_equilibrium(twisted):
    """Load steps of at most 1/8 (a quasi-static path) end where the default path ends."""
    p, t, lam, mu, dofs, vals, u_lin = twisted
    nh = NeoHookean(p, t, lam, mu)
    u_def, _ = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(rtol=1e-11))
    u_qs, qs = solve_neo_hookean(nh, dofs, vals, u_lin, settings=NewtonSettings(rtol=1e-11, max_dt=0.125))
    assert max(r["dt"] for r in qs["steps"] + qs["failed"]) <= 0.125 + 1e-12 and len(qs["steps"]) >= 8
    np.testing.assert_allclose(u_qs, u_def, atol=1e-8 * np.abs(u_def).max())


def test_one_problem_solved_twice_gives_the_same_field_to_the_bit():
    """The AMG setups are seeded (solver.amg.AMG_SEED): the same problem takes the same Newton path.
    Unseeded, the two fields below differed by 2.8e-12 mm (a 7^3 box has a one-level hierarchy, no
    random estimate at all, hence the larger box)."""
    from solver.amg import amg_hierarchy, node_blocked, rigid_body_modes
    from solver.linsolve import SolverSettings

    p, t = jittered_box(n=10)
    lam, mu = fem.lame_parameters(30.0, 0.4)
    dofs, vals = _twist(p, 1.2, 4.0)
    K = fem.assemble_elasticity(p, t, lam, mu)
    u_lin, _ = fem.solve_elasticity(K, np.zeros(K.shape[0]), dofs, vals, nodes=p)
    free = np.setdiff1d(np.arange(K.shape[0]), dofs)
    assert len(amg_hierarchy(K[free][:, free].tocsr(), rigid_body_modes(p)[free], SolverSettings(),
                             node_blocked(free)).levels) >= 2   # so there is a spectral-radius estimate
    nh = NeoHookean(p, t, lam, mu)
    np.random.seed(1)
    u1, i1 = solve_neo_hookean(nh, dofs, vals, u_lin)
    np.random.seed(2)
    u2, i2 = solve_neo_hookean(nh, dofs, vals, u_lin)
    assert np.array_equal(u1, u2)
    assert (i1["newton_iterations"], i1["cg_iterations"]) == (i2["newton_iterations"], i2["cg_iterations"])


def test_stuck_and_converging_on_recorded_newton_steps():
    """Newton histories (relative residuals, line-search steps): one recorded on pelvis-quick, one
    written after the description of a pelvis-v1 step (its values were not kept)."""
    # pelvis-quick c00-exp2, the full-load step (t 0.5 -> 1): damped and oscillating, then quadratic.
    # It converged at 11 iterations; neither rule may stop it on the way.
    res = [0.686, 0.779, 0.1506, 0.0645, 0.1337, 0.01778, 0.05136, 0.05893, 0.00646, 0.00426, 1.6055e-05]
    alphas = [0.5, 1.0, 1.0, 0.25, 1.0, 0.125, 1.0, 1.0, 1.0, 1.0]
    assert not any(stuck(res[:k + 1], alphas[:k], 3, 1 / 64) for k in range(len(alphas) + 1))
    assert converging(res, alphas) and converging(res[:9], alphas[:8])   # 0.0589 -> 0.0065, then 4.3e-3 -> 1.6e-5
    assert not converging(res[:8], alphas[:7])     # 0.0514 -> 0.0589: up
    assert not converging(res[:7], alphas[:6])     # 0.0178 -> 0.0514 with alpha 1/8: up, not a full step
    # like a pelvis-v1 pressure draw's step from t = 0.875: flat at 1.42e-2 with steps of 1/256 to 1/512
    flat = [0.09, 0.0143, 0.01421, 0.01420, 0.01419, 0.01419]
    steps = [1.0, 1 / 256, 1 / 512, 1 / 256, 1 / 512]
    assert not stuck(flat[:3], steps[:2], 3, 1 / 64)          # two tiny steps: not yet
    assert not stuck(flat[:4], steps[:3], 3, 1 / 64)          # the full first step is among the last three
    assert stuck(flat[:5], steps[:4], 3, 1 / 64)              # three tiny steps, down 0.7 %: stuck
    assert not stuck([0.02, 0.015, 0.011, 0.008, 0.006], [1 / 128] * 4, 3, 1 / 64)   # tiny steps, 47 % down
    assert not stuck(flat[:5], steps[:4], 0, 1 / 64)          # the rule off


def test_load_steps_halve_when_the_linear_predictor_folds():
    """A 5 mm indentation of the 10 mm box's top with a lateral shear: the linear field folds."""
    p, t = jittered_box(n=9)
    lam, mu = fem.lame_parameters(30.0, 0.4)
    bot, top = np.flatnonzero(p[:, 2] < 1e-9), np.flatnonzero(p[:, 2] > 10 - 1e-9)
    g = np.zeros((len(top), 3))
    g[:, 2] = -5.0 * np.clip(1 - np.linalg.norm(p[top, :2] - 5, axis=1) / 3.5, 0, 1) ** 2
    g[:, 0] = 0.3 * (p[top, 0] - 5)
    nodes = np.concatenate([bot, top])
    dofs, vals = (3 * nodes[:, None] + np.arange(3)).ravel(), np.concatenate([np.zeros((len(bot), 3)), g]).ravel()
    K = fem.assemble_elasticity(p, t, lam, mu)
    u_lin, _ = fem.solve_elasticity(K, np.zeros(K.shape[0]), dofs, vals, nodes=p)
    assert fem.min_jacobian(p, t, u_lin).min() <= 0
    u, info = solve_neo_hookean(NeoHookean(p, t, lam, mu), dofs, vals, u_lin)
    assert info["failed_steps"] >= 1 and info["load_steps"] >= 2
    assert fem.min_jacobian(p, t, u).min() > 0.1


def test_model_decision_thresholds():
    assert model_decision(0.5 * STRAIN_THRESHOLD, 0.9)[0] == "linear"
    m, why = model_decision(1.5 * STRAIN_THRESHOLD, 0.9)
    assert m == "neo-hookean" and "p99 principal strain" in why
    m, why = model_decision(0.01, DETF_THRESHOLD)
    assert m == "neo-hookean" and "det F" in why
    assert model_decision(0.01, -0.3)[0] == "neo-hookean"


def test_pipeline_switches_model_by_strain_and_ships_no_fold(tmp_path):
    """pelvis-quick grid, one level: x1 stays linear; x2 (volume p99 strain above the threshold) is
    solved neo-Hookean automatically, recorded in stats and in the mesh/displacement attr."""
    import h5py

    from solver.anatomy import build_anatomy
    from solver.bundle import BundleReader
    from solver.modelswitch import apply_model
    from solver.levels import lame_per_element, solve_level
    from solver.pipeline import build_case
    from solver.scene import GridSpec, MeshSettings, Scene

    # the production box (320 mm graded padding): the switch's strain figure is over the image ROI only
    sc = Scene(case_id="nh-x4", suite="tiny", grid=GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0)),
               mesh=MeshSettings(coarse_voxels=4, levels=[1.0], select_level=False),
               load={"kind": "surface", "scale": 2.0})
    anat = build_anatomy(sc)
    sol1 = solve_level(sc, anat, 1.0, load=sc.load.model_copy(update={"scale": 1.0}))
    same, st1 = apply_model(sol1, *lame_per_element(sol1.mesh, sc.materials), sc.solver_settings())
    assert st1["model"] == "linear" and same is sol1 and "<=" in st1["model_reason"]
    # the recorded linear model error (one Newton correction) against the actual neo-Hookean difference
    est = st1["linear_model_error_estimate_mm"]
    nh = NeoHookean(sol1.mesh.nodes, sol1.mesh.tets, *lame_per_element(sol1.mesh, sc.materials))
    dofs, vals = sol1.bc.fixed_dofs()
    u_nh, _ = solve_neo_hookean(nh, dofs, vals, sol1.u)
    from solver.modelswitch import region_node_means
    actual = region_node_means(sol1.mesh, np.linalg.norm(u_nh - sol1.u, axis=1))
    assert actual["prostate"] > 0.05                   # x1 is linear by the switch, yet differs by this much
    for r in ("domain", "prostate", "bladder", "rectum"):
        if actual[r] == 0.0:                           # a wall whose nodes are all prescribed
            assert est[r] == 0.0
        else:
            assert 0.7 <= est[r] / actual[r] <= 1.3, (r, est[r], actual[r])
    path = build_case(sc, tmp_path, progress=False)
    st = BundleReader(path).stats
    crit = st["model_criteria"]
    assert st["model"] == "neo-hookean" and crit["linear_p99_principal_strain"] > crit["strain_threshold"]
    assert st["min_det_jacobian"] > 0 and not st["folding"]
    assert st["nonlinear_solve"]["relative_residual"] <= 1e-8
    assert st["prostate_mean_displacement_mm"] > st["linear_field"]["prostate_mean_displacement_mm"]
    with h5py.File(path) as f:
        assert f["mesh/displacement"].attrs["model"] == "neo-hookean"
        nodes, tets, u = f["mesh/nodes"][()], f["mesh/tets"][()], f["mesh/displacement"][()]
        mat = f["mesh/material"][()]
    # equilibrium of the shipped field by the DESIGN.md force V0 P grad N_i, at free, unloaded nodes
    lam, mu = lame_per_element(type("M", (), {"material": mat})(), sc.materials)
    fint = NeoHookean(nodes, tets, lam, mu).internal_force(NeoHookean(nodes, tets, lam, mu).state(u)).reshape(-1, 3)
    with h5py.File(path) as f:
        fixed = f["mesh/constrained"][()]
    free = np.setdiff1d(np.arange(len(nodes)), fixed)
    assert np.linalg.norm(fint[free]) <= 1e-8 * np.linalg.norm(fint[fixed])


def test_folded_field_is_never_written(tmp_path):
    from dataclasses import replace

    from solver.bundle import read_bundle, write_bundle

    from tests.factories import affine_case
    case = affine_case()
    fold = np.zeros((4, 3))
    fold[1, 0] = -2.0                      # vertex 1 pushed through the opposite face: det F = -1
    with pytest.raises(FoldedFieldError, match="never written as truth"):
        write_bundle(tmp_path / "test" / "fold.h5", replace(case, mesh_displacement=fold))
    assert not (tmp_path / "test" / "fold.h5").exists() and not list((tmp_path / "test").glob("*.tmp"))
    ok = write_bundle(tmp_path / "test" / "ok.h5", replace(case, mesh_model="neo-hookean"))
    assert read_bundle(ok).mesh_model == "neo-hookean"


def test_pressure_case_on_the_neo_hookean_path_uses_a_follower_load(monkeypatch):
    """exp2's bladder pressure, with a gradient over the wall, forced through the neo-Hookean path
    (threshold lowered): the mean pressure follows the deformed lumen surface and the drawn variation
    is a dead load, equilibrium holds with both (the gradient is kept), Newton converges without a
    failed step, and the two models' relative difference shrinks in proportion to the load."""
    from solver import modelswitch
    from solver.anatomy import build_anatomy
    from solver.levels import lame_per_element, solve_level
    from solver.scene import GridSpec, MeshSettings, Scene

    sc = Scene(case_id="nh-exp2", suite="tiny", grid=GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0)),
               mesh=MeshSettings(coarse_voxels=4, levels=[2.0], select_level=False),
               load={"kind": "pressure", "bladder_pressure_kPa": -0.45, "gradient_per_mm": (0.0, 0.015, -0.015)})
    sol = solve_level(sc, build_anatomy(sc), 2.0)
    monkeypatch.setattr(modelswitch, "STRAIN_THRESHOLD", -1.0)
    lam, mu = lame_per_element(sol.mesh, sc.materials)
    out, st = modelswitch.apply_model(sol, lam, mu, sc.solver_settings())
    assert st["model"] == "neo-hookean" and st["pressure_load"].startswith("follower")
    m = sol.mesh
    nh = NeoHookean(m.nodes, m.tets, lam, mu)
    from solver.hyperelastic import follower_pressure
    pf = sol.bc.face_pressure
    assert pf.shape == (len(m.faces["bladder_lumen"]),) and pf.min() < -0.45 * 1.2 and pf.max() > -0.45 * 0.8
    fi = nh.internal_force(nh.state(out.u))
    free = np.setdiff1d(np.arange(len(m.nodes)), sol.bc.fixed_nodes)
    faces = m.faces["bladder_lumen"]
    fe_mean, _ = follower_pressure(m.nodes, out.u, faces, float(pf.mean()))   # the mean follows the wall,
    fe = fe_mean + fem.pressure_load(m.nodes, faces, pf - pf.mean())           # the variation is a dead load
    R = (fi - fe).reshape(-1, 3)
    # the solver's own tolerance: rtol x (||reactions|| + ||f_ext||)
    scale = np.linalg.norm(fi.reshape(-1, 3)[sol.bc.fixed_nodes]) + np.linalg.norm(fe)
    assert np.linalg.norm(R[free]) <= 1e-8 * scale
    assert np.linalg.norm((fi - fe_mean).reshape(-1, 3)[free]) > 1e-2 * np.linalg.norm(fe)  # the variation counts
    info = st["nonlinear_solve"]
    assert info["failed_steps"] == 0 and max(r["newton_iterations"] for r in info["steps"]) <= 8, info["steps"]
    rel = np.linalg.norm(out.u - sol.u) / np.linalg.norm(sol.u)
    # a tenth of the pressure: the models' relative difference is first order in the load
    anat = build_anatomy(sc)
    small = solve_level(sc, anat, 2.0, load=sc.load.model_copy(update={"scale": 0.1}))
    out_s, _ = modelswitch.apply_model(small, lam, mu, sc.solver_settings())
    rel_s = np.linalg.norm(out_s.u - small.u) / np.linalg.norm(small.u)
    assert 5.0 < rel / rel_s < 20.0, (rel, rel_s)


def test_prescribed_data_that_folds_is_refused_before_newton():
    """Every node of a box prescribed, one of them pushed through its neighbours: the data alone
    fold elements no model can unfold, so the solve refuses at once with a clear error."""
    p, t = jittered_box(n=4)
    nh = NeoHookean(p, t, *fem.lame_parameters(30.0, 0.4))
    g = np.zeros_like(p)
    k = int(np.argmin(np.linalg.norm(p - 5.0, axis=1)))
    g[k] = [8.0, 0.0, 0.0]
    dofs = np.arange(p.size)
    assert fem.min_jacobian(p, t, g).min() <= 0
    with pytest.raises(FoldedFieldError, match="prescribed displacements alone fold"):
        solve_neo_hookean(nh, dofs, g.ravel(), g)


def _cube_star():
    """The 8 corners of [-1, 1]^3 and its centre (node 8), meshed as the 12 tets of the hull's
    triangles with the centre, each positively oriented."""
    from scipy.spatial import ConvexHull

    corners = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    p = np.vstack([corners, np.zeros(3)])
    t = np.array([[8, *f] for f in ConvexHull(corners).simplices])
    vol = np.einsum("ij,ij->i", p[t[:, 1]] - p[t[:, 0]], np.cross(p[t[:, 2]] - p[t[:, 0]], p[t[:, 3]] - p[t[:, 0]]))
    t[vol < 0] = t[vol < 0][:, [0, 2, 1, 3]]
    return p, t


def test_a_free_node_cornered_by_its_prescribed_neighbours_is_found_and_refused():
    """The cube's corners prescribed, its centre free. Any map of the corners with det > 0 (a rotation,
    a squash to a tenth, a shear) leaves the centre a place; the point reflection y = -x turns every
    face plane inside out, and the intersection of the planes' outer sides of a closed convex polytope
    is empty (its normals span space positively), so no place exists: the centre is reported, with all
    12 elements, and Newton refuses at once."""
    from solver.hyperelastic import infeasible_stars

    p, t = _cube_star()
    corners = np.arange(8)
    dofs = (3 * corners[:, None] + np.arange(3)).ravel()
    c, s = np.cos(1.0), np.sin(1.0)
    maps = {"rotation": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), "squash": np.diag([1.0, 1.0, 0.1]),
            "shear": np.array([[1.0, 2.5, 0], [0, 1, 0], [0, 0, 1]])}
    for name, A in maps.items():
        g = p[corners] @ A.T + [3.0, -2.0, 1.0] - p[corners]
        nodes, elems = infeasible_stars(p, t, dofs, g.ravel())
        assert nodes.size == 0 and elems.size == 0, name
    g = -2.0 * p[corners]
    nodes, elems = infeasible_stars(p, t, dofs, g.ravel())
    assert nodes.tolist() == [8] and elems.tolist() == list(range(12))
    # no element has all four nodes prescribed, so only the new check catches it
    nh = NeoHookean(p, t, *fem.lame_parameters(30.0, 0.4))
    with pytest.raises(FoldedFieldError, match="no place where their elements keep det F > 0"):
        solve_neo_hookean(nh, dofs, g.ravel(), np.zeros_like(p))


def test_infeasible_stars_agree_with_a_search_for_a_place():
    """Random motions of the cube's corners: a node reported cornered has no unfolded place on a dense
    grid over the deformed corners' box, and a node with such a place on the grid is never reported
    (both outcomes occur in the sample, so the check can fail either way)."""
    from solver.hyperelastic import infeasible_stars

    p, t = _cube_star()
    corners = np.arange(8)
    dofs = (3 * corners[:, None] + np.arange(3)).ravel()
    rng = np.random.default_rng(0)
    axis = np.linspace(0.0, 1.0, 41)
    outcomes = set()
    for _ in range(60):
        g = rng.normal(scale=0.9, size=(8, 3))
        y = p[corners] + g
        lo, hi = y.min(axis=0), y.max(axis=0)
        grid = lo + (hi - lo) * np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 1, 1, 3)
        Y = np.broadcast_to(np.vstack([y, np.zeros(3)])[t], (grid.shape[0], 12, 4, 3)).copy()
        Y[:, :, 0] = grid[:, :, 0]                     # node 8, the centre, is each tet's first node
        e1, e2, e3 = (Y[:, :, i] - Y[:, :, 0] for i in (1, 2, 3))
        v = np.einsum("pij,pij->pi", e1, np.cross(e2, e3))
        found = bool((v > 0).all(axis=1).any())
        cornered = infeasible_stars(p, t, dofs, g.ravel())[0].size > 0
        assert not (found and cornered)
        outcomes.add(cornered)
    assert outcomes == {True, False}
