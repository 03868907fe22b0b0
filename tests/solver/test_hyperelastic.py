"""Neo-Hookean P1 kernel (solver/hyperelastic.py): scikit-fem forms, finite differences, small-strain limit."""
import numpy as np
import pytest
from skfem import Basis, BilinearForm, ElementTetP1, ElementVector, LinearForm, MeshTet, asm
from skfem.helpers import ddot, det, grad, inv, mul, transpose

from solver import fem
from solver.hyperelastic import (FoldedFieldError, NeoHookean, cavity_volume, closed_surface, follower_pressure,
                                 require_unfolded)

from tests.factories import box_surface, jittered_box


def _field(p, amp=0.15, seed=2):
    """A smooth, clearly nonlinear displacement (mm) with every det F well above 0."""
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(3, 3)) * 0.3
    return amp * 10.0 * np.sin(p @ k / 10.0 + rng.uniform(0, 6, 3))


def _skfem_forms(p, t, lam, mu, u):
    """Residual and tangent of the same energy by scikit-fem's generic forms (quadrature, helpers)."""
    mesh = MeshTet(p.T.copy(), np.asarray(t, dtype=np.int64).T.copy(), sort_t=False)
    basis = Basis(mesh, ElementVector(ElementTetP1()), intorder=1)
    I = np.eye(3)[:, :, None, None]

    def kin(w):
        F = grad(w["u"]) + I
        J = det(F)
        return F, J, transpose(inv(F))

    @LinearForm
    def residual(v, w):
        F, J, FiT = kin(w)
        P = mu * F + (lam * np.log(J) - mu) * FiT
        return ddot(P, grad(v))

    @BilinearForm
    def tangent(du, v, w):
        F, J, FiT = kin(w)
        Fi = transpose(FiT)
        dF = grad(du)
        dP = (mu * dF + lam * np.einsum("ii...->...", mul(Fi, dF)) * FiT
              - (lam * np.log(J) - mu) * mul(FiT, mul(transpose(dF), FiT)))
        return ddot(dP, grad(v))

    uh = basis.interpolate(u.ravel())
    return asm(residual, basis, u=uh), asm(tangent, basis, u=uh).tocsr()


def test_residual_and_tangent_equal_scikit_fem_forms():
    p, t = jittered_box(n=4)
    lam, mu = fem.lame_parameters(30.0, 0.4)
    u = _field(p)
    nh = NeoHookean(p, t, lam, mu)
    st = nh.state(u)
    assert st.J.min() > 0.3 and np.abs(st.lnJ).max() > 0.05    # far from the linear regime
    r_ref, K_ref = _skfem_forms(p, t, lam, mu, u)
    r, K = nh.internal_force(st), nh.tangent(st)
    assert np.abs(r - r_ref).max() <= 1e-11 * np.abs(r_ref).max()
    assert abs(K - K_ref).max() <= 1e-11 * abs(K_ref).max()
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()


def test_force_is_energy_gradient_and_tangent_is_force_derivative():
    p, t = jittered_box(n=4, seed=5)
    rng = np.random.default_rng(3)
    lam, mu = rng.uniform(5, 80, len(t)), rng.uniform(1, 20, len(t))
    nh = NeoHookean(p, t, lam, mu)
    u = _field(p, seed=7).ravel()
    st = nh.state(u)
    f, K = nh.internal_force(st), nh.tangent(st)
    d = rng.normal(size=u.shape)
    d /= np.linalg.norm(d)
    errs = []
    for h in (1e-2, 5e-3):   # central differences: error O(h^2), so halving h quarters it
        e_fd = (nh.energy(nh.state(u + h * d)) - nh.energy(nh.state(u - h * d))) / (2 * h)
        f_fd = (nh.internal_force(nh.state(u + h * d)) - nh.internal_force(nh.state(u - h * d))) / (2 * h)
        errs.append((abs(e_fd - f @ d) / abs(f @ d), np.linalg.norm(f_fd - K @ d) / np.linalg.norm(K @ d)))
    for k in range(2):
        assert errs[1][k] < 1e-4
        assert errs[1][k] < 0.35 * errs[0][k]          # second-order agreement: the derivative is right


def test_tangent_at_rest_is_the_linear_stiffness_and_rest_is_stress_free():
    p, t = jittered_box(n=4)
    lam, mu = fem.lame_parameters(30.0, 0.45)
    nh = NeoHookean(p, t, lam, mu)
    st = nh.state(np.zeros_like(p))
    K_lin = fem.assemble_elasticity(p, t, lam, mu)
    assert abs(nh.tangent(st) - K_lin).max() <= 1e-13 * abs(K_lin).max()
    assert np.abs(nh.internal_force(st)).max() == 0.0 and nh.energy(st) == 0.0


def test_rigid_rotation_is_stress_free():
    p, t = jittered_box(n=4)
    nh = NeoHookean(p, t, *fem.lame_parameters(30.0, 0.4))
    c, s = np.cos(0.9), np.sin(0.9)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    u = p @ R.T - p + np.array([3.0, -1.0, 2.0])
    st = nh.state(u)
    assert np.abs(nh.internal_force(st)).max() <= 1e-12 * 30.0 * 10.0 ** 2
    assert abs(nh.energy(st)) <= 1e-10


def test_follower_pressure_force_and_stiffness():
    p, t = jittered_box(n=4)
    faces = box_surface(p, t)
    u = _field(p, amp=0.1)
    f, Kp = follower_pressure(p, u, faces, 2.0)
    assert np.allclose(f, fem.pressure_load(p + u, faces, 2.0))      # the load on the deformed surface
    assert np.abs(f.reshape(-1, 3).sum(axis=0)).max() <= 1e-10 * np.abs(f).max()  # closed: no net force
    rng = np.random.default_rng(0)
    d = rng.normal(size=u.size)
    h = 1e-6
    fd = (follower_pressure(p, u.ravel() + h * d, faces, 2.0)[0] - follower_pressure(p, u.ravel() - h * d, faces, 2.0)[0]) / (2 * h)
    # on a closed surface the load stiffness is symmetric, so the symmetrized matrix is exact
    assert np.linalg.norm(-fd - Kp @ d) <= 1e-7 * np.linalg.norm(fd)


def test_follower_pressure_per_face():
    """A pressure that varies over the wall: the force is the per-face load on the deformed surface,
    linear in the pressure, and the returned matrix is the symmetric part of -df/du (checked by
    central differences in two random directions)."""
    p, t = jittered_box(n=4)
    faces = box_surface(p, t)
    u = _field(p, amp=0.1)
    c = p[faces].mean(axis=1)
    pf = 2.0 * (1.0 + 0.05 * (c[:, 0] - 5.0))
    f, Kp = follower_pressure(p, u, faces, pf)
    assert np.allclose(f, fem.pressure_load(p + u, faces, pf))
    f1, _ = follower_pressure(p, u, faces, 2.0)
    f2, _ = follower_pressure(p, u, faces, pf - 2.0)
    assert np.allclose(f, f1 + f2, rtol=0, atol=1e-12 * np.abs(f).max())
    assert not np.allclose(f, follower_pressure(p, u, faces, float(pf.mean()))[0])  # the variation counts
    rng = np.random.default_rng(1)
    d1, d2 = rng.normal(size=u.size), rng.normal(size=u.size)
    h = 1e-6

    def jac(d):  # -df/du d by central differences
        return -(follower_pressure(p, u.ravel() + h * d, faces, pf)[0]
                 - follower_pressure(p, u.ravel() - h * d, faces, pf)[0]) / (2 * h)
    sym = 0.5 * (d1 @ jac(d2) + d2 @ jac(d1))
    assert abs(d1 @ (Kp @ d2) - sym) <= 1e-7 * abs(sym)
    with pytest.raises(ValueError, match="pressure per face"):
        follower_pressure(p, u, faces, pf[:-1])


def test_cavity_volume_is_the_potential_of_a_uniform_follower_pressure():
    """On a closed surface, f = p dV/du (central differences in two directions): a uniform follower
    pressure is conservative, so Newton's line search may use the total energy. The volume is exact
    for a rigid motion and for the rest box (its faces' normals point into it, so it is the cavity: V = its volume)."""
    p, t = jittered_box(n=4)
    faces = box_surface(p, t)
    assert closed_surface(faces) and not closed_surface(faces[1:])
    vol = np.abs(np.einsum("ia,ia->i", np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), p[t[:, 3]] - p[t[:, 0]])).sum() / 6
    assert cavity_volume(p, np.zeros_like(p), faces) == pytest.approx(vol, rel=1e-12)
    c, s_ = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    assert cavity_volume(p, p @ rot.T + 3.0 - p, faces) == pytest.approx(vol, rel=1e-12)
    u = _field(p, amp=0.1)
    f, _ = follower_pressure(p, u, faces, 1.0)
    h = 1e-6
    for d in np.random.default_rng(3).normal(size=(2, u.size)):
        dV = (cavity_volume(p, u.ravel() + h * d, faces) - cavity_volume(p, u.ravel() - h * d, faces)) / (2 * h)
        assert dV == pytest.approx(f @ d, rel=1e-7)


def test_folded_field_is_refused():
    p, t = jittered_box(n=4)
    fold = np.zeros_like(p)
    fold[:, 0] = -2.0 * p[:, 0]
    with pytest.raises(FoldedFieldError, match="det F <= 0"):
        require_unfolded(p, t, fold)
    assert require_unfolded(p, t, _field(p)) > 0
    nh = NeoHookean(p, t, *fem.lame_parameters(30.0, 0.4))
    assert nh.energy(nh.state(fold)) == float("inf")
