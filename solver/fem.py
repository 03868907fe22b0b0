"""Linear elasticity with P1 tetrahedra: materials, vectorized assembly and loads.

Units are mm, kPa and mN (1 kPa * 1 mm^2 = 1 mN), so displacements come out in mm.
Degrees of freedom are node-interleaved, ``dof = 3 * node + component``, which is also the
ordering of scikit-fem's ``Basis(mesh, ElementVector(ElementTetP1()))`` (checked in the tests).
Meshes are ``nodes (N, 3)`` float64 and ``tets (M, 4)`` integer arrays, in physical mm.

This module is the engine's API (``__all__``): the solver (solver.linsolve), the mesh checks
(solver.meshcheck) and the P1 kernels (solver.p1) are re-exported here, so callers need one import.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from solver.amg import rigid_body_modes
from solver.linsolve import ConvergenceError, SolveInfo, SolverSettings, single_thread_blas, solve_elasticity
from solver.meshcheck import mesh_quality, min_jacobian
from solver.p1 import BLOCK, gradients_soa, orient_tets, shape_gradients, signed_volumes

# The engine's API: this module's own names, and those of the solver, mesh checks and P1 kernels.
__all__ = [
    "BLOCK", "LOCKING_NU", "ConvergenceError", "SolveInfo", "SolverSettings", "SparsityPattern",
    "assemble_blocks", "assemble_elasticity", "assemble_elasticity_skfem", "element_stiffness_blocks",
    "face_area_normals", "lame_parameters", "locking_warning", "mesh_quality", "min_jacobian", "orient_tets",
    "per_element", "pressure_load", "rigid_body_modes", "shape_gradients", "signed_volumes", "single_thread_blas",
    "solve_elasticity", "sparsity_pattern",
]

log = logging.getLogger(__name__)

LOCKING_NU = 0.45


# -- materials ---------------------------------------------------------------------------------

def lame_parameters(E_kPa, nu):
    """(lambda, mu) in kPa from Young's modulus (kPa) and Poisson's ratio; scalars or arrays."""
    E = np.asarray(E_kPa, dtype=np.float64)
    nu = np.asarray(nu, dtype=np.float64)
    if np.any(nu >= 0.5) or np.any(nu <= -1.0):
        raise ValueError(f"Poisson's ratio must lie in (-1, 0.5), got {nu}")
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = E / (2.0 * (1.0 + nu))
    if lam.ndim == 0:
        return float(lam), float(mu)
    return lam, mu


def locking_warning(nu_values) -> str | None:
    """An honest warning when linear tetrahedra (P1) are used near incompressibility, else None.

    P1 displacement elements lock volumetrically: the solution is too stiff and the error
    shrinks slowly. Measured here on the Lame sphere (``physreg verify``): at nu = 0.49 the
    relative L2 error is 24 % at 3.7k DOF and 2.4 % at 193k DOF, against 2.6 % and 0.16 % at nu = 0.3;
    P2 on the same meshes (scikit-fem, verify's reference) gets 4.8 % at 1.9k DOF and 1.2 % at 11k DOF.
    """
    nu = np.atleast_1d(np.asarray(nu_values, dtype=np.float64))
    if nu.size == 0:
        return None
    worst = float(nu.max())
    if worst >= LOCKING_NU:
        return (f"Poisson's ratio {worst:.3f} >= {LOCKING_NU}: linear (P1) tetrahedra lock near "
                "incompressibility, so displacements are too small and converge slowly; expect errors of "
                "several percent (Lame sphere at nu = 0.49: 24 % at 3.7k DOF, 2.4 % at 193k DOF). Use nu < 0.45, a finer "
                "mesh with a verified error estimate, or a P2/mixed formulation (the truth pipeline here is P1).")
    return None

# -- assembly ----------------------------------------------------------------------------------

def per_element(value, n: int, name: str) -> np.ndarray:
    """A material parameter as one float64 per element (n,): a scalar is broadcast; ValueError on a wrong shape."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have one value per element ({n}), got shape {a.shape}")
    return a


@dataclass(frozen=True)
class SparsityPattern:
    """Node-block CSR pattern of a tet mesh, built once per mesh.

    ``slots`` (16 * M,) gives, for the 16 node pairs (i, j) of every element laid out pair-major
    (16, M), the index of its 3x3 block among the ``nnzb`` blocks, so summing element values is
    one ``np.bincount`` (sequential reads, scattered writes into the much smaller block array;
    2x faster here than a sorted gather + ``reduceat``). ``tslot[s]`` is the slot of the
    transposed block, used to fill the lower 3x3 components from the upper ones.
    """
    n_nodes: int
    indptr: np.ndarray
    indices: np.ndarray
    slots: np.ndarray
    tslot: np.ndarray


_PAIR_I = np.repeat(np.arange(4), 4)
_PAIR_J = np.tile(np.arange(4), 4)


def sparsity_pattern(tets: np.ndarray, n_nodes: int) -> SparsityPattern:
    """Node-level block pattern (one 3x3 block per coupled node pair) and the summation order."""
    tT = np.asarray(tets, dtype=np.int64).T                       # (4, M)
    keys = (tT[_PAIR_I] * n_nodes + tT[_PAIR_J]).ravel()          # (16*M,), pair-major
    order = np.argsort(keys)
    sk = keys[order]
    del keys
    first = np.empty(len(sk), dtype=bool)
    first[0] = True
    np.not_equal(sk[1:], sk[:-1], out=first[1:])
    uniq = sk[first]
    del sk
    slots = np.empty(len(order), dtype=np.intp)
    slots[order] = np.cumsum(first) - 1
    del order, first
    r = uniq // n_nodes
    indices = (uniq - r * n_nodes).astype(np.int32)
    indptr = np.zeros(n_nodes + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=n_nodes), out=indptr[1:])
    nnzb = len(uniq)
    S = sp.csr_matrix((np.arange(nnzb, dtype=np.int64), indices, indptr), shape=(n_nodes, n_nodes))
    tslot = S.T.tocsr().data  # symmetric pattern: same slot order, data = slot of the transpose
    return SparsityPattern(n_nodes, indptr, indices, slots, np.asarray(tslot, dtype=np.int64))


def element_stiffness_blocks(nodes: np.ndarray, tets: np.ndarray, lam, mu) -> np.ndarray:
    """Element stiffness as 3x3 node blocks, (M, 4, 4, 3, 3): K[e, i, j, a, b] couples (i, a) with (j, b).

    For constant-strain P1 elements
    K[(i,a),(j,b)] = V (lam g_i[a] g_j[b] + mu (g_i[b] g_j[a] + delta_ab g_i . g_j)).
    """
    M = len(tets)
    lam = per_element(lam, M, "lam")
    mu = per_element(mu, M, "mu")
    G, vol = shape_gradients(nodes, tets)
    V = np.abs(vol)
    Ke = np.einsum("e,eia,ejb->eijab", lam * V, G, G)
    Ke += np.einsum("e,eib,eja->eijab", mu * V, G, G)
    dots = np.einsum("e,eik,ejk->eij", mu * V, G, G)
    for a in range(3):
        Ke[:, :, :, a, a] += dots
    return Ke


def assemble_elasticity(nodes, tets, lam, mu, pattern: SparsityPattern | None = None) -> sp.csr_matrix:
    """Stiffness matrix (3N, 3N) of isotropic linear elasticity on P1 tets (vectorized kernel).

    ``lam`` and ``mu`` (kPa) are scalars or per-element arrays (M,). Same operator as
    ``element_stiffness_blocks`` (and scikit-fem's ``linear_elasticity``), computed for the 6
    upper components (a <= b) of each node block over contiguous per-element vectors, then
    summed into the precomputed block pattern; the lower components come from symmetry.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets)
    M, N = len(tets), len(nodes)
    lam = per_element(lam, M, "lam")
    mu = per_element(mu, M, "mu")
    if pattern is None:
        pattern = sparsity_pattern(tets, N)
    G, vol = gradients_soa(nodes, tets)
    V = np.abs(vol)
    return assemble_blocks(pattern, G, G, lam * V, mu * V, mu * V)


def assemble_blocks(pattern: SparsityPattern, G: np.ndarray, H: np.ndarray, lv: np.ndarray,
                    tv: np.ndarray, mv: np.ndarray | None) -> sp.csr_matrix:
    """Symmetric (3N, 3N) matrix of the P1 operator shared by linear and neo-Hookean elasticity.

    Element block K[(i,a),(j,b)] = lv H[a,i] H[b,j] + tv H[b,i] H[a,j] + delta_ab mv (g_i . g_j), with
    G, H (3, 4, M) (component, vertex, element) and per-element weights (M,). Linear elasticity is
    H = G, lv = lam V, tv = mv = mu V; the neo-Hookean tangent is H = F^-T G, lv = lam V,
    tv = (mu - lam ln J) V, mv = mu V (solver.hyperelastic); ``mv=None`` leaves the last term out.
    Every call gives the same CSR structure (full 3x3 blocks of the pattern). Computed for the 6 upper components
    (a <= b) over contiguous per-element vectors, summed into the precomputed block pattern; the
    lower components come from symmetry.
    """
    M, N = G.shape[2], pattern.n_nodes
    nnzb = len(pattern.indices)
    data = np.empty((nnzb, 3, 3))
    c = np.empty((16, M))
    for a in range(3):
        for b in range(a, 3):
            for s in range(0, M, BLOCK):   # element values, blockwise (cache-friendly)
                sl = slice(s, min(s + BLOCK, M))
                Ha, Hb = H[a][:, sl], H[b][:, sl]            # (4, m)
                if a == b:   # the two outer products coincide
                    blk = ((lv[sl] + tv[sl]) * Ha)[:, None, :] * Ha[None, :, :]
                else:
                    blk = (lv[sl] * Ha)[:, None, :] * Hb[None, :, :]   # (4 i, 4 j, m): pair 4 i + j
                    blk += (tv[sl] * Hb)[:, None, :] * Ha[None, :, :]
                if a == b and mv is not None:
                    g = G[:, :, sl]
                    blk += mv[sl] * np.einsum("kim,kjm->ijm", g, g)
                c[:, sl] = blk.reshape(16, -1)
            data[:, a, b] = np.bincount(pattern.slots, weights=c.ravel(), minlength=nnzb)
    for a in range(3):
        for b in range(a):
            data[:, a, b] = data[pattern.tslot, b, a]
    K = sp.bsr_matrix((data, pattern.indices, pattern.indptr), shape=(3 * N, 3 * N))
    return K.tocsr()


def assemble_elasticity_skfem(nodes, tets, lam, mu) -> sp.csr_matrix:
    """Reference: scikit-fem's generic assembly of the same operator (slow; for checks)."""
    from skfem import Basis, BilinearForm, ElementTetP1, ElementVector, MeshTet, asm
    from skfem.helpers import ddot, sym_grad, trace

    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets)
    mesh = MeshTet(nodes.T.copy(), np.asarray(tets, dtype=np.int64).T.copy(), sort_t=False)
    basis = Basis(mesh, ElementVector(ElementTetP1()), intorder=0)
    M = len(tets)
    nqp = basis.X.shape[1]
    lam_q = np.repeat(per_element(lam, M, "lam")[:, None], nqp, axis=1)
    mu_q = np.repeat(per_element(mu, M, "mu")[:, None], nqp, axis=1)

    @BilinearForm
    def form(u, v, w):
        eu, ev = sym_grad(u), sym_grad(v)
        return w["lam"] * trace(eu) * trace(ev) + 2.0 * w["mu"] * ddot(eu, ev)

    return asm(form, basis, lam=lam_q, mu=mu_q).tocsr()

# -- loads and near-null space -----------------------------------------------------------------

def face_area_normals(nodes: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted normals (F, 3): 0.5 (x1 - x0) x (x2 - x0), right-hand rule of the face order."""
    p = np.asarray(nodes, dtype=np.float64)[np.asarray(faces)]
    return 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def pressure_load(nodes, faces, pressure_kPa) -> np.ndarray:
    """Consistent P1 nodal forces (3N,) in mN of a pressure acting on triangles.

    Each triangle takes the traction t = -p n, with n its unit normal by the right-hand rule of
    ``faces[:, 0..2]`` and p in kPa (scalar or per face). Orient the faces so that n points out of
    the solid, into the fluid: then p > 0 pushes the wall away from the fluid (an inflated bladder
    pushes its wall outward) and p < 0 pulls it in. The consistent load of a constant traction on
    a linear triangle is area/3 per vertex.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    faces = np.asarray(faces)
    an = face_area_normals(nodes, faces)
    p = np.asarray(pressure_kPa, dtype=np.float64)
    if p.ndim == 1:
        p = p[:, None]
    fv = -p * an / 3.0  # (F, 3) per vertex of each face
    f = np.zeros((len(nodes), 3))
    for k in range(3):
        np.add.at(f, faces[:, k], fv)
    return f.ravel()
