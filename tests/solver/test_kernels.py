"""The compiled scorer (solver.kernels, solver.fastscore) against the numpy path, to 1e-6 mm, and on
exact identities: every kernel on random smooth fields, edge voxels, points far outside the grid."""
import numpy as np
import pytest
from scipy import ndimage

from solver import kernels as K
from solver.fastscore import combo_layout, kernels_choice, order_stats
from solver.fields import composition_residual, jacobian_determinant, norm, sample_labels_displaced
from solver.grid import Grid
from solver.scoring import CaseTruth, score_field
from tests.factories import affine_case

TOL = 1e-6
ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _rot(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


GRIDS = {
    "axes": Grid(size=(17, 13, 11), spacing=(1.5, 1.0, 2.0), origin=(-10.0, 5.0, 3.0)),
    "oblique": Grid(size=(16, 14, 9), spacing=(1.2, 0.9, 2.5), origin=(3.0, -4.0, 1.0),
                    direction=tuple((_rot(30.0) @ np.diag([1, -1, -1])).ravel())),
    "thin": Grid(size=(9, 2, 1), spacing=(1.0, 1.0, 1.0)),  # an axis of 2 voxels and one of 1
}


def smooth_field(grid, amp_mm, seed, sigma=2.0):
    """Gaussian-smoothed noise (Z, Y, X, 3), mm, with max |component| = amp_mm."""
    rng = np.random.default_rng(seed)
    f = np.stack([ndimage.gaussian_filter(rng.normal(size=grid.shape), sigma, mode="nearest") for _ in range(3)], -1)
    return f * (amp_mm / max(np.abs(f).max(), 1e-12))


def inv_of(grid):
    return np.linalg.inv(grid.index_to_physical_matrix)


@pytest.mark.parametrize("name", list(GRIDS))
@pytest.mark.parametrize("amp", [0.7, 6.0, 60.0])  # inside, near the border, far outside the grid
def test_composition_matches_map_coordinates(name, amp):
    grid = GRIDS[name]
    a, b = smooth_field(grid, amp, 1), smooth_field(grid, 3.0, 2)
    ref = norm(composition_residual(a, grid, b, grid))
    out = K.compose_norm(a, b, inv_of(grid), np.empty(grid.shape))
    np.testing.assert_allclose(out, ref, atol=TOL, rtol=0)
    if amp == 60.0:  # the test reaches the clamped border: most points leave the grid
        idx = grid.displaced_coordinates(a)
        assert (np.any(idx < 0, axis=0) | np.any(idx > np.array(grid.shape)[:, None, None, None] - 1, axis=0)).mean() > 0.3
    # float32 fields give the float64 result of their exact values
    out32 = K.compose_norm(a.astype(np.float32), b.astype(np.float32), inv_of(grid), np.empty(grid.shape))
    ref32 = norm(composition_residual(a.astype(np.float32).astype(float), grid, b.astype(np.float32).astype(float), grid))
    np.testing.assert_allclose(out32, ref32, atol=TOL, rtol=0)


def test_composition_identities():
    grid = GRIDS["oblique"]
    zero = np.zeros(grid.shape + (3,))
    assert np.array_equal(K.compose_norm(zero, zero, inv_of(grid), np.empty(grid.shape)), np.zeros(grid.shape))
    # an affine map and its exact inverse: trilinear interpolation of an affine field is exact
    A = np.array([[0.02, 0.01, 0.0], [0.0, -0.01, 0.01], [0.01, 0.0, 0.03]])
    t = np.array([0.3, -0.2, 0.4])
    x = grid.voxel_centers()
    u = x @ A.T + t
    M = np.linalg.inv(np.eye(3) + A)
    w = x @ (M - np.eye(3)).T - M @ t
    eps = K.compose_norm(u, w, inv_of(grid), np.empty(grid.shape))
    inner = (slice(2, -2),) * 3  # points that leave the grid get the border value
    assert eps[inner].max() < 1e-10
    # a pure translation by whole voxels along i: the shifted field is read back exactly inside
    shift = np.zeros(grid.shape + (3,))
    shift[...] = grid.index_to_physical_matrix[:, 0] * 2.0
    b = smooth_field(grid, 2.0, 5)
    eps = K.compose_norm(shift, b, inv_of(grid), np.empty(grid.shape))
    expect = norm(shift[:, :, :-2] + b[:, :, 2:])
    np.testing.assert_allclose(eps[:, :, :-2], expect, atol=1e-12)


@pytest.mark.parametrize("name", list(GRIDS))
def test_jacobian_matches_numpy_gradient(name):
    grid = GRIDS[name]
    f = smooth_field(grid, 4.0, 3, sigma=1.0)  # large enough to fold somewhere
    ref = jacobian_determinant(f, grid)
    np.testing.assert_allclose(K.jacobian_det(f, inv_of(grid), np.empty(grid.shape)), ref, atol=1e-9, rtol=0)
    combo = np.ones(grid.n_voxels, np.uint16)
    n, folds, mean, m2 = K.jacobian_stats(f, inv_of(grid), combo, 2)
    logj = np.log(np.clip(ref, 1e-9, None))
    assert n[1] == grid.n_voxels and folds[1] == int((ref <= 0).sum())
    assert mean[1] == pytest.approx(logj.mean(), abs=TOL)
    assert np.sqrt(m2[1] / n[1]) == pytest.approx(logj.std(), abs=TOL)


def test_jacobian_of_identity_is_one_everywhere():
    grid = GRIDS["oblique"]
    j = K.jacobian_det(np.zeros(grid.shape + (3,)), inv_of(grid), np.empty(grid.shape))
    np.testing.assert_allclose(j, 1.0, atol=1e-14)


@pytest.mark.parametrize("name", ["axes", "oblique"])
def test_label_warp_counts_match_nearest_sampling(name):
    grid = GRIDS[name]
    rng = np.random.default_rng(4)
    src = ndimage.median_filter(rng.integers(0, 5, grid.shape), 3).astype(np.uint8)
    own = np.roll(src, 1, axis=2)
    f = smooth_field(grid, 8.0, 6)  # many samples round outside the grid: label 0 there
    warped = sample_labels_displaced(src, grid, f)
    counts = K.label_overlap(src, f, inv_of(grid), own, 5)
    for lid in range(5):
        assert counts[0, lid] == (warped == lid).sum()
        assert counts[1, lid] == (own == lid).sum()
        assert counts[2, lid] == ((warped == lid) & (own == lid)).sum()
    # half-voxel displacements: np.rint rounds half to even, and so do the kernels
    half = np.zeros(grid.shape + (3,))
    half[...] = grid.index_to_physical_matrix[:, 0] * 0.5
    warped = sample_labels_displaced(src, grid, half)
    counts = K.label_overlap(src, half, inv_of(grid), own, 5)
    assert all(counts[0, lid] == (warped == lid).sum() for lid in range(5))


@pytest.mark.parametrize("values", ["broad", "narrow", "constant", "zeros", "tiny"])
def test_order_statistics_are_numpys_percentiles(values):
    rng = np.random.default_rng(7)
    n = 20011
    v = {"broad": rng.lognormal(0.0, 2.0, n), "narrow": 0.0173 + 1e-9 * rng.normal(size=n),
         "constant": np.full(n, 0.25), "zeros": np.where(rng.random(n) < 0.7, 0.0, rng.random(n)),
         "tiny": rng.random(n) * 1e-13}[values]
    masks = {"all": np.ones(n, bool), "half": rng.random(n) < 0.5, "few": np.arange(n) < 3,
             "one": np.arange(n) == 5, "none": np.zeros(n, bool)}
    combo, member = combo_layout(masks)
    lo, hi = K.key_range(v, combo)
    res = K.ref_pass(v, v + 1.0, 0.5, combo, member.shape[0], lo, K.hist_shape(lo, hi))
    pct = order_stats(v, combo, member, res[4], lo, K.hist_shape(lo, hi))
    for r, m in enumerate(masks.values()):
        if m.any():
            np.testing.assert_allclose(pct[r], np.percentile(v[m], [50.0, 95.0]), atol=1e-15, rtol=1e-15)
        else:
            assert np.isnan(pct[r]).all()


def _truth(case):
    return CaseTruth(grid=case.grid, forward=case.forward, inverse=case.inverse, valid=case.valid,
                     reference_labels=case.reference_labels, deformed_labels=case.deformed_labels,
                     labels_table=case.labels_table)


def _flat(d, pre=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, pre + k + "/")
        else:
            yield pre + k, v


def assert_same_scores(a, b):
    fa, fb = dict(_flat(a)), dict(_flat(b))
    assert fa.keys() == fb.keys()
    for k in fa:
        if fa[k] is None or fb[k] is None:
            assert fa[k] is None and fb[k] is None, k
        else:
            assert fb[k] == pytest.approx(fa[k], abs=TOL, rel=0), k


@pytest.mark.parametrize("convention", ["inverse", "forward"])
@pytest.mark.parametrize("which", ["exact", "zero", "smooth", "folded", "float32", "far"])
def test_score_field_paths_agree(convention, which):
    case = affine_case(t=np.array([1.2, -0.5, 0.8]))
    truth = _truth(case)
    g = case.grid
    exact = case.inverse if convention == "inverse" else case.forward
    field = {"exact": exact, "zero": np.zeros(g.shape + (3,)),
             "smooth": exact + smooth_field(g, 1.5, 8),
             "folded": exact + smooth_field(g, 6.0, 9, sigma=0.7),
             "float32": (exact + smooth_field(g, 1.0, 10)).astype(np.float32),
             "far": exact + smooth_field(g, 80.0, 11)}[which]
    a = score_field(truth, field, convention, kernels="numpy")
    b = score_field(truth, field, convention, kernels="numba")
    assert_same_scores(a, b)
    if which == "folded":
        assert a["domain"]["fold_fraction"]["mean"] > 0  # the comparison covered folds
    if which == "zero" and convention == "inverse":  # ε of the zero field is the true motion itself
        for region, r in b.items():
            assert r["eps_abs"]["mean"] == pytest.approx(r["truth_disp"]["mean"], abs=1e-5)


def test_identity_truth_and_identity_field_score_zero():
    case = affine_case(A=np.zeros((3, 3)), t=np.zeros(3))
    truth = _truth(case)
    s = score_field(truth, np.zeros(case.grid.shape + (3,)), "inverse", kernels="numba")
    for region, r in s.items():
        assert r["eps_abs"]["max"] == 0.0 and r["eps_abs"]["median"] == 0.0
        assert r["fold_fraction"]["mean"] == 0.0 and r["sdlogj"]["mean"] == 0.0
        assert r["eps_rel"]["mean"] is None  # no voxel moves more than the floor
    assert s["prostate"]["dice"]["mean"] == 1.0


def test_kernels_choice(monkeypatch):
    monkeypatch.setenv("PHYSREG_KERNELS", "numpy")
    assert kernels_choice() == "numpy" and kernels_choice("numba") == "numba"
    monkeypatch.delenv("PHYSREG_KERNELS")
    assert kernels_choice() == "numba"
    with pytest.raises(ValueError):
        kernels_choice("cuda")


def test_warm_runs_every_kernel():
    K.warm()  # compiles or loads each signature the scorer uses; raises on a typing error
    assert {"float32", "float64"} <= {str(sig[0].dtype) for sig in K.compose_norm.signatures}
