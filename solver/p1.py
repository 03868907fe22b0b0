"""P1 tetrahedron kernels shared by assembly, point location and mesh checks.

Structure-of-arrays layout (component, vertex, element), computed in blocks of BLOCK elements so
temporaries stay in cache (benchmarks/solver_scaling.py measures the assembly).
"""
from __future__ import annotations

import numpy as np

BLOCK = 65536  # elements per block of the elementwise kernels: keeps temporaries in cache


def gradients_soa(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric gradients as G (3, 4, M) (component, vertex, element) and signed volumes (M,).

    Every operation runs over contiguous vectors, in blocks of BLOCK elements.
    """
    xT = np.ascontiguousarray(np.asarray(nodes, dtype=np.float64).T)
    tT = np.asarray(tets).T
    M = tT.shape[1]
    G = np.empty((3, 4, M))
    vol = np.empty(M)
    with np.errstate(all="ignore"):  # degenerate tets give inf/nan rows; callers check
        for s in range(0, M, BLOCK):
            sl = slice(s, min(s + BLOCK, M))
            X = xT[:, tT[:, sl]]              # (3, 4, m)
            d = X[:, 1:, :] - X[:, :1, :]     # d[r, c] = x_{c+1}[r] - x_0[r] = D[r, c]
            vol[sl] = block_gradients(d, G[:, :, sl])
    return G, vol


def block_gradients(d: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Fill G (3, 4, m) from the edge matrices d (3, 3, m); return signed volumes (m,)."""
    a, b, c = d[0, 0], d[0, 1], d[0, 2]
    e, f, g = d[1, 0], d[1, 1], d[1, 2]
    h, i, j = d[2, 0], d[2, 1], d[2, 2]
    # D = [[a b c], [e f g], [h i j]]; grad(lambda_{r+1})[s] = (D^-1)[r, s] = cofactor[s, r] / det
    c00 = f * j - g * i
    c01 = g * h - e * j
    c02 = e * i - f * h
    det = a * c00 + b * c01 + c * c02
    inv_det = 1.0 / det
    G[0, 1] = c00 * inv_det
    G[0, 2] = c01 * inv_det
    G[0, 3] = c02 * inv_det
    G[1, 1] = (c * i - b * j) * inv_det
    G[1, 2] = (a * j - c * h) * inv_det
    G[1, 3] = (b * h - a * i) * inv_det
    G[2, 1] = (b * g - c * f) * inv_det
    G[2, 2] = (c * e - a * g) * inv_det
    G[2, 3] = (a * f - b * e) * inv_det
    G[:, 0] = -(G[:, 1] + G[:, 2] + G[:, 3])
    return det / 6.0


def shape_gradients(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the 4 barycentric functions, G (M, 4, 3), and signed volumes (M,)."""
    G, vol = gradients_soa(nodes, tets)
    return np.ascontiguousarray(G.transpose(2, 1, 0)), vol

def signed_volumes(nodes, tets) -> np.ndarray:
    """Signed volume (M,) of every tet in its vertex order (blockwise, structure of arrays)."""
    xT = np.ascontiguousarray(np.asarray(nodes, dtype=np.float64).T)
    tT = np.asarray(tets).T
    M = tT.shape[1]
    out = np.empty(M)
    for s in range(0, M, BLOCK):
        sl = slice(s, min(s + BLOCK, M))
        X = xT[:, tT[:, sl]]
        a, b, c = X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]
        out[sl] = (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])
                   + a[2] * (b[0] * c[1] - b[1] * c[0])) / 6.0
    return out


def orient_tets(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Copy of ``tets`` with vertices 2 and 3 swapped where needed so every signed volume is > 0.

    scikit-fem's meshes (e.g. ``MeshTet.init_tensor``) mix both orientations; ``mesh_quality``
    counts negatively oriented elements as inverted, so orient such meshes first. Only for valid
    meshes whose vertex order is arbitrary: flipping a truly inverted (folded) element hides it.
    """
    tets = np.array(tets, copy=True)
    neg = signed_volumes(nodes, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets
