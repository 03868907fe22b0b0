"""pyamg smoothed aggregation for the condensed elasticity system: the rigid-body near-null space,
the hierarchy (node-blocked when whole nodes are free) and one multigrid cycle as a preconditioner."""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import scipy.sparse as sp


def rigid_body_modes(nodes) -> np.ndarray:
    """The 6 rigid-body modes (3N, 6), node-interleaved; rotations about the centroid."""
    x = np.asarray(nodes, dtype=np.float64)
    x = x - x.mean(axis=0)
    N = len(x)
    B = np.zeros((N, 3, 6))
    for c in range(3):
        B[:, c, c] = 1.0
    # rotations about z, x, y: omega x r
    B[:, 0, 3], B[:, 1, 3] = -x[:, 1], x[:, 0]
    B[:, 1, 4], B[:, 2, 4] = -x[:, 2], x[:, 1]
    B[:, 0, 5], B[:, 2, 5] = x[:, 2], -x[:, 0]
    return B.reshape(3 * N, 6)


def _to_tuple(opt):
    """pydantic turns tuples read from JSON into lists; pyamg wants (name, dict) tuples."""
    if isinstance(opt, list) and len(opt) == 2 and isinstance(opt[0], str):
        return (opt[0], opt[1])
    return opt


def node_blocked(free: np.ndarray) -> bool:
    """True when the free dofs are whole nodes (all 3 components), in node order."""
    if len(free) == 0 or len(free) % 3:
        return False
    f = free.reshape(-1, 3)
    return bool(np.all(f[:, 0] % 3 == 0) and np.all(f[:, 1] == f[:, 0] + 1) and np.all(f[:, 2] == f[:, 0] + 2))


def _to_candidates(opt):
    if opt is None:
        return None
    return [_to_tuple(o) if o is not None else None for o in opt] if isinstance(opt, (list, tuple)) and not (
        len(opt) == 2 and isinstance(opt[0], str)) else _to_tuple(opt)


# pyamg has no public call for one cycle; this is MultilevelSolver.__solve (name-mangled), pyamg >= 4.
# tests/solver/test_linsolve.py fails when pyamg renames it or changes its signature or its result.
PYAMG_CYCLE = "_MultilevelSolver__solve"


def multigrid_cycle(ml, kind: str = "V"):
    """One multigrid cycle (V or W) from a zero guess, as a LinearOperator (n, n) on the fine level.

    Why a private call: pyamg's public ``aspreconditioner`` runs ``solve(maxiter=1)``, which also
    computes two fine-level residual norms per application that a preconditioner does not need.
    This calls the cycle itself (``PYAMG_CYCLE``) and falls back to ``aspreconditioner``, which gives
    the same operator, when pyamg no longer has it or the hierarchy has a single level.
    """
    from scipy.sparse.linalg import LinearOperator

    cycle = getattr(ml, PYAMG_CYCLE, None)
    if cycle is None or len(ml.levels) < 2:
        return ml.aspreconditioner(cycle=kind)

    def apply(b):
        b = np.ravel(b)
        x = np.zeros_like(b)
        cycle(0, x, b, kind, 1)  # (level, x in/out, b, cycle, cycles_per_level)
        return x

    n = ml.levels[0].A.shape[0]
    return LinearOperator((n, n), matvec=apply, dtype=np.float64)


# pyamg estimates spectral radii (for the prolongation smoother's weight) from numpy's global random
# generator, so two setups of one matrix differ and so do CG's iterates ("for precise reproducibility,
# set numpy.random.seed", pyamg.aggregation.smooth). A neo-Hookean pressure case is sensitive to that:
# pelvis-quick c00-exp2 load draw 2, solved twice with the same settings, took 14 and 26 Newton
# iterations and reached two equilibria up to 3.2 mm apart (the second 6.7 mJ higher in energy). Each
# setup draws from this seed, and the caller's global generator is left as it was.
AMG_SEED = 20081  # any fixed value


@contextmanager
def _seeded_global_random(seed: int):
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def amg_hierarchy(A, B, settings, blocked: bool):
    """pyamg smoothed-aggregation hierarchy of the condensed SPD matrix A with near-null space B
    (settings: a linsolve.SolverSettings; not imported here, so the two modules form no cycle).

    When whole nodes are free (``blocked``), the free dofs keep the 3x3 node blocks: the setup then
    aggregates nodes (BSR input), which is faster, and the fine-level smoother still runs on
    the CSR matrix (pointwise Gauss-Seidel, faster than pyamg's BSR kernels). The same A gives the
    same hierarchy every time (``AMG_SEED``).
    """
    import pyamg

    A_setup = sp.bsr_matrix(A, blocksize=(3, 3)) if blocked else A
    with _seeded_global_random(AMG_SEED):
        ml = pyamg.smoothed_aggregation_solver(
            A_setup, B=B, strength=_to_tuple(settings.strength), aggregate=_to_tuple(settings.aggregate),
            smooth=_to_tuple(settings.smooth), presmoother=_to_tuple(settings.presmoother),
            postsmoother=_to_tuple(settings.postsmoother), max_levels=settings.max_levels,
            improve_candidates=_to_candidates(settings.improve_candidates),
            max_coarse=settings.max_coarse, coarse_solver=settings.coarse_solver)
        if blocked:
            from pyamg.relaxation.smoothing import change_smoothers

            ml.levels[0].A = A
            change_smoothers(ml, _to_tuple(settings.presmoother), _to_tuple(settings.postsmoother))
    return ml


def preconditioner(ml, settings):
    """The multigrid cycle of ``settings.cycle`` as a linear operator (zero initial guess)."""
    return multigrid_cycle(ml, settings.cycle)
