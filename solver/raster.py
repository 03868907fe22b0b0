"""Exact point location in tetrahedral meshes, vectorized (no per-point probes).

``locate_voxels`` rasterizes every tetrahedron onto the voxel centres inside its bounding box
and keeps the centres whose barycentric coordinates are all >= -tol. Work runs in continuous
index space (an affine image of physical space, so barycentric coordinates are unchanged) and
in chunks of candidate points, to bound memory. A point on a shared face or edge belongs to
several tets; it goes to the one where it lies deepest (largest minimum barycentric coordinate,
compared at 2^-32 resolution),
and among exact ties to the lowest tet index, so the result is deterministic.

``locate_points`` does the same for scattered points, binned on a helper lattice.
"""
from __future__ import annotations

import logging

import numpy as np

from solver.grid import Grid

log = logging.getLogger(__name__)

BARY_TOL = 1e-9
CHUNK = 262_144  # candidate (tet, point) pairs per chunk: small enough to stay in cache
SCANLINE_MIN = 5  # boxes at least this many voxels wide in x are walked row by row


class _Geometry:
    """Per-tet affine data in structure-of-arrays layout (every row a contiguous (M,) vector).

    lambda_{a+1}(x) = sum_b T[a, b] (x_b - x0[b]), lambda_0 = 1 - sum; degenerate tets are invalid.
    """

    def __init__(self, x: np.ndarray, tets: np.ndarray):
        from solver.p1 import gradients_soa

        G, vol = gradients_soa(x, tets)                      # G[b, a] = d lambda_a / d x_b
        self.T = np.ascontiguousarray(G[:, 1:].transpose(1, 0, 2))  # (3 a, 3 b, M)
        X = np.asarray(x, dtype=np.float64).T[:, np.asarray(tets).T]  # (3, 4, M)
        self.x0 = np.ascontiguousarray(X[:, 0])
        self.tmin = X.min(axis=1)
        self.tmax = X.max(axis=1)
        ext = (self.tmax - self.tmin).max(axis=0)
        self.valid = np.isfinite(self.T).all(axis=(0, 1)) & (np.abs(vol) > 1e-12 * ext ** 3)

    def barycentric(self, tet: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Barycentric coordinates (n, 4) of points q (n, 3) in tets ``tet`` (n,), by 1-D gathers."""
        tet = np.asarray(tet, dtype=np.intp)
        d = [q[:, b] - np.take(self.x0[b], tet) for b in range(3)]
        out = np.empty((len(tet), 4))
        for a in range(3):
            acc = np.take(self.T[a, 0], tet) * d[0]
            acc += np.take(self.T[a, 1], tet) * d[1]
            acc += np.take(self.T[a, 2], tet) * d[2]
            out[:, a + 1] = acc
        out[:, 0] = 1.0 - out[:, 1] - out[:, 2] - out[:, 3]
        return out


_TET_BITS = 31


def _pack(score: np.ndarray, tet: np.ndarray) -> np.ndarray:
    """Sortable int64 key: deeper (larger min barycentric, at 2^-32 resolution) first, then lower tet."""
    hi = np.floor(score * 2.0 ** 32).astype(np.int64) + (1 << 28)
    return (hi << _TET_BITS) | ((1 << _TET_BITS) - 1 - tet.astype(np.int64))


def _unpack_tet(key: np.ndarray) -> np.ndarray:
    tet = (1 << _TET_BITS) - 1 - (key & ((1 << _TET_BITS) - 1))
    return np.where(key >= 0, tet, -1)


def _chunks(counts: np.ndarray, chunk: int):
    """Consecutive ranges whose counts sum to about ``chunk``."""
    csum = np.cumsum(counts)
    start = 0
    M = len(counts)
    while start < M:
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + chunk, side="right"))
        stop = max(stop, start + 1)
        yield start, min(stop, M)
        start = stop


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts c (k,), return owner (sum c,) and local offset 0..c_i-1."""
    owner = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    local = np.arange(len(owner)) - first[owner]
    return owner, local


def locate_voxels(nodes, tets, grid: Grid, tol: float = BARY_TOL, chunk: int = CHUNK,
                  scanline_min: int = SCANLINE_MIN) -> tuple[np.ndarray, np.ndarray]:
    """Tet index (Z, Y, X) int32 (-1 outside the mesh) and barycentric coordinates (Z, Y, X, 4) of
    every voxel centre of ``grid``; ``nodes`` are physical mm.

    Tets are grouped by the shape (nx, ny, nz) of their voxel bounding box; each group is tested
    densely with the tet axis innermost, lambda_k(lo + d) = lambda_k(lo) + d . grad lambda_k, so
    no per-candidate gathers are needed. Boxes at least ``scanline_min`` voxels wide are walked
    row by row instead: the interval of x-indices where all four lambda >= -tol is solved for per
    row, widened by one voxel, and only those voxels are tested, with the same arithmetic, so both
    paths give identical results. Winners are kept with ``np.maximum.at`` on a packed key.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    X, Y, Z = grid.size
    xi = grid.physical_to_index(nodes)  # (N, 3) continuous (i, j, k)
    geo = _Geometry(xi, tets)
    lo = np.maximum(np.ceil(geo.tmin - 1e-7).astype(np.int64), 0)                     # (3, M)
    hi = np.minimum(np.floor(geo.tmax + 1e-7).astype(np.int64), np.array([[X - 1], [Y - 1], [Z - 1]]))
    ext = np.maximum(hi - lo + 1, 0)
    ok = (ext.prod(axis=0) > 0) & geo.valid
    # lambda_{1..3} at the box corner lo; the box is then walked with the gradients T[a, :]
    L = np.stack([sum(geo.T[a, c] * (lo[c] - geo.x0[c]) for c in range(3)) for a in range(3)])  # (3, M)
    best = np.full(X * Y * Z, -1, dtype=np.int64)
    ids = np.flatnonzero(ok)
    shape_key = (ext[2, ids] * (Y + 1) + ext[1, ids]) * (X + 1) + ext[0, ids]
    order = np.argsort(shape_key, kind="stable")
    ids, shape_key = ids[order], shape_key[order]
    bounds = np.flatnonzero(np.r_[True, shape_key[1:] != shape_key[:-1], True])
    for g0, g1 in zip(bounds[:-1], bounds[1:]):
        nx, ny, nz = (int(v) for v in ext[:, ids[g0]])
        scan = nx >= scanline_min
        per = max(chunk // ((ny * nz) if scan else (nx * ny * nz)), 1)
        for c0 in range(g0, g1, per):
            tid = ids[c0:min(c0 + per, g1)]
            if scan:
                _scan_group(tid, nx, ny, nz, lo, L, geo.T, tol, X, Y, best)
            else:
                _test_group(tid, nx, ny, nz, lo, L, geo.T, tol, X, Y, best)
    tet_flat = _unpack_tet(best)
    inside = np.flatnonzero(tet_flat >= 0)
    bary = np.zeros((X * Y * Z, 4))
    if inside.size:
        k, rem = np.divmod(inside, X * Y)
        j, i = np.divmod(rem, X)
        q = np.stack([i, j, k], axis=1).astype(np.float64)
        bary[inside] = geo.barycentric(tet_flat[inside], q)
    return tet_flat.astype(np.int32).reshape(Z, Y, X), bary.reshape(Z, Y, X, 4)


def _test_group(tid, nx, ny, nz, lo, L, T, tol, X, Y, best) -> None:
    """Dense barycentric test of tets ``tid`` that share the voxel-box shape (nx, ny, nz)."""
    di = np.arange(nx, dtype=np.float64)[None, None, :, None]
    dj = np.arange(ny, dtype=np.float64)[None, :, None, None]
    dk = np.arange(nz, dtype=np.float64)[:, None, None, None]
    lam = []
    for a in range(3):
        gi, gj, gk = T[a, 0, tid], T[a, 1, tid], T[a, 2, tid]  # d lambda_{a+1} / d (i, j, k)
        la = (L[a, tid] + dk * gk) + dj * gj             # (nz, ny, 1, n)
        lam.append(la + di * gi)                         # (nz, ny, nx, n)
    l0 = 1.0 - lam[0] - lam[1] - lam[2]
    score = np.minimum(np.minimum(l0, lam[0]), np.minimum(lam[1], lam[2]))
    hit = np.nonzero(score >= -tol)
    if not hit[0].size:
        return
    kk, jj, ii, tt = hit
    t = tid[tt]
    pid = ((lo[2, t] + kk) * Y + (lo[1, t] + jj)) * X + (lo[0, t] + ii)
    np.maximum.at(best, pid, _pack(score[hit], t))


def _scan_group(tid, nx, ny, nz, lo, L, T, tol, X, Y, best) -> None:
    """Row-by-row test of tets ``tid`` sharing a wide voxel box (see ``locate_voxels``)."""
    dj = np.arange(ny, dtype=np.float64)[None, :, None]
    dk = np.arange(nz, dtype=np.float64)[:, None, None]
    rows, gis = [], []
    for a in range(3):
        gi, gj, gk = T[a, 0, tid], T[a, 1, tid], T[a, 2, tid]
        rows.append((L[a, tid] + dk * gk) + dj * gj)   # (nz, ny, n): lambda_{a+1} at i = lo_i
        gis.append(gi)
    lower = np.full(rows[0].shape, -np.inf)
    upper = np.full(rows[0].shape, np.inf)
    # lambda_0 = 1 - sum: its row value and slope, for the interval only (the test below is exact)
    terms = [(rows[a], gis[a]) for a in range(3)] + [(1.0 - rows[0] - rows[1] - rows[2], -(gis[0] + gis[1] + gis[2]))]
    with np.errstate(divide="ignore", invalid="ignore"):
        for r, g in terms:
            bound = (-tol - r) / g
            pos, neg = g > 0, g < 0
            lower = np.where(pos, np.maximum(lower, bound), lower)
            upper = np.where(neg, np.minimum(upper, bound), upper)
            upper = np.where((g == 0) & (r < -tol), -np.inf, upper)
    i0 = np.maximum(np.floor(np.nan_to_num(lower, neginf=-1.0, posinf=nx)) - 1, 0).astype(np.int64)
    i1 = np.minimum(np.ceil(np.nan_to_num(upper, neginf=-2.0, posinf=nx)) + 1, nx - 1).astype(np.int64)
    cnt = np.maximum(i1 - i0 + 1, 0).ravel()
    if not cnt.any():
        return
    owner, local = _expand(cnt)
    ii = (i0.ravel()[owner] + local).astype(np.float64)
    kk, jj, tt = np.unravel_index(owner, rows[0].shape)
    lam = [rows[a].ravel()[owner] + ii * gis[a][tt] for a in range(3)]
    l0 = 1.0 - lam[0] - lam[1] - lam[2]
    score = np.minimum(np.minimum(l0, lam[0]), np.minimum(lam[1], lam[2]))
    hit = score >= -tol
    if not hit.any():
        return
    t = tid[tt[hit]]
    pid = ((lo[2, t] + kk[hit]) * Y + (lo[1, t] + jj[hit])) * X + (lo[0, t] + ii[hit].astype(np.int64))
    np.maximum.at(best, pid, _pack(score[hit], t))


def locate_points(nodes, tets, points, tol: float = BARY_TOL, chunk: int = CHUNK
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Tet index (n,) int64 (-1 outside) and barycentric coordinates (n, 4) of scattered points
    (same tie rule as ``locate_voxels``); points are binned on a lattice of half the median tet size."""
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    best = np.full(n, -1, dtype=np.int64)
    if n == 0 or len(tets) == 0:
        return best, np.zeros((n, 4))
    geo = _Geometry(nodes, tets)
    tmin, tmax = geo.tmin.T, geo.tmax.T
    h = 0.5 * float(np.median((tmax - tmin).max(axis=1)))
    h = h if h > 0 else 1.0
    origin = np.minimum(tmin.min(axis=0), pts.min(axis=0)) - h
    top = np.maximum(tmax.max(axis=0), pts.max(axis=0))
    while True:  # a dense cell table; coarsen the lattice if it would dwarf the inputs
        shape = np.ceil((top - origin) / h).astype(np.int64) + 2
        if shape.prod() <= 8 * (n + len(tets)) + 1000:
            break
        h *= 1.5
    cell = np.floor((pts - origin) / h).astype(np.int64)
    cid = (cell[:, 2] * shape[1] + cell[:, 1]) * shape[0] + cell[:, 0]
    order = np.argsort(cid, kind="stable")
    count = np.bincount(cid, minlength=int(shape.prod()))
    start = np.cumsum(count) - count
    pad = 1e-9 * h
    lo = np.floor((tmin - pad - origin) / h).astype(np.int64)
    hi = np.floor((tmax + pad - origin) / h).astype(np.int64)
    ext = hi - lo + 1
    ccount = ext.prod(axis=1)
    ccount[~geo.valid] = 0
    for s, e in _chunks(ccount, max(chunk // 2, 1)):
        owner, local = _expand(ccount[s:e])
        tet = owner + s
        nx, ny = ext[tet, 0], ext[tet, 1]
        rest, di = np.divmod(local, nx)
        dk, dj = np.divmod(rest, ny)
        cc = ((lo[tet, 2] + dk) * shape[1] + lo[tet, 1] + dj) * shape[0] + lo[tet, 0] + di
        npts = count[cc]
        keep = npts > 0
        if not keep.any():
            continue
        tet, a, npts = tet[keep], start[cc[keep]], npts[keep]
        own2, loc2 = _expand(npts)
        tt = tet[own2]
        pid = order[a[own2] + loc2]
        b = geo.barycentric(tt, pts[pid])
        score = np.minimum(np.minimum(b[:, 0], b[:, 1]), np.minimum(b[:, 2], b[:, 3]))
        hit = score >= -tol
        np.maximum.at(best, pid[hit], _pack(score[hit], tt[hit]))
    tet_idx = _unpack_tet(best)
    bary = np.zeros((n, 4))
    inside = np.flatnonzero(tet_idx >= 0)
    if inside.size:
        bary[inside] = geo.barycentric(tet_idx[inside], pts[inside])
    return tet_idx, bary


def interpolate_p1(tet_index: np.ndarray, bary: np.ndarray, tets, nodal_values) -> np.ndarray:
    """P1 interpolation of nodal values (N, C) at located points: (..., C), zeros where tet_index < 0."""
    vals = np.asarray(nodal_values, dtype=np.float64)
    squeeze = vals.ndim == 1
    if squeeze:
        vals = vals[:, None]
    tets = np.asarray(tets)
    shape = tet_index.shape
    ti = tet_index.ravel()
    b = bary.reshape(-1, 4)
    C = vals.shape[1]
    out = np.zeros((ti.size, C))
    inside = np.flatnonzero(ti >= 0)
    if inside.size:
        t_in = ti[inside]
        corner = [np.take(np.ascontiguousarray(tets[:, k]), t_in) for k in range(4)]
        bk = [np.ascontiguousarray(b[inside, k]) for k in range(4)]
        for c in range(C):
            vc = np.ascontiguousarray(vals[:, c])
            acc = bk[0] * np.take(vc, corner[0])
            for k in range(1, 4):
                acc += bk[k] * np.take(vc, corner[k])
            out[inside, c] = acc
    out = out.reshape(*shape, C)
    return out[..., 0] if squeeze else out
