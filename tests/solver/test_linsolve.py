"""solver.linsolve / solver.amg: the pieces of the elasticity solve, and the one private pyamg call."""
import inspect

import numpy as np
import pytest
import scipy.sparse as sp

from solver.amg import PYAMG_CYCLE, multigrid_cycle
from solver.linsolve import condense, iterate


@pytest.fixture(scope="module")
def hierarchy():
    import pyamg

    A = pyamg.gallery.poisson((40, 40), format="csr")
    return A, pyamg.smoothed_aggregation_solver(A, max_coarse=10)


def test_pyamg_still_has_the_private_cycle_we_call(hierarchy):
    # solver.amg calls pyamg's name-mangled MultilevelSolver.__solve(lvl, x, b, cycle, cycles_per_level)
    # because pyamg has no public single-cycle call. This fails when pyamg renames or re-signs it.
    _, ml = hierarchy
    fn = getattr(type(ml), PYAMG_CYCLE)
    assert list(inspect.signature(fn).parameters)[:6] == ["self", "lvl", "x", "b", "cycle", "cycles_per_level"]


@pytest.mark.parametrize("kind", ["V", "W"])
def test_the_private_cycle_is_pyamgs_public_preconditioner(hierarchy, kind):
    A, ml = hierarchy
    assert len(ml.levels) >= 2  # else multigrid_cycle takes the public path and this checks nothing
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    ours = multigrid_cycle(ml, kind) @ b
    public = ml.aspreconditioner(cycle=kind) @ b
    np.testing.assert_allclose(ours, public, rtol=1e-12, atol=1e-12 * np.abs(public).max())


def test_condense_lifts_dirichlet_values_and_iterate_meets_the_true_residual():
    # 1D Laplacian with u(0) = 1, u(n-1) = 3 and no load: the solution is the straight line.
    n = 50
    K = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")
    K[0, 0] = K[n - 1, n - 1] = 1.0
    cs = condense(K, np.zeros(n), [0, n - 1], [1.0, 3.0])
    assert cs.free.tolist() == list(range(1, n - 1)) and cs.n_orphan == 0
    x, iters = iterate(cs.A, cs.b, None, 1e-12 * np.linalg.norm(cs.b), 500)
    assert np.linalg.norm(cs.b - cs.A @ x) <= 1e-12 * np.linalg.norm(cs.b)
    np.testing.assert_allclose(x, np.linspace(1.0, 3.0, n)[1:-1], rtol=1e-9)
    assert 0 < iters <= n


def test_an_amg_setup_is_reproducible_and_leaves_the_global_generator_alone():
    """pyamg draws its spectral-radius estimates from numpy's global generator: without a fixed seed
    two setups of one matrix give different prolongators (and a Newton solve a different path)."""
    import pyamg

    from solver import fem
    from solver.amg import amg_hierarchy, node_blocked, rigid_body_modes
    from solver.linsolve import SolverSettings
    from tests.factories import jittered_box

    p, t = jittered_box(n=8)
    K = fem.assemble_elasticity(p, t, *fem.lame_parameters(10.0, 0.4))
    free = np.flatnonzero(np.repeat(p[:, 2] > 1e-9, 3))      # the bottom face fixed
    A = K[free][:, free].tocsr()
    B = rigid_body_modes(p)[free]
    s = SolverSettings(max_coarse=50)

    def prolongators(ml):
        return [lvl.P.toarray() for lvl in ml.levels[:-1]]

    unseeded = []
    for seed in (1, 2):
        np.random.seed(seed)
        unseeded.append(prolongators(pyamg.smoothed_aggregation_solver(
            sp.bsr_matrix(A, blocksize=(3, 3)), B=B, improve_candidates=None, max_coarse=50)))
    assert len(unseeded[0]) >= 1 and not np.array_equal(unseeded[0][0], unseeded[1][0])  # the randomness is real

    np.random.seed(5)
    want = np.random.rand(3)
    np.random.seed(5)
    ml1 = amg_hierarchy(A, B, s, node_blocked(free))
    assert np.array_equal(np.random.rand(3), want)          # the caller's draws are as without the setup
    np.random.seed(6)
    ml2 = amg_hierarchy(A, B, s, node_blocked(free))
    assert all(np.array_equal(a, b) for a, b in zip(prolongators(ml1), prolongators(ml2), strict=True))
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    assert np.array_equal(multigrid_cycle(ml1, "W") @ b, multigrid_cycle(ml2, "W") @ b)
