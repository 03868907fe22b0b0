"""Thick-walled hollow sphere under internal pressure: octant mesh and Lame's analytic solution.

The mesh covers one octant (x, y, z >= 0) of a < r < b. The planar triangle x + y + z = 1 is
refined into n^2 triangles, its vertices are projected radially onto spheres at L + 1 radii,
and every prism between two layers is split into 3 tets. The split of each quad side joins the
bottom of the column with the larger index to the top of the smaller one, a rule that depends
only on the two columns, so neighbouring prisms agree and the mesh is conforming.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


LAYER_RATIO = 0.45  # radial layers per angular subdivision: near-isotropic elements for b = 2a


def fitted_rate(dofs, errors) -> float:
    """Slope of log(error) against log(h), h = DOF^(-1/3)."""
    h = np.asarray(dofs, dtype=float) ** (-1.0 / 3.0)
    return float(np.polyfit(np.log(h), np.log(np.asarray(errors, dtype=float)), 1)[0])


@dataclass(frozen=True)
class LameSphere:
    a: float = 10.0         # inner radius, mm
    b: float = 20.0         # outer radius, mm
    p: float = 1.0          # internal pressure, kPa
    E: float = 10.0         # Young's modulus, kPa
    nu: float = 0.3

    def radial_displacement(self, r: np.ndarray) -> np.ndarray:
        """u_r(r) = A r + B / r^2 (mm)."""
        a3, b3 = self.a ** 3, self.b ** 3
        c = self.p * a3 / (self.E * (b3 - a3))
        return c * ((1.0 - 2.0 * self.nu) * r + (1.0 + self.nu) * b3 / (2.0 * r ** 2))

    def displacement(self, x: np.ndarray) -> np.ndarray:
        """Exact displacement (..., 3) at points x (..., 3)."""
        r = np.linalg.norm(x, axis=-1, keepdims=True)
        return self.radial_displacement(r) * x / r


@dataclass
class OctantMesh:
    nodes: np.ndarray        # (N, 3)
    tets: np.ndarray         # (M, 4), positively oriented
    inner_faces: np.ndarray  # (F, 3), normals pointing into the cavity (out of the solid)
    symmetry: dict[int, np.ndarray]  # axis -> nodes on the plane x_axis = 0


def _triangle_lattice(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors of the refined triangle x + y + z = 1 projected to the sphere, and its triangles."""
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {v: k for k, v in enumerate(ij)}
    pts = np.array([(i, j, n - i - j) for i, j in ij], dtype=np.float64) / n
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    tris = []
    for i in range(n):
        for j in range(n - i):
            tris.append((index[(i, j)], index[(i + 1, j)], index[(i, j + 1)]))
            if i + j <= n - 2:
                tris.append((index[(i + 1, j)], index[(i + 1, j + 1)], index[(i, j + 1)]))
    return pts, np.array(tris, dtype=np.int64)


def octant_mesh(n: int, layers: int, a: float = 10.0, b: float = 20.0) -> OctantMesh:
    """Octant of the shell a < r < b with n angular subdivisions and ``layers`` radial layers."""
    from solver.fem import orient_tets

    dirs, tris = _triangle_lattice(n)
    nv = len(dirs)
    radii = np.linspace(a, b, layers + 1)
    nodes = (radii[:, None, None] * dirs[None]).reshape(-1, 3)
    # exact zeros on the symmetry planes
    nodes[np.abs(nodes) < 1e-12 * b] = 0.0
    s = np.sort(tris, axis=1)
    v0, v1, v2 = s[:, 0], s[:, 1], s[:, 2]
    tets = []
    for l in range(layers):
        lo, hi = l * nv, (l + 1) * nv
        tets.append(np.stack([v0 + lo, v1 + lo, v2 + lo, v0 + hi], axis=1))
        tets.append(np.stack([v1 + lo, v2 + lo, v0 + hi, v1 + hi], axis=1))
        tets.append(np.stack([v2 + lo, v0 + hi, v1 + hi, v2 + hi], axis=1))
    tets = orient_tets(nodes, np.concatenate(tets))
    inner = tris.copy()
    # orient inner faces so the normal points toward the origin (into the cavity)
    q = nodes[inner]
    nrm = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    flip = np.einsum("fa,fa->f", nrm, q.mean(axis=1)) > 0
    inner[flip] = inner[flip][:, [0, 2, 1]]
    sym = {ax: np.flatnonzero(nodes[:, ax] == 0.0) for ax in range(3)}
    return OctantMesh(nodes=nodes, tets=tets, inner_faces=inner, symmetry=sym)


def l2_error(nodes: np.ndarray, tets: np.ndarray, u_h: np.ndarray, exact) -> tuple[float, float]:
    """(||u_h - u||_L2, ||u||_L2) by a degree-4 tetrahedral quadrature of every element."""
    from skfem.quadrature import get_quadrature
    from skfem.refdom import RefTet

    Xq, Wq = get_quadrature(RefTet, 4)  # reference points (3, nq), weights (nq,) summing to 1/6
    lam = np.vstack([1.0 - Xq.sum(axis=0), Xq])  # (4, nq) barycentric coordinates
    p = nodes[tets]                               # (M, 4, 3)
    D = p[:, 1:] - p[:, :1]
    detJ = np.abs(np.linalg.det(D))
    xq = np.einsum("kq,mka->mqa", lam, p)         # (M, nq, 3)
    uh = np.einsum("kq,mka->mqa", lam, np.asarray(u_h).reshape(-1, 3)[tets])
    ue = exact(xq)
    w = detJ[:, None] * Wq[None, :]
    err = np.sqrt(np.sum(w * np.sum((uh - ue) ** 2, axis=-1)))
    ref = np.sqrt(np.sum(w * np.sum(ue ** 2, axis=-1)))
    return float(err), float(ref)


@dataclass(frozen=True)
class NeoHookeanSphere:
    """The same shell, compressible neo-Hookean (solver.hyperelastic), under a follower pressure p
    on the deformed inner surface. Radial reference solution by scipy's ``solve_bvp``."""
    a: float = 10.0
    b: float = 20.0
    p: float = 2.0          # kPa: hoop stretch 1.26 at the inner wall, 60 % more than linear
    E: float = 10.0         # kPa
    nu: float = 0.3

    def _lame(self):
        lam = self.E * self.nu / ((1 + self.nu) * (1 - 2 * self.nu))
        return lam, self.E / (2 * (1 + self.nu))

    def radial_solution(self, n: int = 401, tol: float = 1e-10):
        """Deformed radius r(R) on a < R < b as a callable of R (mm), from the radial equilibrium
        dP_RR/dR + 2 (P_RR - P_TT) / R = 0, P_RR(a) = -p (r(a)/a)^2 (pressure on the deformed
        area), P_RR(b) = 0, with P_RR = mu l_r + (lam ln J - mu) / l_r, P_TT likewise with l_t,
        l_r = r', l_t = r / R, J = l_r l_t^2."""
        from scipy.integrate import solve_bvp

        lam, mu = self._lame()

        def stresses(R, r, dr):
            lt = r / R
            lnJ = np.log(dr) + 2 * np.log(lt)
            return mu * dr + (lam * lnJ - mu) / dr, mu * lt + (lam * lnJ - mu) / lt, lnJ, lt

        def ode(R, y):
            r, dr = y
            Prr, Ptt, lnJ, lt = stresses(R, r, dr)
            dP_dlr = mu + (lam * (1 - lnJ) + mu) / dr ** 2
            dP_dlt = 2 * lam / (dr * lt)
            ddr = (-2 * (Prr - Ptt) / R - dP_dlt * (dr / R - r / R ** 2)) / dP_dlr
            return np.vstack([dr, ddr])

        def bc(ya, yb):
            return np.array([stresses(self.a, ya[0], ya[1])[0] + self.p * (ya[0] / self.a) ** 2,
                             stresses(self.b, yb[0], yb[1])[0]])

        R = np.linspace(self.a, self.b, n)
        lin = LameSphere(self.a, self.b, self.p, self.E, self.nu)
        y0 = np.vstack([R + lin.radial_displacement(R), 1 + np.gradient(lin.radial_displacement(R), R)])
        res = solve_bvp(ode, bc, R, y0, tol=tol, max_nodes=100000)
        if not res.success:
            raise RuntimeError(f"solve_bvp did not converge: {res.message}")
        return res.sol

    def displacement_function(self):
        """u(x) (..., 3) for reference points x (..., 3): (r(R) - R) x / R."""
        sol = self.radial_solution()

        def u(x):
            R = np.linalg.norm(x, axis=-1, keepdims=True)
            r = sol(R.ravel())[0].reshape(R.shape)
            return (r - R) * x / R
        return u
