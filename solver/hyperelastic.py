"""Compressible neo-Hookean P1 tetrahedra: energy, internal force and consistent tangent, vectorized.

Strain energy per reference volume (DESIGN.md, ``mesh/displacement`` attr ``model``):
W(F) = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2, F = I + grad u, J = det F, I1 = tr(F^T F),
with mu, lam the Lame parameters of the linear model, so the two agree at small strain.
First Piola stress P = mu (F - F^-T) + lam ln J F^-T; the internal force of node i of a tet is
V0 P g_i (reference volume, reference barycentric gradients g_i).

The consistent tangent dP/dF contracted with the gradients is
K[(i,a),(j,b)] = V0 [mu delta_ab g_i.g_j + lam h_i[a] h_j[b] + (mu - lam ln J) h_j[a] h_i[b]],
h_i = F^-T g_i, the same structure as the linear stiffness (h = g, ln J = 0), so it is assembled
by the same kernel (solver.fem.assemble_blocks). Units: mm, kPa, mN, as solver.fem.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from solver.fem import SparsityPattern, per_element, assemble_blocks, face_area_normals, sparsity_pattern
from solver.p1 import BLOCK, gradients_soa

log = logging.getLogger(__name__)


class FoldedFieldError(ValueError):
    """A displacement field folds the mesh (det F <= 0 in some element); it is never truth."""


@dataclass
class State:
    """Kinematics of every element at one displacement: F (3, 3, M), J, ln J (M,), H = F^-T G (3, 4, M)."""
    F: np.ndarray
    J: np.ndarray
    lnJ: np.ndarray
    H: np.ndarray

    @property
    def valid(self) -> bool:
        """True when every element keeps det F > 0 (no inversion)."""
        return bool(np.all(self.J > 0))


def _cofactor(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cofactor matrix C (3, 3, m) (so F^-T = C / J) and det F (m,), for F (3, 3, m)."""
    C = np.empty_like(F)
    for a in range(3):
        a1, a2 = (a + 1) % 3, (a + 2) % 3
        for b in range(3):
            b1, b2 = (b + 1) % 3, (b + 2) % 3
            C[a, b] = F[a1, b1] * F[a2, b2] - F[a1, b2] * F[a2, b1]
    return C, np.einsum("am,am->m", F[0], C[0])


class NeoHookean:
    """Neo-Hookean P1 operator on a fixed reference mesh.

    ``nodes`` (N, 3) mm, ``tets`` (M, 4), ``lam``/``mu`` kPa (scalars or per element). The
    reference gradients, volumes and sparsity pattern are computed once.
    """

    def __init__(self, nodes, tets, lam, mu, pattern: SparsityPattern | None = None):
        self.nodes = np.asarray(nodes, dtype=np.float64)
        self.tets = np.asarray(tets)
        M = len(self.tets)
        self.lam = per_element(lam, M, "lam")
        self.mu = per_element(mu, M, "mu")
        self.G, vol = gradients_soa(self.nodes, self.tets)
        self.V = np.abs(vol)
        self.tT = np.asarray(self.tets, dtype=np.int64).T
        self.pattern = pattern if pattern is not None else sparsity_pattern(self.tets, len(self.nodes))
        self._K_mu = None

    @property
    def n_dof(self) -> int:
        """Number of degrees of freedom, 3 N."""
        return 3 * len(self.nodes)

    def state(self, u) -> State:
        """Element kinematics at nodal displacement u ((N, 3) or (3N,), mm); blockwise."""
        uT = np.ascontiguousarray(np.asarray(u, dtype=np.float64).reshape(-1, 3).T)
        M = self.tT.shape[1]
        F = np.empty((3, 3, M))
        J = np.empty(M)
        H = np.empty((3, 4, M))
        with np.errstate(all="ignore"):
            for s in range(0, M, BLOCK):
                sl = slice(s, min(s + BLOCK, M))
                g = self.G[:, :, sl]
                Fb = np.einsum("aim,bim->abm", uT[:, self.tT[:, sl]], g)
                for a in range(3):
                    Fb[a, a] += 1.0
                C, det = _cofactor(Fb)
                F[:, :, sl], J[sl] = Fb, det
                H[:, :, sl] = np.einsum("acm,cim->aim", C, g) / det
            lnJ = np.log(J)
        return State(F=F, J=J, lnJ=lnJ, H=H)

    def energy(self, st: State) -> float:
        """Stored energy sum V0 W(F) (mJ = mN mm); inf when an element is folded."""
        if not st.valid:
            return float("inf")
        I1 = np.einsum("abm,abm->m", st.F, st.F)
        W = 0.5 * self.mu * (I1 - 3.0) - self.mu * st.lnJ + 0.5 * self.lam * st.lnJ ** 2
        return float(self.V @ W)

    def internal_force(self, st: State) -> np.ndarray:
        """Nodal internal force (3N,) mN: sum over tets of V0 P g_i, P = mu F + (lam ln J - mu) F^-T."""
        N = len(self.nodes)
        c = (self.lam * st.lnJ - self.mu) * self.V
        mv = self.mu * self.V
        out = np.empty((N, 3))
        idx = self.tT.ravel()
        for a in range(3):
            # P g_i = mu F g_i + (lam lnJ - mu) F^-T g_i, and F^-T g_i = h_i
            r = mv * np.einsum("bm,bim->im", st.F[a], self.G) + c * st.H[a]
            out[:, a] = np.bincount(idx, weights=r.ravel(), minlength=N)
        return out.ravel()

    def tangent(self, st: State) -> sp.csr_matrix:
        """Consistent tangent d(internal force)/du (3N, 3N), symmetric.

        The term mu V0 delta_ab g_i.g_j does not depend on u: it is assembled once and added to
        the data of the u-dependent part (both share the pattern's CSR structure)."""
        if self._K_mu is None:
            z = np.zeros_like(self.V)
            self._K_mu = assemble_blocks(self.pattern, self.G, self.G, z, z, self.mu * self.V)
        K = assemble_blocks(self.pattern, self.G, st.H, self.lam * self.V, (self.mu - self.lam * st.lnJ) * self.V, None)
        K.data += self._K_mu.data
        return K


def follower_pressure(nodes, u, faces, pressure_kPa) -> tuple[np.ndarray, sp.csr_matrix]:
    """Pressure on the deformed triangles x = X + u: nodal force (3N,) mN and its symmetrized stiffness.

    ``pressure_kPa`` is a scalar or one value per face (a non-uniform pressure is attached to the
    wall: each face keeps the value set at its reference position). Each vertex of a face takes
    -p a / 3 with a = 0.5 (x1 - x0) x (x2 - x0) the deformed area normal (orientation as
    solver.fem.pressure_load). The returned matrix is the symmetric part of -d f / d u, the load
    stiffness to add to the tangent; over a closed cavity (or one closed by symmetry planes) under
    a uniform pressure the antisymmetric parts cancel, so Newton stays quadratic (a smoothly varying
    pressure leaves an antisymmetric part of the order of its change across one face).
    """
    x = np.asarray(nodes, dtype=np.float64) + np.asarray(u, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64)
    N = len(x)
    p = np.asarray(pressure_kPa, dtype=np.float64)
    if p.ndim:
        if p.shape != (len(faces),):
            raise ValueError(f"pressure per face has shape {p.shape}, expected ({len(faces)},)")
        p = p[:, None]
    an = face_area_normals(x, faces)
    f = np.zeros((N, 3))
    for k in range(3):
        np.add.at(f, faces[:, k], -p * an / 3.0)
    # d a / d x_k = 0.5 skew(x_{k+2} - x_{k+1})... a = 0.5 (x0 x x1 + x1 x x2 + x2 x x0)
    rows, cols, vals = [], [], []
    for k in range(3):
        e = 0.5 * (x[faces[:, (k + 2) % 3]] - x[faces[:, (k + 1) % 3]])  # d a / d x_k = skew(e)
        S = np.zeros((len(faces), 3, 3))
        S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -e[:, 2], e[:, 1], -e[:, 0]
        S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = e[:, 2], -e[:, 1], e[:, 0]
        blk = (p[..., None] / 3.0) * S if p.ndim else (p / 3.0) * S  # -d f_vertex / d x_k, the same for every vertex
        for v in range(3):
            r = 3 * faces[:, v, None, None] + np.arange(3)[None, :, None]
            c = 3 * faces[:, k, None, None] + np.arange(3)[None, None, :]
            rows.append(np.broadcast_to(r, blk.shape).ravel())
            cols.append(np.broadcast_to(c, blk.shape).ravel())
            vals.append(blk.ravel())
    Kp = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * N, 3 * N))
    return f.ravel(), ((Kp + Kp.T) * 0.5).tocsr()


def closed_surface(faces) -> bool:
    """True when every edge of the triangles ``faces`` (F, 3) is shared by exactly two of them."""
    faces = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return bool(len(faces)) and bool(np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2))


def cavity_volume(nodes, u, faces) -> float:
    """Volume (mm^3) enclosed by the deformed closed surface ``faces`` whose normals point into the
    cavity (the orientation of solver.fem.pressure_load): V = -1/6 sum x0 . (x1 x x2).

    Over a closed surface the follower force of a uniform pressure p (``follower_pressure``) is
    p dV/du: the load is conservative, with potential -p V, and its symmetrized stiffness is the
    Hessian of that potential. Newton's line search uses the total energy W - p V as its merit.
    """
    x = np.asarray(nodes, dtype=np.float64) + np.asarray(u, dtype=np.float64).reshape(-1, 3)
    p = x[np.asarray(faces, dtype=np.int64)]
    return float(-np.einsum("fi,fi->", p[:, 0], np.cross(p[:, 1], p[:, 2])) / 6.0)


def det_f(nodes, tets, u) -> np.ndarray:
    """det F per element (M,) of the P1 field u (N, 3) on the reference mesh."""
    from solver.meshcheck import min_jacobian
    return min_jacobian(nodes, tets, u)


def require_unfolded(nodes, tets, u, what: str = "displacement field") -> float:
    """Raise FoldedFieldError when any element has det F <= 0; return min det F otherwise."""
    J = det_f(nodes, tets, u)
    bad = int(np.count_nonzero(~(J > 0)))
    if bad:
        raise FoldedFieldError(
            f"the {what} folds the mesh: {bad} of {len(J)} elements have det F <= 0 (min {np.nanmin(J):.3f}); "
            "a folded field is never written as truth. Lower the load, or solve it with the neo-Hookean model.")
    return float(J.min())


def prescribed_folds(nodes, tets, fixed_dofs, fixed_vals) -> np.ndarray:
    """Elements (indices) whose 12 dofs are all prescribed and whose prescribed motion alone
    gives det F <= 0: no model can unfold them, whatever it does with the free dofs."""
    nodes = np.asarray(nodes, dtype=np.float64)
    u = np.zeros(nodes.size)
    fixed = np.zeros(nodes.size, dtype=bool)
    dofs = np.asarray(fixed_dofs, dtype=np.int64).ravel()
    u[dofs] = np.broadcast_to(np.asarray(fixed_vals, dtype=np.float64).ravel(), dofs.shape)
    fixed[dofs] = True
    tets = np.asarray(tets)
    full = np.flatnonzero(fixed.reshape(-1, 3).all(axis=1)[tets].all(axis=1))
    if full.size == 0:
        return full
    J = det_f(nodes, tets[full], u.reshape(-1, 3))
    return full[~(J > 0)]


def infeasible_stars(nodes, tets, fixed_dofs, fixed_vals) -> tuple[np.ndarray, np.ndarray]:
    """(free nodes, elements) where the prescribed motion alone leaves a free node no unfolded position.

    A free node's elements whose three other nodes are prescribed keep det F > 0 only on one side of
    the plane through those three deformed nodes: the node must lie in the intersection of those
    half-spaces. When it is empty, no model can give an unfolded field, whatever it does with the
    free dofs (the same verdict as ``prescribed_folds``, one node further in). Decided per node by a
    linear programme (scipy's HiGHS: maximise the distance s to the nearest plane; empty when s <= 0),
    run only for the nodes that the mean motion of their prescribed neighbours does not already place
    inside. Returns the infeasible free nodes and all elements of theirs with three prescribed nodes.
    Measured on pelvis-v1 c01-ladder-x4 (2 mm level, 216k nodes): its draws 0 and 1, which Newton
    could not carry to full load (3.5 and 5 min spent in a build; draw 0 stops at 0.95 of it), each
    leave one such node; draw 2, solved, none (its tightest star 0.19 mm inside its planes). Newton
    therefore refuses such data at once (solver.newton.solve_neo_hookean). Releasing the walls' nodes
    around them instead, as ``solver.loads.release_prescribed_folds`` does for fully prescribed
    elements, was tried on draw 0 (14 nodes released): Newton again stopped at 0.95, so the data stay
    as drawn and the case draws its load again.
    """
    from scipy.optimize import linprog

    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    u = np.zeros(nodes.size)
    fixed = np.zeros(nodes.size, dtype=bool)
    dofs = np.asarray(fixed_dofs, dtype=np.int64).ravel()
    u[dofs] = np.broadcast_to(np.asarray(fixed_vals, dtype=np.float64).ravel(), dofs.shape)
    fixed[dofs] = True
    full = fixed.reshape(-1, 3).all(axis=1)           # every dof prescribed
    free = ~fixed.reshape(-1, 3).any(axis=1)          # none prescribed
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    elem = np.flatnonzero((full[tets].sum(axis=1) == 3) & free[tets].any(axis=1))
    if elem.size == 0:
        return none
    T = tets[elem]
    rows = np.arange(T.shape[0])
    k = np.argmax(free[T], axis=1)                    # the free node's place in its element
    y = (nodes + u.reshape(-1, 3))[T]
    y[rows, k] = 0.0

    def signed6(Y):                                   # 6 x the signed volume of (Y0, Y1, Y2, Y3)
        return np.einsum("ij,ij->i", Y[:, 1] - Y[:, 0], np.cross(Y[:, 2] - Y[:, 0], Y[:, 3] - Y[:, 0]))

    sign = np.sign(signed6(nodes[T]))                 # the reference orientation of each element
    h = sign * signed6(y)                             # det F > 0  <=>  g . x + h > 0 (x: the free node's place)
    g = np.empty((T.shape[0], 3))
    for c in range(3):
        yc = y.copy()
        yc[rows, k, c] = 1.0
        g[:, c] = sign * signed6(yc) - h
    node = T[rows, k]
    pres = (u.reshape(-1, 3)[T] * (~free[T])[..., None]).sum(axis=1) / 3.0   # mean motion of the 3 prescribed
    cnt = np.maximum(np.bincount(node, minlength=len(nodes)), 1)[:, None]
    guess = nodes + np.stack([np.bincount(node, pres[:, c], len(nodes)) for c in range(3)], 1) / cnt
    outside = np.unique(node[np.einsum("ij,ij->i", g, guess[node]) + h <= 0])
    bad = []
    order = np.argsort(node, kind="stable")
    starts = np.searchsorted(node[order], outside)
    ends = np.searchsorted(node[order], outside, side="right")
    for n, a, b in zip(outside, starts, ends):
        G, H = g[order[a:b]], h[order[a:b]]
        norm = np.linalg.norm(G, axis=1)
        x0 = guess[n]
        # max s: G x + H >= s |G|, x within 1 m of its guess, s <= 1 mm (a bounded programme)
        res = linprog([0.0, 0.0, 0.0, -1.0], A_ub=np.c_[-G, norm[:, None]], b_ub=H,
                      bounds=[(x0[i] - 1e3, x0[i] + 1e3) for i in range(3)] + [(None, 1.0)], method="highs")
        if res.status == 0 and -res.fun <= 0.0:  # proven empty (a programme that did not solve proves nothing)
            bad.append(n)
    if not bad:
        return none
    bad = np.asarray(bad, np.int64)
    return bad, np.sort(elem[np.isin(node, bad)])
