"""Verification checks at coarse levels (solver/sphere.py, solver/verify.py)."""
import argparse
import json

import numpy as np
import pytest

from solver import fem, sphere, verify


def test_octant_mesh_is_conforming_and_valid():
    m = sphere.octant_mesh(6, 3, 10.0, 20.0)
    q = fem.mesh_quality(m.nodes, m.tets)
    assert q["n_inverted"] == 0 and q["min_dihedral_deg"] > 10
    # conforming: every interior face is shared by exactly two tets, boundary faces by one,
    # and the boundary is the 2 spherical caps plus the 3 symmetry planes
    faces = np.sort(np.concatenate([m.tets[:, [1, 2, 3]], m.tets[:, [0, 2, 3]],
                                    m.tets[:, [0, 1, 3]], m.tets[:, [0, 1, 2]]]), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert set(np.unique(counts)) <= {1, 2}
    n_tris = 6 ** 2
    n_layers = 3
    assert (counts == 1).sum() == 2 * n_tris + 3 * 2 * 6 * n_layers
    r = np.linalg.norm(m.nodes, axis=1)
    assert np.isclose(r.min(), 10.0) and np.isclose(r.max(), 20.0)
    # inner faces lie on r = a and their normals point to the cavity
    assert np.allclose(np.linalg.norm(m.nodes[m.inner_faces], axis=2), 10.0)
    an = fem.face_area_normals(m.nodes, m.inner_faces)
    assert np.all(np.einsum("fa,fa->f", an, m.nodes[m.inner_faces].mean(axis=1)) < 0)
    for ax in range(3):
        assert np.all(m.nodes[m.symmetry[ax], ax] == 0.0) and len(m.symmetry[ax]) > 0


def test_lame_solution_is_exact_analytically():
    s = sphere.LameSphere(a=10.0, b=20.0, p=1.0, E=10.0, nu=0.3)
    lam, mu = fem.lame_parameters(s.E, s.nu)
    r = np.linspace(10.0, 20.0, 7)
    h = 1e-4
    ur = s.radial_displacement(r)
    dur = (s.radial_displacement(r + h) - s.radial_displacement(r - h)) / (2 * h)
    sig_rr = (lam + 2 * mu) * dur + 2 * lam * ur / r
    assert sig_rr[0] == pytest.approx(-s.p, rel=1e-6)   # inner pressure
    assert sig_rr[-1] == pytest.approx(0.0, abs=1e-6)   # traction-free outside


def test_l2_error_quadrature_is_exact_for_p1_fields():
    m = sphere.octant_mesh(4, 2)
    A = np.array([[0.1, 0.2, 0.0], [0.0, 0.1, 0.3], [0.2, 0.0, 0.1]])
    u = m.nodes @ A.T
    err, ref = sphere.l2_error(m.nodes, m.tets, u, lambda x: x @ A.T)
    assert err <= 1e-12 * ref
    # ||x||^2 over the polyhedral shell: compare with an independent per-tet Monte Carlo value
    err0, ref0 = sphere.l2_error(m.nodes, m.tets, np.zeros_like(u), lambda x: x)
    assert err0 == pytest.approx(ref0)
    rng = np.random.default_rng(0)
    p = m.nodes[m.tets]
    vol = np.abs(np.linalg.det(p[:, 1:] - p[:, :1])) / 6
    w = rng.dirichlet(np.ones(4), size=(len(m.tets), 4000))
    x = np.einsum("mqk,mka->mqa", w, p)
    mc = np.sqrt(np.sum(vol * np.mean(np.sum(x ** 2, axis=-1), axis=1)))
    assert ref0 == pytest.approx(mc, rel=2e-3)


def test_lame_converges_at_rate_two_on_coarse_levels():
    series = verify.lame_series(verify.QUICK_LEVELS, nu=0.3)
    errs = [r["l2_rel"] for r in series["levels"]]
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert series["rate"] >= verify.RATE_MIN
    assert series["rate"] <= 2.6   # not suspiciously super-convergent either
    assert errs[-1] < 0.04
    assert all(r["relative_residual"] <= 1e-8 for r in series["levels"])


def test_fitted_rate_recovers_known_slope():
    dofs = np.array([1e3, 8e3, 6.4e4])
    errs = 3.0 * dofs ** (-2.0 / 3.0)
    assert verify.fitted_rate(dofs, errs) == pytest.approx(2.0)


def test_patch_check_passes():
    c = verify.patch_check(seed=3)
    assert c.passed, c.figures
    assert c.figures["max_rel_error_interior"] <= 1e-9


def test_verify_command_json_quick(capsys, tmp_path):
    png = tmp_path / "lame.png"
    args = argparse.Namespace(json=True, quick=True, plot=str(png), experiments=False)
    rc = verify.verify_command(args)
    out = capsys.readouterr().out
    obj = json.loads(out)          # exactly one JSON object on stdout
    assert out.count("\n") == 1
    assert {c["name"] for c in obj["checks"]} == {"lame_sphere", "patch_test", "nh_patch_test", "nh_sphere",
                                                  "nh_small_load"}
    assert all({"name", "passed", "figures"} <= set(c) for c in obj["checks"])
    assert rc == (0 if obj["passed"] else 1)
    assert obj["passed"]
    assert png.stat().st_size > 10_000


def test_missing_experiments_do_not_count_as_passed(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_experiments(name, globals=None, locals=None, fromlist=(), level=0):
        if name == "solver" and fromlist and "experiments" in fromlist:
            raise ImportError("solver.experiments hidden for this test")
        return real_import(name, globals, locals, fromlist, level)

    monkeypatch.setattr(builtins, "__import__", no_experiments)
    checks = verify.experiment_checks(quick=True)
    assert [c.name for c in checks] == ["verification_experiment", "pelvis_convergence"]
    assert all(not c.passed and c.figures["status"] == "not available" for c in checks)


def test_p2_reference_relieves_locking_at_nu_049():
    s = sphere.LameSphere(nu=0.49)
    p1 = [verify.lame_level(n, s)["l2_rel"] for n in (6, 8)]
    p2 = [verify.lame_level_p2(n, s)["l2_rel"] for n in (6, 8)]
    assert p2[1] < p2[0]
    assert all(b < 0.5 * a for a, b in zip(p1, p2))   # P1 locks; P2 on the same mesh does far better


def test_neo_hookean_sphere_converges_to_the_bvp_reference_at_rate_two():
    from solver import nhverify
    res = nhverify.sphere(quick=True)
    errs = [r["l2_rel"] for r in res["levels"]]
    assert res["passed"] and all(b < a for a, b in zip(errs, errs[1:]))
    assert 1.8 <= res["rate"] <= 2.6
    assert res["inner_hoop_stretch"] > 1.2            # a large deformation, not the linear regime
    # the reference differs from Lame's linear solution by far more than the FE error
    lin = sphere.LameSphere(p=res["pressure_kPa"]).radial_displacement(10.0)
    assert res["inner_radial_displacement_mm"] > 1.5 * lin


def test_neo_hookean_bvp_reference_tends_to_lame_at_small_pressure():
    r = np.array([10.0, 14.0, 20.0])
    ratios = []
    for p in (1e-2, 5e-3):
        f = sphere.NeoHookeanSphere(p=p).radial_solution()
        ratios.append((f(r)[0] - r) / sphere.LameSphere(p=p).radial_displacement(r) - 1.0)
    assert np.all(np.abs(ratios[1]) < 5e-3)
    assert np.allclose(ratios[1], 0.5 * ratios[0], rtol=0.05)   # the difference is first order in p


def test_neo_hookean_patch_and_small_load_checks():
    from solver import nhverify
    p = nhverify.patch(seed=4)
    assert p["passed"] and p["max_rel_error_interior"] <= 1e-10 and p["newton_iterations"] >= 2
    s = nhverify.small_load()
    assert s["passed"] and 1.8 <= s["rate"] <= 2.2


def test_estimate_ratio_is_one_for_an_exact_geometric_contraction():
    """Level differences that contract by exactly F: the estimate of the finest level is its true
    error, the next difference is (1 - F) of it, so the verify ratio is 1 for any F, while the raw
    difference over the estimate is 1 - F (0.32 at the bladder pressure's F = 0.68)."""
    from solver.levels import level_estimates
    from solver.verify_truth import RATIO_RANGE, estimate_ratios

    for F in (0.21, 0.5, 0.68):
        d = [{"domain": {"mean": 0.4 * F ** j}, "prostate": {"mean": 1.3 * F ** j}} for j in range(3)]
        k = 2  # levels 0..2 solved (differences 0 and 1); the one-level-finer solve adds difference 2
        est = level_estimates(d[:2], [False] * 3, k, contraction=F)["regions"]
        truth = {r: d[2][r]["mean"] / (1.0 - F) for r in est}   # the sum of the differences still to come
        assert est == pytest.approx(truth, rel=1e-12)
        ratio, raw = estimate_ratios(est, {r: d[2][r]["mean"] for r in est}, F)
        assert ratio == pytest.approx({r: 1.0 for r in est}, rel=1e-12)
        assert raw == pytest.approx({r: 1.0 - F for r in est}, rel=1e-12)
        lo, hi = RATIO_RANGE
        # an estimator whose contraction is off by more than 2x fails the check
        bad, _ = estimate_ratios(est, {r: 2.5 * d[2][r]["mean"] for r in est}, F)
        assert all(not lo <= v <= hi for v in bad.values())


def test_estimate_ratio_takes_each_regions_contraction():
    from solver.levels import Contraction, level_estimates
    from solver.verify_truth import estimate_ratios
    Fs = {"domain": 0.2, "prostate": 0.6}
    d = [{r: {"mean": 0.4 * F ** j} for r, F in Fs.items()} for j in range(3)]
    C = Contraction("pressure", Fs, 0.6)
    est = level_estimates(d[:2], [False] * 3, 2, contraction=C)["regions"]
    ratio, raw = estimate_ratios(est, {r: d[2][r]["mean"] for r in est}, C)
    assert ratio == pytest.approx({r: 1.0 for r in Fs}, rel=1e-12)
    assert raw == pytest.approx({r: 1.0 - F for r, F in Fs.items()}, rel=1e-12)


def test_nh_path_check_solves_a_pressure_draw_both_ways_and_they_agree():
    """``physreg verify``'s nh_path on pelvis-quick c00-exp2 draw 2 (the draw whose two unseeded runs
    reached equilibria 3.2 mm apart): the shipped settings and a quasi-static path (steps <= 1/16)."""
    from solver import nhverify

    c = verify.path_check(quick=True)
    assert c.name == "nh_path" and c.passed, c.figures
    (row,) = c.figures["draws"]
    assert row["draw"] == 2 and row["dof"] > 100_000
    assert row["quasi_static"]["load_steps"] >= round(1 / nhverify.PATH_MAX_DT)   # it is quasi-static
    assert row["shipped"]["load_steps"] < row["quasi_static"]["load_steps"]        # and the shipped path is not
    assert c.figures["max_difference_mm"] == row["max_difference_mm"] <= nhverify.PATH_TOL_MM
    assert set(row["mean_difference_mm"]) >= {"domain", "prostate", "bladder", "rectum"}
