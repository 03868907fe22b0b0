"""Newton's method with load stepping for the neo-Hookean P1 problem (solver.hyperelastic).

The load parameter t runs from 0 to 1; at t the Dirichlet values are t g and a pressure is t p
(a follower load on the deformed surface). The first predictor is the linear solution, the exact
tangent of the path at t = 0; later ones extrapolate the last two converged states. Each Newton
correction solves the condensed tangent by CG preconditioned with pyamg smoothed aggregation
(rigid-body modes); the hierarchy of an earlier tangent is reused until CG needs more than
``rebuild_growth`` times the iterations it needed right after a setup. A backtracking line
search keeps det F > 0 and decreases the residual or, for a conservative load (Dirichlet data, a
dead load, a uniform follower pressure on a closed cavity, whose potential is -p V), satisfies Armijo
on the total energy. Load steps grow after quick convergence (up to ``max_dt``) and halve on
failure, when a step stalls (its residual still above half its first after 3 iterations) or is
stuck (3 line searches in a row of tiny steps, the residual flat); a step that reaches
``max_iterations`` goes on while each iteration is a full step halving the residual. A pressure
load starts at half the load; below ``min_dt`` a NewtonError is raised. The AMG setups are seeded
(solver.amg), so one problem takes one path: near a collapse the problem has several equilibria.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
from pydantic import BaseModel, ConfigDict, Field

from solver.amg import amg_hierarchy, node_blocked, preconditioner, rigid_body_modes
from solver.hyperelastic import NeoHookean, cavity_volume, closed_surface, follower_pressure
from solver.linsolve import ConvergenceError, SolverSettings, pcg, single_thread_blas

log = logging.getLogger(__name__)


class NewtonSettings(BaseModel):
    """Nonlinear solver settings, plain data recorded with each case."""
    model_config = ConfigDict(extra="forbid")

    rtol: float = 1e-8         # ||R_free|| <= rtol * (||reactions|| + ||f_ext||), at full load (linear CG: 1e-8)
    step_rtol: float = 1e-3    # the same at intermediate load steps (path points for the next predictor)
    max_iterations: int = 12   # Newton iterations per load step
    # a step whose residual is still above stall_ratio x its first after stall_iterations is given up
    # (halved) early: pelvis-quick c00-exp2's full first step was at 1.27 x its first residual after 3
    # iterations and did not converge in 12; the steps that converged were below 0.11 by then
    stall_iterations: int = 3
    stall_ratio: float = 0.5
    # a step whose last stuck_iterations line searches all took alpha <= stuck_alpha while the residual
    # fell by less than 10 % over them is given up (halved) at once: on a pelvis-v1 pressure draw a full
    # step sat at 1.42e-2 for 6 iterations with alpha 1/256 to 1/512, and at 18 when allowed 20
    stuck_iterations: int = 3
    stuck_alpha: float = 1.0 / 64
    # from max_iterations on, a step goes on (up to extra_iterations more) while each iteration is a full
    # Newton step that at least halves the residual: on that draw a full step ended at 2.85e-4, still
    # falling, and converged 2 iterations later when allowed 20
    extra_iterations: int = 6
    first_dt: float = 1.0
    # a follower pressure starts at half the load: on pelvis-quick c00/c02 exp2 the full first step made
    # no progress in 3 to 4 damped iterations (c00: none in 12)
    first_dt_pressure: float = 0.5
    min_dt: float = 1.0 / 64
    max_dt: float = 1.0        # load steps grow up to this (1: unbounded)
    max_steps: int = 64
    line_search_halvings: int = 10
    reuse_amg: bool = True
    rebuild_growth: float = 1.5
    eta_max: float = 1e-2      # inexact Newton: CG tolerance relative to ||R||, at most eta_max
    linear: SolverSettings = Field(default_factory=SolverSettings)


class NewtonError(RuntimeError):
    """Newton's method did not converge at the smallest allowed load step."""

    def __init__(self, message: str, info: dict):
        super().__init__(message)
        self.info = info


class _Problem:
    """Residual and tangent at load t with the free dofs condensed."""

    def __init__(self, model: NeoHookean, fixed_dofs, fixed_vals, faces, pressure):
        self.model = model
        n = model.n_dof
        self.fixed = np.asarray(fixed_dofs, dtype=np.int64).ravel()
        self.g = np.zeros(n)
        self.g[self.fixed] = np.broadcast_to(np.asarray(fixed_vals, dtype=np.float64).ravel(), self.fixed.shape)
        mask = np.zeros(n, dtype=bool)     # dofs of nodes in no element stay at 0, as in solver.linsolve
        mask[(3 * np.unique(model.tets)[:, None] + np.arange(3)).ravel()] = True
        mask[self.fixed] = False
        self.free = np.flatnonzero(mask)
        # A pressure per face is split into its mean, a follower load (over a closed cavity its load
        # stiffness is symmetric, so the CG tangent is exact and Newton stays quadratic), and the rest, a
        # dead load on the reference faces (the drawn variation over the wall, as the linear model applies
        # it). A fully follower variation leaves an antisymmetric stiffness that CG cannot take: Newton then
        # converged linearly and missed the full-load tolerance in 12 iterations (tiny-c00-exp2: 7 halvings).
        p = np.asarray(pressure, dtype=np.float64)
        self.faces, self.pressure, self.dead = faces, float(p.mean()) if p.ndim else float(p), None
        if p.ndim and faces is not None:
            from solver.fem import pressure_load
            self.dead = pressure_load(model.nodes, faces, p - self.pressure)
        # a uniform follower pressure on a closed cavity is conservative (potential -p V, solver.hyperelastic.
        # cavity_volume), and so is the dead load: the line search then has the total energy as its merit
        self.conservative = faces is None or closed_surface(faces)
        self._gather, self._nnz, self._keys = None, -1, None

    def energy(self, u, t, st) -> float:
        """Total potential energy at load t: stored energy - t p V(u) - t f_dead . u (mJ); inf when folded."""
        E = self.model.energy(st)
        if self.faces is not None and np.isfinite(E):
            E -= t * self.pressure * cavity_volume(self.model.nodes, u, self.faces)
            if self.dead is not None:
                E -= t * float(self.dead @ u)
        return E

    def residual(self, u, t, st):
        """(R (3N,), reference scale) with R = f_int - f_ext; scale = ||reactions|| + ||f_ext||."""
        fi = self.model.internal_force(st)
        fe, Kp = (follower_pressure(self.model.nodes, u, self.faces, t * self.pressure)
                  if self.faces is not None else (None, None))
        if self.dead is not None:
            fe = fe + t * self.dead
        R = fi - fe if fe is not None else fi
        scale = np.linalg.norm(fi[self.fixed]) + (np.linalg.norm(fe) if fe is not None else 0.0)
        return R, scale, Kp

    def condensed_tangent(self, st, Kp):
        """Tangent restricted to the free dofs; the gather indices into K.data are found once."""
        K = self.model.tangent(st)
        if self._gather is None or K.nnz != self._nnz:
            marker = sp.csr_matrix((np.arange(1, K.nnz + 1, dtype=np.float64), K.indices, K.indptr), shape=K.shape)
            sub = marker[self.free][:, self.free].tocsr()
            self._gather, self._nnz = (sub.data.astype(np.int64) - 1, sub.indices, sub.indptr), K.nnz
            self._keys = None  # K's entries as row * n + column, found when a load stiffness first comes
        data = K.data
        if Kp is not None:
            # the load stiffness couples nodes of one face, which share a tet: its entries fall in K's
            # pattern, so they are added into K's data and the condensed matrix is gathered as without it
            # (pelvis-v1 c00-exp2: 0.15 s per Newton iteration, against 0.25-0.29 s to fancy-index K + Kp)
            Kp = Kp.tocsr()
            kp_rows = np.repeat(np.arange(Kp.shape[0], dtype=np.int64), np.diff(Kp.indptr))
            kp_keys = kp_rows * K.shape[1] + Kp.indices
            if self._keys is None:
                rows = np.repeat(np.arange(K.shape[0], dtype=np.int64), np.diff(K.indptr))
                keys = rows * K.shape[1] + K.indices
                self._keys = (keys, None if K.has_sorted_indices else np.argsort(keys, kind="stable"))
            keys, order = self._keys
            at = np.minimum(np.searchsorted(keys, kp_keys, sorter=order), len(keys) - 1)
            pos = at if order is None else order[at]
            if not np.array_equal(keys[pos], kp_keys):  # an entry outside K's pattern: the general way
                return (K + Kp)[self.free][:, self.free].tocsr()
            data = data.copy()
            np.add.at(data, pos, Kp.data)
        idx, indices, indptr = self._gather
        n = len(self.free)
        return sp.csr_matrix((data[idx], indices, indptr), shape=(n, n))


class _Amg:
    """An AMG hierarchy kept across Newton steps; rebuilt when CG slows down."""

    def __init__(self, prob: _Problem, s: NewtonSettings):
        self.s, self.ml, self.base_iters, self.stale = s, None, None, False
        self.B = rigid_body_modes(prob.model.nodes)[prob.free] if s.linear.use_rigid_body_modes else None
        self.blocked = node_blocked(prob.free)
        self.setups, self.reuses, self.setup_s, self.solve_s, self.iterations = 0, 0, 0.0, 0.0, 0

    def _setup(self, A):
        t = time.perf_counter()
        self.ml = amg_hierarchy(A, self.B, self.s.linear, self.blocked)
        self.setup_s += time.perf_counter() - t
        self.setups += 1

    def _cg(self, A, b, tol_abs):
        t = time.perf_counter()
        x, it = pcg(A, b, np.zeros_like(b), tol_abs, self.s.linear.maxiter, preconditioner(self.ml, self.s.linear))
        self.solve_s += time.perf_counter() - t
        self.iterations += it
        return x, it, bool(np.linalg.norm(b - A @ x) <= tol_abs * (1 + 1e-9))

    def solve(self, A, b, tol_abs):
        """CG on A x = b to ||b - A x|| <= tol_abs; the hierarchy is rebuilt when stale or failing."""
        fresh = self.ml is None or not self.s.reuse_amg or self.stale
        if fresh:
            self._setup(A)
        x, it, ok = self._cg(A, b, tol_abs)
        if not ok and not fresh:
            self._setup(A)
            fresh = True
            x, it, ok = self._cg(A, b, tol_abs)
        if not ok:
            raise ConvergenceError(f"CG on the tangent did not reach {tol_abs:.2e} in {self.s.linear.maxiter} "
                                   "iterations (tangent not positive definite?)", None)
        if fresh:
            self.base_iters, self.stale = max(it, 1), False
        else:
            self.reuses += 1
            self.stale = it > self.s.rebuild_growth * self.base_iters
        return x, it


def solve_neo_hookean(model: NeoHookean, fixed_dofs, fixed_vals, u_linear, faces=None, pressure=0.0,
                      settings: NewtonSettings | None = None) -> tuple[np.ndarray, dict]:
    """Equilibrium displacement u (N, 3) mm of the neo-Hookean problem at full load, and a report.

    ``fixed_dofs``/``fixed_vals``: Dirichlet dofs (3 node + comp) and their full-load values (mm);
    ``u_linear`` (N, 3): the linear solution at full load (the first predictor); ``faces`` (F, 3)
    with ``pressure`` (kPa, scalar or one value per face): a follower pressure (orientation as solver.fem.pressure_load);
    per face, its mean follows the deformed surface and the variation about it is a dead load on the reference faces.
    Raises NewtonError when a load step below ``settings.min_dt`` still fails, and
    FoldedFieldError at once when the prescribed data alone fold elements whose nodes are all
    prescribed (measured on pelvis-v1 ladder x4, 2 mm mesh: 33k fully prescribed wall elements,
    min det F -0.12 from the data alone) or leave a free node no unfolded place
    (solver.hyperelastic.infeasible_stars).
    """
    from solver.hyperelastic import FoldedFieldError, infeasible_stars, prescribed_folds

    bad = prescribed_folds(model.nodes, model.tets, fixed_dofs, fixed_vals)
    if bad.size:
        raise FoldedFieldError(
            f"the prescribed displacements alone fold {bad.size} elements whose nodes are all prescribed: no "
            "model can give an unfolded field (a folded field is never written as truth); lower the load")
    cornered = infeasible_stars(model.nodes, model.tets, fixed_dofs, fixed_vals)[0]
    if cornered.size:
        raise FoldedFieldError(
            f"the prescribed displacements alone leave {cornered.size} free node(s) no place where their elements "
            "keep det F > 0: no model can give an unfolded field (a folded field is never written as truth); "
            "lower the load")
    with single_thread_blas():
        return _solve(model, fixed_dofs, fixed_vals, u_linear, faces, pressure, settings or NewtonSettings())


def _solve(model, fixed_dofs, fixed_vals, u_linear, faces, pressure, s: NewtonSettings):
    t0 = time.perf_counter()
    prob = _Problem(model, fixed_dofs, fixed_vals, faces, pressure)
    amg = _Amg(prob, s)
    ulin = np.asarray(u_linear, dtype=np.float64).ravel()
    hist = [(0.0, np.zeros(model.n_dof))]
    t, steps, failures, failed = 0.0, [], 0, []
    dt = min(s.first_dt if faces is None else s.first_dt_pressure, s.max_dt, 1.0)
    times = {"state": 0.0, "residual": 0.0, "tangent": 0.0}
    while t < 1.0 - 1e-12:
        if len(steps) + failures >= s.max_steps:
            break
        t_new = min(1.0, t + dt)
        u = _predict(hist, t_new, ulin)
        u[prob.fixed] = t_new * prob.g[prob.fixed]
        ts = time.perf_counter()
        ok, u, rec = _newton_step(prob, amg, u, t_new, s, times, s.rtol if t_new >= 1.0 else s.step_rtol)
        rec.update(t=t_new, dt=t_new - t, time_s=time.perf_counter() - ts)
        if ok:
            hist = [hist[-1], (t_new, u)]
            t = t_new
            steps.append(rec)
            dt = min(2.0 * dt, s.max_dt) if rec["newton_iterations"] <= 4 else (0.5 * dt if rec["newton_iterations"] >= 8 else dt)
        else:
            failures += 1
            failed.append({k: rec.get(k) for k in ("t", "dt", "newton_iterations", "failure", "residuals",
                                                     "line_search", "cg_iterations", "time_s")})
            log.info("load step to t=%.4f failed (%s); halving", t_new, rec.get("failure"))
            dt = 0.5 * (t_new - t)  # the step tried, which a doubled dt clipped at t = 1 may have made shorter
            if dt < s.min_dt:
                break
    info = {"model": "neo-hookean", "load_steps": len(steps), "failed_steps": failures, "steps": steps,
            "failed": failed, "newton_iterations": int(sum(r["newton_iterations"] for r in steps + failed)),
            "cg_iterations": int(amg.iterations), "amg_setups": amg.setups, "amg_reuses": amg.reuses,
            "times": {**times, "amg_setup": amg.setup_s, "cg": amg.solve_s, "total": time.perf_counter() - t0},
            "settings": s.model_dump(mode="json"), "n_free": int(len(prob.free)),
            "pressure_load": "follower, on the deformed surface" if faces is not None else None}
    if t < 1.0 - 1e-12:
        info["reached_t"] = t
        raise NewtonError(f"Newton did not converge: reached load {t:.4f} of 1 after {len(steps)} steps and "
                          f"{failures} failed ones (min_dt {s.min_dt}, max_steps {s.max_steps})", info)
    info["relative_residual"] = steps[-1]["relative_residual"] if steps else 0.0
    info["min_det_F"] = float(model.state(hist[-1][1]).J.min())
    return hist[-1][1].reshape(-1, 3), info


def _predict(hist, t_new, ulin):
    """Linear solution as the tangent at t = 0, then secant extrapolation of the last two states."""
    t2, u2 = hist[-1]
    if len(hist) == 1:
        return u2 + (t_new - t2) * ulin
    t1, u1 = hist[-2]
    return u2 + (t_new - t2) / (t2 - t1) * (u2 - u1)


def _newton_step(prob: _Problem, amg: _Amg, u, t, s: NewtonSettings, times, rtol: float):
    """Newton iterations at load t from the predictor u; returns (converged, u, record)."""
    rec = {"newton_iterations": 0, "residuals": [], "line_search": [], "cg_iterations": []}
    st = _timed(times, "state", prob.model.state, u)
    if not st.valid:
        rec["failure"] = "predictor folds the mesh"
        return False, u, rec
    R, scale, Kp = _timed(times, "residual", prob.residual, u, t, st)
    cap = s.max_iterations + s.extra_iterations
    for it in range(cap + 1):
        rn = float(np.linalg.norm(R[prob.free]))
        rel = rn / scale if scale > 0 else rn
        rec["residuals"].append(rel)
        if rn <= rtol * scale or rn == 0.0:
            rec["relative_residual"] = rel
            return True, u, rec
        if it == cap or (it >= s.max_iterations and not converging(rec["residuals"], rec["line_search"])):
            break
        if it == s.stall_iterations and rel > s.stall_ratio * rec["residuals"][0]:
            rec["failure"] = (f"stalled: residual {rel:.2e} after {it} iterations, above {s.stall_ratio:g} x the "
                              f"first ({rec['residuals'][0]:.2e})")
            return False, u, rec
        if stuck(rec["residuals"], rec["line_search"], s.stuck_iterations, s.stuck_alpha):
            rec["failure"] = (f"stuck: residual {rel:.2e}, down less than 10 % over {s.stuck_iterations} line "
                              f"searches of step <= {s.stuck_alpha:.3g}")
            return False, u, rec
        A = _timed(times, "tangent", prob.condensed_tangent, st, Kp)
        eta = min(s.eta_max, max(rel, 1e-12))
        before = amg.iterations
        try:
            du = amg.solve(A, -R[prob.free], max(eta * rn, 0.1 * rtol * scale))[0]
        except ConvergenceError as exc:
            rec["cg_iterations"].append(amg.iterations - before)
            rec["failure"] = str(exc)
            return False, u, rec
        rec["cg_iterations"].append(amg.iterations - before)  # a reused hierarchy's failed attempt included
        rec["newton_iterations"] += 1
        alpha = 1.0
        # accept a step that keeps det F > 0 and decreases the residual norm or, for a conservative
        # problem (Dirichlet data, a dead load, a uniform follower pressure on a closed cavity), satisfies
        # Armijo on the total energy, the problem's own merit: it grows without bound as det F -> 0, so it
        # steers away from folding
        conservative = prob.conservative
        E0 = prob.energy(u, t, st) if conservative else None
        slope = float(R[prob.free] @ du) if conservative else None
        for _ in range(s.line_search_halvings + 1):
            ut = u.copy()
            ut[prob.free] += alpha * du
            stt = _timed(times, "state", prob.model.state, ut)
            if stt.valid:
                Rt, sct, Kpt = _timed(times, "residual", prob.residual, ut, t, stt)
                if np.linalg.norm(Rt[prob.free]) <= (1.0 - 1e-4 * alpha) * rn:
                    break
                if conservative and slope < 0 and prob.energy(ut, t, stt) <= E0 + 1e-4 * alpha * slope:
                    break
            alpha *= 0.5
        else:
            rec["failure"] = "line search found no decrease"
            return False, u, rec
        rec["line_search"].append(alpha)
        u, st, R, scale, Kp = ut, stt, Rt, sct, Kpt
    rec["failure"] = f"no convergence in {rec['newton_iterations']} iterations"
    return False, u, rec


def stuck(residuals, alphas, n: int, alpha_max: float) -> bool:
    """The last ``n`` line searches all took a step <= ``alpha_max`` and the residual fell by less than
    10 % over them (``residuals`` has one entry more than ``alphas``, the current one last)."""
    if n <= 0 or len(alphas) < n:
        return False
    return max(alphas[-n:]) <= alpha_max and residuals[-1] > 0.9 * residuals[-1 - n]


def converging(residuals, alphas) -> bool:
    """The last Newton iteration was a full step (alpha 1) that at least halved the residual."""
    return bool(alphas) and alphas[-1] >= 1.0 and residuals[-1] <= 0.5 * residuals[-2]


def _timed(times, key, fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    times[key] += time.perf_counter() - t
    return out


def first_correction(model: NeoHookean, fixed_dofs, fixed_vals, u, faces=None, pressure=0.0,
                     settings: NewtonSettings | None = None) -> np.ndarray:
    """One Newton correction du (N, 3) mm of the full-load neo-Hookean problem from u (N, 3).

    From the linear solution it estimates the linear model's error: the residual there is
    O(load^2) and the tangent is the linear stiffness to O(load), so du = u_nh - u_lin to a
    relative O(load). Costs one tangent, one AMG setup and CG to 1e-2 of the residual. The Dirichlet values of u must be exact.
    """
    s = settings or NewtonSettings()
    with single_thread_blas():
        prob = _Problem(model, fixed_dofs, fixed_vals, faces, pressure)
        uf = np.asarray(u, dtype=np.float64).ravel()
        st = model.state(uf)
        if not st.valid:
            raise ValueError("first_correction needs an unfolded field")
        R, _, Kp = prob.residual(uf, 1.0, st)
        b = -R[prob.free]
        du = np.zeros(model.n_dof)
        if np.linalg.norm(b) > 0:
            # an estimate: 1 % of the residual is plenty, and costs a third of the CG iterations
            du[prob.free] = _Amg(prob, s).solve(prob.condensed_tangent(st, Kp), b, 1e-2 * np.linalg.norm(b))[0]
    return du.reshape(-1, 3)
