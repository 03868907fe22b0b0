"""Linear solve of the condensed elasticity system: AMG-preconditioned CG (pyamg smoothed
aggregation, 6 rigid-body modes as near-null space: solver.amg), Jacobi-CG, or a direct LU, with the
true residual recomputed after the solve and a ConvergenceError when it is not reached.

``solve_elasticity`` = ``condense`` (Dirichlet dofs out), ``build_preconditioner``, ``iterate`` (PCG
until the true residual is met), then the residual check."""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
from pydantic import BaseModel, ConfigDict

from solver.amg import amg_hierarchy, node_blocked, preconditioner, rigid_body_modes

log = logging.getLogger(__name__)


def single_thread_blas():
    """Context that limits BLAS to one thread (threadpoolctl; a no-op when it is missing).

    The solver's BLAS work is level-1 (dots, norms in CG and pyamg) on vectors of 1e4-1e6
    entries, where OpenBLAS threads gain little and, on a loaded 2-core machine, made the
    AMG setup and solve slower in a trial at 100k DOF.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional speed-up only
        from contextlib import nullcontext
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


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
        """The fields as a plain dict (JSON-ready)."""
        return asdict(self)


class ConvergenceError(RuntimeError):
    """The linear solve did not reach the requested true residual within maxiter iterations."""

    def __init__(self, message: str, info: SolveInfo):
        super().__init__(message)
        self.info = info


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


@dataclass
class Condensed:
    """The free-dof system A x = b of K u = f with the Dirichlet values lifted: A = K_ff (CSR),
    b = f_f - K_fd u_d, ``u`` the full vector (3N,) holding the Dirichlet values and zeros elsewhere."""
    A: sp.csr_matrix
    b: np.ndarray
    u: np.ndarray
    free: np.ndarray
    n_orphan: int


def condense(K, f, fixed_dofs, fixed_values) -> Condensed:
    """Condense out the Dirichlet dofs; dofs of no element (an empty row) are held at 0 with a warning."""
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
    return Condensed(A=A, b=b, u=u, free=free, n_orphan=int(orphan.sum()))


def build_preconditioner(system: Condensed, settings: SolverSettings, nodes, info: SolveInfo):
    """The CG preconditioner of ``settings.method`` for ``system.A``: an AMG cycle or Jacobi; records AMG facts in info."""
    if settings.method == "jacobi-cg":
        return sp.diags(1.0 / system.A.diagonal())
    B = None
    if settings.use_rigid_body_modes:
        if nodes is None:
            raise ValueError("amg-cg with rigid-body modes needs the mesh nodes")
        B = rigid_body_modes(nodes)[system.free]
    blocked = node_blocked(system.free)
    info.amg_node_blocks = blocked
    ml = amg_hierarchy(system.A, B, settings, blocked)
    info.amg_levels = len(ml.levels)
    info.amg_operator_complexity = float(ml.operator_complexity())
    return preconditioner(ml, settings)


def iterate(A, b, M, tol_abs: float, maxiter: int) -> tuple[np.ndarray, int]:
    """PCG from zero to the true residual ||b - A x|| <= tol_abs; (x, iterations), at most maxiter.

    The recursive residual can drift from the true one, so CG restarts from x until the true one is met.
    """
    x, iters = pcg(A, b, np.zeros(len(b)), tol_abs, maxiter, M)
    while iters < maxiter and np.linalg.norm(b - A @ x) > tol_abs:
        x, more = pcg(A, b, x, tol_abs, maxiter - iters, M)
        iters += max(more, 1)
    return x, iters


def _solve_elasticity(K, f, fixed_dofs, fixed_values, settings, nodes) -> tuple[np.ndarray, SolveInfo]:
    settings = settings or SolverSettings()
    t0 = time.perf_counter()
    system = condense(K, f, fixed_dofs, fixed_values)
    n, free, A, b, u = len(system.u), system.free, system.A, system.b, system.u
    times = {"condense": time.perf_counter() - t0}
    bnorm = float(np.linalg.norm(b))
    info = SolveInfo(n_dof=n, n_free=len(free), iterations=0, relative_residual=0.0, converged=True,
                     times=times, method=settings.method, n_orphan_dofs=system.n_orphan)
    if bnorm == 0.0:
        return u.reshape(-1, 3), info
    if settings.method == "direct":
        import scipy.sparse.linalg as spla
        t = time.perf_counter()
        x = spla.spsolve(A.tocsc(), b)
        times["solve"] = time.perf_counter() - t
        iters = 1
    else:
        t = time.perf_counter()
        M = build_preconditioner(system, settings, nodes, info)
        if settings.method == "amg-cg":
            times["amg_setup"] = time.perf_counter() - t
        t = time.perf_counter()
        x, iters = iterate(A, b, M, settings.tol * bnorm, settings.maxiter)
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
