"""The Navier–Lamé inverse (benchmarks.methods.navier) on analytic fields."""
import numpy as np
import pytest

from benchmarks.methods import navier

SHAPE = (12, 10, 14)       # (Z, Y, X)
SPACING = (2.0, 3.0, 2.5)  # (x, y, z) mm


def _coords():
    nz, ny, nx = SHAPE
    L = [SPACING[0] * nx, SPACING[1] * ny, SPACING[2] * nz]
    x = (np.arange(nx) + 0.5) * SPACING[0]
    y = (np.arange(ny) + 0.5) * SPACING[1]
    z = (np.arange(nz) + 0.5) * SPACING[2]
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    return (X, Y, Z), L


def _mode_field(rng, n_modes=4):
    """A sum of sliding-wall modes with its analytic Navier–Lamé image -(μ∇²v + (λ+μ)∇∇·v)."""
    (X, Y, Z), L = _coords()
    mu, lam = 1.3, 2.1
    v = np.zeros(SHAPE + (3,))
    f = np.zeros(SHAPE + (3,))
    for _ in range(n_modes):
        n = rng.integers(1, 4, size=3)
        k = np.pi * n / np.asarray(L)
        V = rng.normal(size=3)
        s = [np.sin(k[0] * X), np.sin(k[1] * Y), np.sin(k[2] * Z)]
        c = [np.cos(k[0] * X), np.cos(k[1] * Y), np.cos(k[2] * Z)]
        basis = [s[0] * c[1] * c[2], c[0] * s[1] * c[2], c[0] * c[1] * s[2]]
        Lv = mu * (k @ k) * V + (lam + mu) * k * (k @ V)  # analytic symbol on this family
        for comp in range(3):
            v[..., comp] += V[comp] * basis[comp]
            f[..., comp] += Lv[comp] * basis[comp]
    return v, f, mu, lam


def test_solve_inverts_the_operator_on_analytic_modes():
    v, f, mu, lam = _mode_field(np.random.default_rng(0))
    got = navier.solve(f, SPACING, mu, lam)
    assert np.abs(got - v).max() < 1e-10 * np.abs(v).max()
    np.testing.assert_allclose(navier.apply(v, SPACING, mu, lam), f, atol=1e-9 * np.abs(f).max())


def _fd_operator(v, mu, lam):
    """-(μ∇²v + (λ+μ)∇(∇·v)) by central differences (interior voxels only meaningful)."""
    h = SPACING
    def d(a, comp):  # ∂/∂x_comp, index-frame component order x, y, z = array axes 2, 1, 0
        return np.gradient(a, h[comp], axis=2 - comp)
    div = sum(d(v[..., c], c) for c in range(3))
    out = np.empty_like(v)
    for c in range(3):
        lap = sum(d(d(v[..., c], a), a) for a in range(3))
        out[..., c] = -(mu * lap + (lam + mu) * d(div, c))
    return out


def _fd_residual(refine: int) -> tuple[float, float]:
    """Relative finite-difference PDE residual (central box) and relative wall value of v_x, for a
    smooth force on a fixed 42 x 30 x 36 mm box sampled ``refine`` times finer than (14, 10, 12)."""
    shape = tuple(n * refine for n in SHAPE)
    h = tuple(s / refine for s in SPACING)
    nz, ny, nx = shape
    x, y, z = ((np.arange(n) + 0.5) * hh for n, hh in ((nx, h[0]), (ny, h[1]), (nz, h[2])))
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    L = (nx * h[0], ny * h[1], nz * h[2])
    bump = np.exp(-((X - L[0] / 2) ** 2 + (Y - L[1] / 2) ** 2 + (Z - L[2] / 2) ** 2) / 60.0)
    f = np.stack([bump, -0.5 * bump, 0.3 * bump], axis=-1)
    v = navier.solve(f, h, 1.0, 1.0)

    def d(a, comp):
        return np.gradient(a, h[comp], axis=2 - comp)
    div = sum(d(v[..., c], c) for c in range(3))
    Lv = np.stack([-(sum(d(d(v[..., c], a), a) for a in range(3)) + 2.0 * d(div, c)) for c in range(3)], -1)
    box = tuple(slice(n // 4, n - n // 4) for n in shape)
    resid = np.abs(Lv[box] - f[box]).max() / np.abs(f).max()
    wall = np.abs(1.5 * v[:, :, 0, 0] - 0.5 * v[:, :, 1, 0]).max() / np.abs(v[..., 0]).max()
    return resid, wall


def test_solution_obeys_the_pde_by_finite_differences_at_second_order():
    """An independent check: the spectral solution satisfies the PDE discretised by central
    differences, with an error that falls ~4x per halving of h, and v_x vanishes at the x walls."""
    (r1, w1), (r2, w2) = _fd_residual(1), _fd_residual(2)
    assert r2 < 0.05 and r1 / r2 > 3.0
    assert w2 < 0.02 and w1 / w2 > 3.0


def test_no_wrap_around_a_force_at_one_wall_does_not_move_the_opposite_wall():
    f = np.zeros(SHAPE + (3,))
    f[:, :, :3, 1] = 1.0  # tangential push next to the x = 0 wall
    v = navier.solve(f, SPACING, 1.0, 1.0)
    near, far = np.abs(v[:, :, :3, 1]).mean(), np.abs(v[:, :, -3:, 1]).mean()
    assert far < 0.2 * near  # a periodic solver would make these equal-ish across the seam


def test_rejects_a_non_elliptic_operator():
    with pytest.raises(ValueError):
        navier.solve(np.zeros(SHAPE + (3,)), SPACING, mu=0.0)
