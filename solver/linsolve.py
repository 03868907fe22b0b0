"""Linear solve of the condensed elasticity system: AMG-preconditioned CG (pyamg smoothed
aggregation, 6 rigid-body modes as near-null space), Jacobi-CG, or a direct LU, with the true
residual recomputed after the solve and a ConvergenceError when it is not reached."""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
from pydantic import BaseModel, ConfigDict

log = logging.getLogger(__name__)


def single_thread_blas():
    """Context that limits BLAS to one thread (threadpoolctl; a no-op when it is missing).

    The solver's BLAS work is level-1 (dots, norms in CG and pyamg) on vectors of 1e4-1e6
    entries, where OpenBLAS threads gain little and, on a loaded 2-core machine, made the
    AMG setup + solve 2.5x slower (measured at 100k DOF: 1.9 s with 1 thread, 4.3-5.2 s with 2).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional speed-up only
        from contextlib import nullcontext
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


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


class SolverSettings(BaseModel):
    """Linear solver settings, plain data so each case can record them."""
    model_config = ConfigDict(extra="forbid")

    method: Literal["amg-cg", "jacobi-cg", "direct"] = "amg-cg"
    tol: float = 1e-8            # on the true relative residual ||f - K u|| / ||f|| over free dofs
    maxiter: int = 1000
    # pyamg smoothed_aggregation_solver options
    strength: Any = ("symmetric", {"theta": 0.0})
    aggregate: Any = "standard"
    smooth: Any = ("jacobi", {"omega": 4.0 / 3.0})
    presmoother: Any = ("block_gauss_seidel", {"sweep": "symmetric"})
    postsmoother: Any = ("block_gauss_seidel", {"sweep": "symmetric"})
    # the rigid-body modes are the exact near-null space, so pyamg's default smoothing of the
    # candidates (4 block Gauss-Seidel sweeps on 6 vectors) is skipped: -30 % setup, +1 iteration
    improve_candidates: Any = None
    max_levels: int = 10
    max_coarse: int = 500
    coarse_solver: str = "splu"
    # W-cycles: at 1M DOF 22 iterations / 27 s against 29 / 31 s for V (box benchmark, measured here)
    cycle: Literal["V", "W"] = "W"
    use_rigid_body_modes: bool = True


@dataclass
class SolveInfo:
    """What a solve did. ``relative_residual`` is the true ||b - A u_f|| / ||b|| of the condensed
    system, recomputed from the returned solution, with b = f_f - K_fd u_d the free-dof load
    including the Dirichlet lift (so it is defined for purely displacement-driven cases, f = 0);
    it equals ||(f - K u)_free|| / ||b||. ``times`` has condense, amg_setup, solve, total (s)."""
    n_dof: int
    n_free: int
    iterations: int
    relative_residual: float
    converged: bool
    times: dict[str, float] = field(default_factory=dict)
    method: str = "amg-cg"
    amg_levels: int = 0
    amg_operator_complexity: float = 0.0
    amg_node_blocks: bool = False
    n_orphan_dofs: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


class ConvergenceError(RuntimeError):
    """The linear solve did not reach the requested true residual within maxiter iterations."""

    def __init__(self, message: str, info: SolveInfo):
        super().__init__(message)
        self.info = info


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


def _vcycle(ml, kind: str = "V"):
    """One multigrid cycle (V or W) from a zero guess as a linear operator.

    pyamg's ``aspreconditioner`` runs ``solve(maxiter=1)``, which also computes two fine-level
    residual norms per application that a preconditioner does not need (13 % of a V-cycle at
    300k DOF here); this calls the cycle itself and falls back to ``aspreconditioner``.
    """
    from scipy.sparse.linalg import LinearOperator

    cycle = getattr(ml, "_MultilevelSolver__solve", None)
    if cycle is None or len(ml.levels) < 2:
        return ml.aspreconditioner(cycle=kind)

    def apply(b):
        b = np.ravel(b)
        x = np.zeros_like(b)
        cycle(0, x, b, kind, 1)
        return x

    n = ml.levels[0].A.shape[0]
    return LinearOperator((n, n), matvec=apply, dtype=np.float64)


def pcg(A, b, x0, tol_abs: float, maxiter: int, M=None) -> tuple[np.ndarray, int]:
    """Preconditioned CG on the absolute residual norm; returns (x, iterations).

    Written out so that the stopping test is explicit and the iteration count is exact.
    """
    x = x0.copy()
    r = b - A @ x
    it = 0
    if np.linalg.norm(r) <= tol_abs:
        return x, it
    z = M @ r if M is not None else r.copy()
    p = z.copy()
    rz = r @ z
    while it < maxiter:
        Ap = A @ p
        alpha = rz / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        it += 1
        if np.linalg.norm(r) <= tol_abs:
            break
        z = M @ r if M is not None else r.copy()
        rz_new = r @ z
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, it


def amg_hierarchy(A, B, settings: SolverSettings, blocked: bool):
    """pyamg smoothed-aggregation hierarchy of the condensed SPD matrix A with near-null space B.

    When whole nodes are free (``blocked``), the free dofs keep the 3x3 node blocks: the setup then
    aggregates nodes (BSR input), 25-30 % faster here, and the fine-level smoother still runs on
    the CSR matrix (pointwise Gauss-Seidel, faster than pyamg's BSR kernels).
    """
    import pyamg

    A_setup = sp.bsr_matrix(A, blocksize=(3, 3)) if blocked else A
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


def preconditioner(ml, settings: SolverSettings):
    """The multigrid cycle of ``settings.cycle`` as a linear operator (zero initial guess)."""
    return _vcycle(ml, settings.cycle)


def solve_elasticity(K, f, fixed_dofs, fixed_values, settings: SolverSettings | None = None,
                     nodes=None) -> tuple[np.ndarray, SolveInfo]:
    """Solve K u = f with u[fixed_dofs] = fixed_values; returns u (N, 3) and a SolveInfo.

    Dirichlet dofs are condensed out. ``amg-cg`` preconditions CG with pyamg smoothed
    aggregation whose near-null space is the 6 rigid-body modes restricted to the free dofs
    (needs ``nodes``). The reported residual is recomputed from the returned u. Raises
    ConvergenceError when it does not reach ``settings.tol`` within ``settings.maxiter``.
    """
    with single_thread_blas():
        return _solve_elasticity(K, f, fixed_dofs, fixed_values, settings, nodes)


def _solve_elasticity(K, f, fixed_dofs, fixed_values, settings, nodes) -> tuple[np.ndarray, SolveInfo]:
    settings = settings or SolverSettings()
    t0 = time.perf_counter()
    K = sp.csr_matrix(K)
    n = K.shape[0]
    f = np.asarray(f, dtype=np.float64).ravel()
    fixed = np.unique(np.asarray(fixed_dofs, dtype=np.int64).ravel())
    vals = np.zeros(n)
    fv = np.asarray(fixed_values, dtype=np.float64).ravel()
    if fv.size == 1:
        fv = np.full(len(np.asarray(fixed_dofs).ravel()), float(fv[0]))
    vals[np.asarray(fixed_dofs, dtype=np.int64).ravel()] = fv
    free_mask = np.ones(n, dtype=bool)
    free_mask[fixed] = False
    # dofs of nodes that belong to no element have an empty row: hold them at 0, and say so
    orphan = free_mask & (K.diagonal() == 0.0)
    if orphan.any():
        log.warning("%d dofs belong to no element (zero stiffness); they are held at 0", int(orphan.sum()))
        free_mask &= ~orphan
    free = np.flatnonzero(free_mask)
    u = vals.copy()
    u[free] = 0.0
    Kf = K[free]
    b = f[free] - Kf @ u
    A = Kf[:, free].tocsr()
    del Kf
    times = {"condense": time.perf_counter() - t0}
    bnorm = float(np.linalg.norm(b))
    info = SolveInfo(n_dof=n, n_free=len(free), iterations=0, relative_residual=0.0, converged=True,
                     times=times, method=settings.method, n_orphan_dofs=int(orphan.sum()))
    if bnorm == 0.0:
        return u.reshape(-1, 3), info

    x0 = np.zeros(len(free))
    if settings.method == "direct":
        import scipy.sparse.linalg as spla
        t = time.perf_counter()
        x = spla.spsolve(A.tocsc(), b)
        times["solve"] = time.perf_counter() - t
        iters = 1
    else:
        Mop = None
        if settings.method == "amg-cg":
            t = time.perf_counter()
            B = None
            if settings.use_rigid_body_modes:
                if nodes is None:
                    raise ValueError("amg-cg with rigid-body modes needs the mesh nodes")
                B = rigid_body_modes(nodes)[free]
            blocked = node_blocked(free)
            info.amg_node_blocks = blocked
            ml = amg_hierarchy(A, B, settings, blocked)
            times["amg_setup"] = time.perf_counter() - t
            info.amg_levels = len(ml.levels)
            info.amg_operator_complexity = float(ml.operator_complexity())
            Mop = _vcycle(ml, settings.cycle)
        else:  # jacobi-cg
            d = A.diagonal()
            Mop = sp.diags(1.0 / d)
        t = time.perf_counter()
        x, iters = pcg(A, b, x0, settings.tol * bnorm, settings.maxiter, Mop)
        # the recursive residual can drift from the true one; continue from x if needed
        while iters < settings.maxiter and np.linalg.norm(b - A @ x) > settings.tol * bnorm:
            x, more = pcg(A, b, x, settings.tol * bnorm, settings.maxiter - iters, Mop)
            iters += max(more, 1)
        times["solve"] = time.perf_counter() - t

    u[free] = x
    res = float(np.linalg.norm(b - A @ x) / bnorm)
    info.iterations = int(iters)
    info.relative_residual = res
    info.converged = bool(np.isfinite(res) and res <= settings.tol * (1.0 + 1e-9))
    if settings.method == "direct":
        info.converged = bool(np.isfinite(res) and res <= max(settings.tol, 1e-10))  # LU cannot iterate further
    times["total"] = time.perf_counter() - t0
    log.debug("solve %s: %d dofs (%d free), %d iterations, true relative residual %.2e, %.2f s",
             settings.method, n, len(free), iters, res, times["total"])
    if not info.converged:
        raise ConvergenceError(
            f"{settings.method} did not converge: true relative residual {res:.3e} > tol {settings.tol:.1e} "
            f"after {iters} iterations (maxiter={settings.maxiter}, {len(free)} free dofs)", info)
    return u.reshape(-1, 3), info
