"""Mesh checks: element shape quality and folding of a displacement."""
from __future__ import annotations

import numpy as np

from solver.p1 import BLOCK, block_gradients, signed_volumes

_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def mesh_quality(nodes, tets) -> dict:
    """Shape measures: dihedral angles (deg), normalized radius ratio 3 r_in / R_circ (1 = regular),
    and the number of inverted (signed volume <= 0 in the given vertex order) elements."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets)
    M = len(tets)
    if M == 0:
        return {"n_tets": 0, "n_nodes": int(len(nodes)), "n_inverted": 0, "min_dihedral_deg": float("nan"),
                "max_dihedral_deg": float("nan"), "min_radius_ratio": float("nan"),
                "mean_radius_ratio": float("nan"), "volume_mm3": 0.0}
    xT = np.ascontiguousarray(nodes.T)
    tT = np.asarray(tets).T
    cos_min, cos_max = 1.0, -1.0
    ratio = np.empty(M)
    vol = np.empty(M)
    G = np.empty((3, 4, min(BLOCK, M)))
    with np.errstate(all="ignore"):
        for s in range(0, M, BLOCK):
            sl = slice(s, min(s + BLOCK, M))
            X = xT[:, tT[:, sl]]
            d = X[:, 1:, :] - X[:, :1, :]
            g = G[:, :, : X.shape[2]]
            v = block_gradients(d, g)
            vol[sl] = v
            gn = np.sqrt((g ** 2).sum(axis=0))             # (4, m) = area_k / (3 |V|)
            # the edge (i, j) is shared by the faces opposite k and l; grad(lambda_k) is an inward
            # face normal, so the dihedral angle there is acos(-n_k . n_l)
            for i, j in _EDGES:
                k, l = sorted(set(range(4)) - {i, j})
                cth = -(g[:, k] * g[:, l]).sum(axis=0) / (gn[k] * gn[l])
                good = v > 0
                if good.any():
                    cos_min = min(cos_min, float(np.nanmin(cth[good])))
                    cos_max = max(cos_max, float(np.nanmax(cth[good])))
            r_in = 1.0 / gn.sum(axis=0)                      # 3 |V| / sum of face areas
            a, b, c = d[:, 0], d[:, 1], d[:, 2]
            bxc = np.stack([b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0]])
            cxa = np.stack([c[1] * a[2] - c[2] * a[1], c[2] * a[0] - c[0] * a[2], c[0] * a[1] - c[1] * a[0]])
            axb = np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
            num = (a ** 2).sum(0) * bxc + (b ** 2).sum(0) * cxa + (c ** 2).sum(0) * axb
            R = np.sqrt((num ** 2).sum(axis=0)) / np.abs(12.0 * v)   # circumradius
            ratio[sl] = np.where(v > 0, 3.0 * r_in / R, 0.0)
    good = vol > 0
    return {
        "n_tets": int(M),
        "n_nodes": int(len(nodes)),
        "n_inverted": int(np.count_nonzero(~good)),
        # the smallest angle has the largest cosine
        "min_dihedral_deg": float(np.degrees(np.arccos(np.clip(cos_max, -1, 1)))) if good.any() else float("nan"),
        "max_dihedral_deg": float(np.degrees(np.arccos(np.clip(cos_min, -1, 1)))) if good.any() else float("nan"),
        "min_radius_ratio": float(ratio.min()),
        "mean_radius_ratio": float(ratio.mean()),
        "volume_mm3": float(np.abs(vol).sum()),
    }


def min_jacobian(nodes, tets, u) -> np.ndarray:
    """det(I + grad u) per P1 element (M,); <= 0 means the deformed element folded."""
    nodes = np.asarray(nodes, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
    return signed_volumes(nodes + u, tets) / signed_volumes(nodes, tets)
