"""Compiled (numba) kernels of the scorer: one pass per quantity instead of numpy temporaries.

One module on purpose: the kernels share their inline helpers, and numba compiles them together.

Each kernel reproduces a numpy path of :mod:`solver.fields` / :mod:`solver.scoring` exactly up to
rounding (tests/solver/test_kernels.py compares them to 1e-6 mm):

- :func:`compose_norm`: ε(x) = |a(x) + b(x + a(x))|, trilinear, the coordinate clamped to the
  grid's voxel-centre box as ``map_coordinates(order=1, mode="nearest", prefilter=False)`` does.
- :func:`jacobian_det`: det(I + ∇u), central differences, one-sided at borders (``np.gradient``).
- :func:`label_overlap`: nearest-neighbour label warp (``np.rint``, outside = 0) reduced at once to
  per-label counts for Dice, without storing the warped volume.
- :func:`ref_pass` / :func:`collect_bins` / :func:`jacobian_stats`: moments, max
  and a histogram per *combo*, one id per voxel naming the set of regions it belongs to
  (:mod:`solver.fastscore` combines the combos into regions); order statistics are exact.

Compilation: ``cache=True`` writes the machine code beside this file (or under
``NUMBA_CACHE_DIR``), so a process compiles once per machine; :func:`warm` runs every kernel on a
tiny grid, and the scoring workers call it at start so that the first submission is not slow.
Threads: the per-voxel kernels use ``prange`` over z-slices (``NUMBA_NUM_THREADS``); the
reductions are serial passes, so their sums do not depend on the number of threads.

Threading layer: ``workqueue`` unless ``NUMBA_THREADING_LAYER`` says otherwise. numba's default on
Linux is GNU OpenMP, which is not fork-safe: a process that forks after a parallel kernel ran (a
Celery prefork pool after the warm-up, a scoring child, multiprocessing) has its child terminated
("fork() called from a process already using GNU OpenMP"). ``workqueue`` survives a fork but not
two threads launching kernels at once, so every launch goes through :data:`LAUNCH_LOCK`
(:func:`solver.fastscore.score_compiled`, :func:`warm`). TBB would be both, but PyPI's ``tbb`` wheel
puts ``libtbb`` where a venv's loader does not look.
"""
from __future__ import annotations

import logging
import os
import threading

import numba
import numpy as np
from numba import prange

log = logging.getLogger(__name__)
if not os.environ.get("NUMBA_THREADING_LAYER"):
    numba.config.THREADING_LAYER = "workqueue"  # fork-safe (module docstring); set before any launch
LAUNCH_LOCK = threading.RLock()  # workqueue is not thread-safe: one launching thread at a time

HIST_BITS = 12  # order statistics: 4096 bins over the float64 bits of the values' range ...
N_BINS = 1 << HIST_BITS
HIST_LOW = 2.0 ** -40  # ... values below this (and zeros) share the lowest bin
HIST_LOW_KEY = np.int64(np.float64(HIST_LOW).view(np.uint64))


@numba.njit(cache=True, inline="always")
def _lerp_axis(c, n):
    """Clamped coordinate -> (lower index, upper index, weight of the upper one)."""
    if c < 0.0:
        c = 0.0
    elif c > n - 1:
        c = n - 1.0
    i0 = int(c)  # c >= 0 here: truncation is floor
    if i0 > n - 2:
        i0 = max(n - 2, 0)
    t = c - i0
    i1 = min(i0 + 1, n - 1)
    return i0, i1, t


@numba.njit(cache=True, parallel=True)
def compose_norm(a, b, inv, out):
    """out[z, y, x] = |a(x) + b(x + a(x))| for fields a, b (Z, Y, X, 3) mm on one grid; ``inv`` is
    d index / d p (3, 3), index order (i, j, k). b is trilinear, clamped at the border."""
    nz, ny, nx = a.shape[0], a.shape[1], a.shape[2]
    q00, q01, q02 = inv[0, 0], inv[0, 1], inv[0, 2]  # locals: not reloaded after every store to out
    q10, q11, q12 = inv[1, 0], inv[1, 1], inv[1, 2]
    q20, q21, q22 = inv[2, 0], inv[2, 1], inv[2, 2]
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                d0, d1, d2 = np.float64(a[z, y, x, 0]), np.float64(a[z, y, x, 1]), np.float64(a[z, y, x, 2])
                ci = x + (q00 * d0 + q01 * d1 + q02 * d2)
                cj = y + (q10 * d0 + q11 * d1 + q12 * d2)
                ck = z + (q20 * d0 + q21 * d1 + q22 * d2)
                k0, k1, tk = _lerp_axis(ck, nz)
                j0, j1, tj = _lerp_axis(cj, ny)
                i0, i1, ti = _lerp_axis(ci, nx)
                w00, w01 = (1.0 - tk) * (1.0 - tj), (1.0 - tk) * tj
                w10, w11 = tk * (1.0 - tj), tk * tj
                s = 0.0
                for c in range(3):
                    v = (w00 * (b[k0, j0, i0, c] * (1.0 - ti) + b[k0, j0, i1, c] * ti)
                         + w01 * (b[k0, j1, i0, c] * (1.0 - ti) + b[k0, j1, i1, c] * ti)
                         + w10 * (b[k1, j0, i0, c] * (1.0 - ti) + b[k1, j0, i1, c] * ti)
                         + w11 * (b[k1, j1, i0, c] * (1.0 - ti) + b[k1, j1, i1, c] * ti))
                    r = np.float64(a[z, y, x, c]) + v
                    s += r * r
                out[z, y, x] = np.sqrt(s)
    return out


@numba.njit(cache=True, inline="always")
def _step(i, n):
    """np.gradient's neighbours along an axis of size n at index i: (lo, hi); (i, i) when n == 1."""
    i = np.int64(i)
    lo = i - 1 if i > 0 else i
    hi = i + 1 if i < n - 1 else i
    return np.int64(lo), np.int64(hi)


@numba.njit(cache=True, inline="always")
def _grad_row(f, inv, z, y, x, c, nz, ny, nx):
    """Row c of I + ∇u at one voxel: δ_cb + Σ_a ∂u_c/∂idx_a inv[a, b] (np.gradient differences)."""
    klo, khi = _step(z, nz)
    jlo, jhi = _step(y, ny)
    ilo, ihi = _step(x, nx)
    g0 = (f[z, y, ihi, c] - f[z, y, ilo, c]) / (ihi - ilo) if ihi > ilo else 0.0  # along index i
    g1 = (f[z, jhi, x, c] - f[z, jlo, x, c]) / (jhi - jlo) if jhi > jlo else 0.0
    g2 = (f[khi, y, x, c] - f[klo, y, x, c]) / (khi - klo) if khi > klo else 0.0
    r0 = (1.0 if c == 0 else 0.0) + g0 * inv[0, 0] + g1 * inv[1, 0] + g2 * inv[2, 0]
    r1 = (1.0 if c == 1 else 0.0) + g0 * inv[0, 1] + g1 * inv[1, 1] + g2 * inv[2, 1]
    r2 = (1.0 if c == 2 else 0.0) + g0 * inv[0, 2] + g1 * inv[1, 2] + g2 * inv[2, 2]
    return r0, r1, r2


@numba.njit(cache=True, inline="always")
def _det_at(f, inv, z, y, x, nz, ny, nx):
    """det(I + ∇u) at one voxel (the cofactor expansion of solver.fields.jacobian_determinant)."""
    m00, m01, m02 = _grad_row(f, inv, z, y, x, 0, nz, ny, nx)
    m10, m11, m12 = _grad_row(f, inv, z, y, x, 1, nz, ny, nx)
    m20, m21, m22 = _grad_row(f, inv, z, y, x, 2, nz, ny, nx)
    return (m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20))


@numba.njit(cache=True, parallel=True)
def jacobian_det(f, inv, out):
    """out = det(I + ∇u) of a field (Z, Y, X, 3) mm, ``inv`` = d index / d p (3, 3) (i, j, k)."""
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                out[z, y, x] = _det_at(f, inv, z, y, x, nz, ny, nx)
    return out


@numba.njit(cache=True)
def merge_moments(n, mean, m2):
    """Merge per-slice (rows) Welford moments per column in row order (Chan et al.): -> n, mean, m2."""
    k = n.shape[1]
    tn = np.zeros(k, np.int64)
    tm = np.zeros(k)
    t2 = np.zeros(k)
    for z in range(n.shape[0]):
        for c in range(k):
            nb = n[z, c]
            if nb == 0:
                continue
            na = tn[c]
            tot = na + nb
            d = mean[z, c] - tm[c]
            tm[c] += d * nb / tot
            t2[c] += m2[z, c] + d * d * na * nb / tot
            tn[c] = tot
    return tn, tm, t2


@numba.njit(cache=True, parallel=True)
def jacobian_stats(f, inv, combo, n_combos):
    """Per combo (``combo`` flat uint16 on f's grid, 0 = none): count, folds (det J <= 0) and the
    mean and centred second moment of log(max(det J, 1e-9)), without storing det J. Welford per
    z-slice, merged in slice order: the result does not depend on the number of threads."""
    nz, ny, nx = f.shape[0], f.shape[1], f.shape[2]
    n = np.zeros((nz, n_combos), np.int64)
    nf = np.zeros((nz, n_combos), np.int64)
    mean = np.zeros((nz, n_combos))
    m2 = np.zeros((nz, n_combos))
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                c = combo[(z * ny + y) * nx + x]
                if c == 0:
                    continue
                d = _det_at(f, inv, z, y, x, nz, ny, nx)
                if d <= 0.0:
                    nf[z, c] += 1
                v = np.log(d if d > 1e-9 else 1e-9)
                n[z, c] += 1
                delta = v - mean[z, c]
                mean[z, c] += delta / n[z, c]
                m2[z, c] += delta * (v - mean[z, c])
    tn, tm, t2 = merge_moments(n, mean, m2)
    return tn, nf.sum(axis=0), tm, t2


@numba.njit(cache=True, parallel=True)
def label_overlap(src, field, inv, own, n_labels):
    """Counts (n_labels,) x 3 for Dice: [warped == l, own == l, both], warped = src(rint(x + field(x)))
    (0 outside the grid), ``src`` and ``own`` (Z, Y, X) labels in [0, n_labels)."""
    nz, ny, nx = src.shape
    acc = np.zeros((nz, 3, n_labels), np.int64)
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                d0, d1, d2 = field[z, y, x, 0], field[z, y, x, 1], field[z, y, x, 2]
                ii = np.rint(x + (inv[0, 0] * d0 + inv[0, 1] * d1 + inv[0, 2] * d2))
                jj = np.rint(y + (inv[1, 0] * d0 + inv[1, 1] * d1 + inv[1, 2] * d2))
                kk = np.rint(z + (inv[2, 0] * d0 + inv[2, 1] * d1 + inv[2, 2] * d2))
                w = 0
                if 0 <= ii < nx and 0 <= jj < ny and 0 <= kk < nz:
                    w = src[int(kk), int(jj), int(ii)]
                o = own[z, y, x]
                acc[z, 0, w] += 1
                acc[z, 1, o] += 1
                if w == o:
                    acc[z, 2, w] += 1
    return acc.sum(axis=0)


@numba.njit(cache=True, inline="always")
def _key(v):
    """A monotone integer key of a float64: its bits, below 2**HIST_LOW_EXP (and v <= 0) clamped there."""
    if v <= HIST_LOW:
        return HIST_LOW_KEY
    return np.int64(np.float64(v).view(np.uint64))


@numba.njit(cache=True, inline="always")
def _hbin(v, lo, shift):
    """Monotone histogram bin in [0, N_BINS): (key(v) - lo) >> shift, for key(v) >= lo."""
    return (_key(v) - lo) >> shift


@numba.njit(cache=True)
def key_range(v, combo):
    """(lowest, highest) key of v over voxels with combo != 0 (see :func:`hist_shape`)."""
    lo = np.int64(np.iinfo(np.int64).max)
    hi = HIST_LOW_KEY
    for i in range(v.shape[0]):
        if combo[i] != 0:
            k = _key(v[i])
            lo = min(lo, k)
            hi = max(hi, k)
    return min(lo, hi), hi


def hist_shape(lo: int, hi: int) -> int:
    """The shift that maps keys lo .. hi into N_BINS bins: adapts the bin width to the values' spread."""
    return max(0, int(hi - lo).bit_length() - HIST_BITS)


@numba.njit(cache=True)
def ref_pass(eps, um, floor, combo, n_combos, lo, shift):
    """Per combo (``combo`` (N,) uint16; 0 = no region): count, mean, centred second moment (Welford)
    and max of ε with a histogram of _hbin(ε) (n_combos, N_BINS); the same moments of ε/|u| over
    |u| > floor. Serial, so the sums do not depend on threads. Returns (n, mean, m2, mx, hist,
    n_rel, mean_rel, m2_rel)."""
    n = np.zeros(n_combos, np.int64)
    mean = np.zeros(n_combos)
    m2 = np.zeros(n_combos)
    mx = np.full(n_combos, -np.inf)
    hist = np.zeros((n_combos, N_BINS), np.int64)
    nr = np.zeros(n_combos, np.int64)
    meanr = np.zeros(n_combos)
    m2r = np.zeros(n_combos)
    for i in range(eps.shape[0]):
        c = combo[i]
        if c == 0:
            continue
        x = eps[i]
        n[c] += 1
        d = x - mean[c]
        mean[c] += d / n[c]
        m2[c] += d * (x - mean[c])
        if x > mx[c]:
            mx[c] = x
        hist[c, _hbin(x, lo, shift)] += 1
        if um[i] > floor:
            q = x / um[i]
            nr[c] += 1
            d = q - meanr[c]
            meanr[c] += d / nr[c]
            m2r[c] += d * (q - meanr[c])
    return n, mean, m2, mx, hist, nr, meanr, m2r


@numba.njit(cache=True)
def collect_bins(v, combo, wanted, offsets, lo, shift):
    """Values whose bin is wanted[c, bin] for their combo c, packed per combo at offsets[c].."""
    out = np.empty(offsets[-1])
    fill = offsets[:-1].copy()
    for i in range(v.shape[0]):
        c = combo[i]
        if c == 0:
            continue
        if wanted[c, _hbin(v[i], lo, shift)]:
            out[fill[c]] = v[i]
            fill[c] += 1
    return out


def warm() -> None:
    """Compile (or load from the cache) every kernel for the dtypes the scorer passes (float32 and
    float64 fields, uint8 and int32 labels) on a tiny grid: call once at worker start."""
    with LAUNCH_LOCK:
        _warm()


def _warm() -> None:
    rng = np.random.default_rng(0)
    f64 = rng.normal(0.0, 0.3, (3, 4, 5, 3))
    inv = np.eye(3)
    out = np.empty((3, 4, 5))
    combo = np.ones(out.size, np.uint16)
    for fa in (f64, f64.astype(np.float32)):
        for fb in (f64, f64.astype(np.float32)):
            compose_norm(fa, fb, inv, out)
        jacobian_stats(fa, inv, combo, 2)
        for dt in (np.uint8, np.int32):
            lab = np.zeros((3, 4, 5), dt)
            label_overlap(lab, fa, inv, lab, 1)
    v = out.ravel().copy()
    lo, hi = key_range(v, combo)
    ref_pass(v, v, 0.5, combo, 2, lo, hist_shape(lo, hi))
    collect_bins(v, combo, np.zeros((2, N_BINS), np.bool_), np.zeros(3, np.int64), lo, hist_shape(lo, hi))
    log.info("scoring kernels ready (numba %s, %d threads)", numba.__version__, numba.get_num_threads())
