"""P1 elasticity kernel, loads, solver paths and mesh checks (solver/fem.py)."""
import numpy as np
import pytest
from skfem import Basis, ElementTetP1, ElementVector, MeshTet

from solver import fem
from tests.factories import jittered_box


def boundary_nodes(p, size=10.0):
    return np.flatnonzero(np.any((p < 1e-9) | (p > size - 1e-9), axis=1))


def test_dof_ordering_matches_skfem():
    m = MeshTet.init_tensor(*[np.linspace(0, 1, 3)] * 3)
    basis = Basis(m, ElementVector(ElementTetP1()))
    nodes = np.arange(m.p.shape[1])
    for c in range(3):
        np.testing.assert_array_equal(basis.nodal_dofs[c], 3 * nodes + c)


def test_assembly_equals_skfem_per_element_materials():
    p, t = jittered_box(n=5)
    rng = np.random.default_rng(1)
    lam = rng.uniform(1.0, 50.0, len(t))
    mu = rng.uniform(0.3, 15.0, len(t))
    K = fem.assemble_elasticity(p, t, lam, mu)
    K_ref = fem.assemble_elasticity_skfem(p, t, lam, mu)
    assert K.shape == (3 * len(p), 3 * len(p))
    assert abs(K - K_ref).max() <= 1e-12 * abs(K_ref).max()
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    # the dense element blocks agree with the same operator on a single element
    e = 4
    Ke = fem.element_stiffness_blocks(p, t[e:e + 1], lam[e:e + 1], mu[e:e + 1])[0]
    K1 = fem.assemble_elasticity_skfem(p, t[e:e + 1], lam[e:e + 1], mu[e:e + 1]).toarray()
    dofs = (3 * t[e][:, None] + np.arange(3)).ravel()
    np.testing.assert_allclose(Ke.transpose(0, 2, 1, 3).reshape(12, 12), K1[np.ix_(dofs, dofs)],
                               atol=1e-12 * np.abs(K1).max())


def test_rigid_body_modes_are_in_the_kernel():
    p, t = jittered_box(n=4)
    K = fem.assemble_elasticity(p, t, *fem.lame_parameters(40.0, 0.4))
    B = fem.rigid_body_modes(p)
    assert B.shape == (3 * len(p), 6)
    assert np.linalg.matrix_rank(B) == 6
    assert abs(K @ B).max() <= 1e-12 * abs(K).max() * np.abs(B).max()
    # a non-rigid (stretch) mode is not in the kernel
    stretch = np.zeros((len(p), 3))
    stretch[:, 0] = p[:, 0]
    assert abs(K @ stretch.ravel()).max() > 1e-3 * abs(K).max()


def test_patch_test_linear_field_reproduced():
    p, t = jittered_box(n=5, jitter=0.3, seed=3)
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3)) * 0.01
    c = rng.normal(size=3)
    u_exact = p @ A.T + c
    K = fem.assemble_elasticity(p, t, *fem.lame_parameters(12.0, 0.3))
    bnd = boundary_nodes(p)
    fixed = (3 * bnd[:, None] + np.arange(3)).ravel()
    u, info = fem.solve_elasticity(K, np.zeros(3 * len(p)), fixed, u_exact[bnd].ravel(),
                                   fem.SolverSettings(tol=1e-12), nodes=p)
    assert info.converged and info.relative_residual <= 1e-12
    assert np.abs(u - u_exact).max() <= 1e-9 * np.abs(u_exact).max()


def _box_problem(n=7):
    p, t = jittered_box(n=n, size=50.0, jitter=0.15)
    cen = p[t].mean(axis=1)
    inc = np.linalg.norm(cen - 25.0, axis=1) < 12.0
    lam, mu = fem.lame_parameters(np.where(inc, 40.0, 1.0), np.where(inc, 0.4, 0.35))
    K = fem.assemble_elasticity(p, t, lam, mu)
    bot = np.flatnonzero(p[:, 2] < 1e-9)
    top = np.flatnonzero(p[:, 2] > 50.0 - 1e-9)
    fixed = np.r_[3 * bot, 3 * bot + 1, 3 * bot + 2, 3 * top + 2]
    vals = np.r_[np.zeros(3 * len(bot)), np.full(len(top), -2.0)]
    return p, t, K, fixed, vals


def test_solver_methods_agree_and_report_true_residual():
    p, t, K, fixed, vals = _box_problem()
    f = np.zeros(K.shape[0])
    sols = {}
    for method in ("amg-cg", "jacobi-cg", "direct"):
        u, info = fem.solve_elasticity(K, f, fixed, vals, fem.SolverSettings(method=method, tol=1e-10), nodes=p)
        # recompute the residual independently
        free = np.setdiff1d(np.arange(K.shape[0]), fixed)
        r = (f - K @ u.ravel())[free]
        b = (f - K[:, fixed] @ vals)[free]
        assert info.relative_residual == pytest.approx(np.linalg.norm(r) / np.linalg.norm(b), rel=1e-6, abs=1e-14)
        assert info.converged and info.relative_residual <= 1e-10
        np.testing.assert_allclose(u.ravel()[fixed], vals)
        sols[method] = u
    scale = np.abs(sols["direct"]).max()
    for m in ("amg-cg", "jacobi-cg"):
        assert np.abs(sols[m] - sols["direct"]).max() <= 1e-6 * scale
    _, info = fem.solve_elasticity(K, f, fixed, vals, fem.SolverSettings(tol=1e-10), nodes=p)
    assert info.iterations < 60 and info.amg_levels >= 2
    uw, iw = fem.solve_elasticity(K, f, fixed, vals, fem.SolverSettings(tol=1e-10, cycle="V"), nodes=p)
    assert iw.converged and iw.iterations >= info.iterations   # W (default) needs no more than V
    assert np.abs(uw - sols["direct"]).max() <= 1e-6 * scale
    assert not info.amg_node_blocks   # top nodes fix only u_z: scalar setup path
    # fixing whole nodes takes the node-block setup path, with the same answer as LU
    top = np.flatnonzero(p[:, 2] > 50.0 - 1e-9)
    bot = np.flatnonzero(p[:, 2] < 1e-9)
    nodes_fixed = np.r_[bot, top]
    fx = (3 * nodes_fixed[:, None] + np.arange(3)).ravel()
    vx = np.zeros((len(nodes_fixed), 3))
    vx[len(bot):, 2] = -2.0
    vx[len(bot):, 0] = 0.5
    u1, i1 = fem.solve_elasticity(K, f, fx, vx.ravel(), fem.SolverSettings(tol=1e-10), nodes=p)
    ud, _ = fem.solve_elasticity(K, f, fx, vx.ravel(), fem.SolverSettings(method="direct"), nodes=p)
    assert i1.amg_node_blocks and i1.converged
    assert np.abs(u1 - ud).max() <= 1e-6 * np.abs(ud).max()


@pytest.mark.parametrize("method", ["amg-cg", "jacobi-cg"])
def test_non_convergence_raises(method):
    p, t, K, fixed, vals = _box_problem()
    settings = fem.SolverSettings(method=method, maxiter=2, tol=1e-10)
    with pytest.raises(fem.ConvergenceError) as exc:
        fem.solve_elasticity(K, np.zeros(K.shape[0]), fixed, vals, settings, nodes=p)
    info = exc.value.info
    assert not info.converged
    assert info.iterations <= 2
    assert info.relative_residual > 1e-10
    assert "did not converge" in str(exc.value)


def test_settings_round_trip_as_plain_data():
    s = fem.SolverSettings(max_coarse=300)
    s2 = fem.SolverSettings.model_validate_json(s.model_dump_json())
    p, t, K, fixed, vals = _box_problem(n=5)
    u1, _ = fem.solve_elasticity(K, np.zeros(K.shape[0]), fixed, vals, s, nodes=p)
    u2, _ = fem.solve_elasticity(K, np.zeros(K.shape[0]), fixed, vals, s2, nodes=p)
    np.testing.assert_allclose(u1, u2, rtol=1e-9, atol=1e-12)
    with pytest.raises(Exception):
        fem.SolverSettings(method="gmres")


def _cube_surface():
    m = MeshTet.init_tensor(*[np.linspace(0, 2, 4)] * 3)
    p, t = m.p.T, fem.orient_tets(m.p.T, m.t.T)
    faces = []
    for tet in t:
        for opp in range(4):
            f = [v for k, v in enumerate(tet) if k != opp]
            faces.append((tuple(sorted(f)), f, tet[opp]))
    from collections import Counter
    cnt = Counter(k for k, _, _ in faces)
    out = []
    for key, f, opp in faces:
        if cnt[key] == 1:
            a, b, c = p[f]
            n = np.cross(b - a, c - a)
            if n @ (p[opp] - a) > 0:  # make the normal point away from the tet (outward)
                f = [f[0], f[2], f[1]]
            out.append(f)
    return p, np.array(out)


def test_pressure_load_total_force_and_sign():
    p, faces = _cube_surface()
    an = fem.face_area_normals(p, faces)
    assert np.isclose(np.linalg.norm(an, axis=1).sum(), 6 * 4.0)  # surface area of a 2 mm cube
    f = fem.pressure_load(p, faces, 3.0).reshape(-1, 3)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-12)  # closed surface: no net force
    top = faces[np.all(p[faces][:, :, 2] > 2 - 1e-9, axis=1)]
    ft = fem.pressure_load(p, top, 3.0).reshape(-1, 3)
    np.testing.assert_allclose(ft.sum(axis=0), -3.0 * fem.face_area_normals(p, top).sum(axis=0), atol=1e-12)
    np.testing.assert_allclose(ft.sum(axis=0), [0.0, 0.0, -3.0 * 4.0], atol=1e-12)  # pushes into the solid
    # per-face pressure, and the consistent load is area/3 per vertex
    pf = np.linspace(1, 2, len(top))
    fp = fem.pressure_load(p, top, pf).reshape(-1, 3)
    np.testing.assert_allclose(fp.sum(axis=0), -(pf[:, None] * fem.face_area_normals(p, top)).sum(axis=0))


def test_mesh_quality_regular_and_inverted():
    reg = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    q = fem.mesh_quality(reg, np.array([[0, 1, 2, 3]]))
    tet = fem.orient_tets(reg, np.array([[0, 1, 2, 3]]))
    q = fem.mesh_quality(reg, tet)
    assert q["n_inverted"] == 0
    assert q["min_radius_ratio"] == pytest.approx(1.0)
    assert q["min_dihedral_deg"] == pytest.approx(np.degrees(np.arccos(1 / 3)))
    flipped = tet[:, [0, 1, 3, 2]]
    assert fem.mesh_quality(reg, flipped)["n_inverted"] == 1
    p, t = jittered_box(n=4)
    qb = fem.mesh_quality(p, t)
    assert qb["n_inverted"] == 0 and 0 < qb["min_radius_ratio"] < 1
    assert 0 < qb["min_dihedral_deg"] < 70.53 < qb["max_dihedral_deg"] < 180
    assert qb["volume_mm3"] == pytest.approx(1000.0)


def test_min_jacobian_affine_and_fold():
    p, t = jittered_box(n=4)
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.2]])
    u = p @ A.T - p
    np.testing.assert_allclose(fem.min_jacobian(p, t, u), np.linalg.det(A))
    fold = np.zeros_like(p)
    fold[:, 0] = -2.0 * p[:, 0]  # x -> -x: every element inverted
    assert np.all(fem.min_jacobian(p, t, fold) < 0)


def test_lame_parameters_and_locking_warning():
    lam, mu = fem.lame_parameters(40.0, 0.4)
    assert lam == pytest.approx(40 * 0.4 / (1.4 * 0.2)) and mu == pytest.approx(40 / 2.8)
    lam_a, mu_a = fem.lame_parameters(np.array([1.0, 40.0]), np.array([0.35, 0.4]))
    assert lam_a.shape == (2,)
    assert fem.locking_warning([0.35, 0.4]) is None
    w = fem.locking_warning([0.3, 0.49])
    assert w is not None and "0.490" in w and "lock" in w
    with pytest.raises(ValueError):
        fem.lame_parameters(1.0, 0.5)


def test_pattern_reuse_and_input_validation():
    p, t = jittered_box(n=4)
    pat = fem.sparsity_pattern(t, len(p))
    rng = np.random.default_rng(2)
    lam, mu = rng.uniform(1, 5, len(t)), rng.uniform(1, 5, len(t))
    K1 = fem.assemble_elasticity(p, t.astype(np.int32), lam, mu, pattern=pat)
    K2 = fem.assemble_elasticity(p, t, lam, mu)
    assert abs(K1 - K2).max() == 0.0
    # each row block couples a node with exactly its mesh neighbours (and itself)
    nb = {i: set() for i in range(len(p))}
    for tet in t:
        for i in tet:
            nb[i].update(tet)
    assert all(pat.indptr[i + 1] - pat.indptr[i] == len(nb[i]) for i in range(len(p)))
    with pytest.raises(ValueError, match="one value per element"):
        fem.assemble_elasticity(p, t, lam[:-1], mu)


def test_mesh_quality_matches_direct_geometry():
    p, t = jittered_box(n=5, jitter=0.25, seed=5)
    q = fem.mesh_quality(p, t)
    X = p[t]
    angles, ratios = [], []
    for x in X:  # straightforward per-tet geometry: face normals by cross products, circumsphere by solve
        faces = [(1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)]
        nrm = []
        for k, f in enumerate(faces):
            n = np.cross(x[f[1]] - x[f[0]], x[f[2]] - x[f[0]])
            if n @ (x[k] - x[f[0]]) > 0:
                n = -n   # outward
            nrm.append(n / np.linalg.norm(n))
        for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
            k, l = sorted(set(range(4)) - {i, j})
            angles.append(np.degrees(np.pi - np.arccos(np.clip(nrm[k] @ nrm[l], -1, 1))))
        D = x[1:] - x[0]
        c = np.linalg.solve(D, 0.5 * (D ** 2).sum(axis=1))
        V = abs(np.linalg.det(D)) / 6
        area = sum(0.5 * np.linalg.norm(np.cross(x[f[1]] - x[f[0]], x[f[2]] - x[f[0]])) for f in faces)
        ratios.append(3 * (3 * V / area) / np.linalg.norm(c))
    assert q["min_dihedral_deg"] == pytest.approx(min(angles), abs=1e-9)
    assert q["max_dihedral_deg"] == pytest.approx(max(angles), abs=1e-9)
    assert q["min_radius_ratio"] == pytest.approx(min(ratios), rel=1e-9)
    assert q["mean_radius_ratio"] == pytest.approx(np.mean(ratios), rel=1e-9)


def test_orphan_nodes_are_held_and_reported():
    p, t, K, fixed, vals = _box_problem(n=5)
    p2 = np.vstack([p, [[100.0, 100.0, 100.0]]])      # a node that belongs to no element
    lam, mu = fem.lame_parameters(1.0, 0.3)
    K2 = fem.assemble_elasticity(p2, t, lam, mu)
    u, info = fem.solve_elasticity(K2, np.zeros(K2.shape[0]), fixed, vals, nodes=p2)
    assert info.n_orphan_dofs == 3 and info.converged
    np.testing.assert_array_equal(u[-1], 0.0)
    u_ref, _ = fem.solve_elasticity(fem.assemble_elasticity(p, t, lam, mu), np.zeros(K.shape[0]), fixed, vals,
                                    nodes=p)
    np.testing.assert_allclose(u[:-1], u_ref, rtol=1e-6, atol=1e-9)
