"""Discretization estimate and level selection (solver/levels.py): exact on geometric sequences, never optimistic."""
import pytest

from solver.levels import level_estimates


def _diffs(seq):
    return [{r: {"mean": v} for r, v in d.items()} for d in seq]


def test_richardson_estimate_is_exact_for_a_geometric_sequence():
    # errors e_k = E 2^(-p k); differences d_k = e_k - e_k+1
    for p in (1.0, 1.5, 2.0):
        e = [0.4 * 2.0 ** (-p * k) for k in range(4)]
        d = _diffs([{"prostate": e[k] - e[k + 1], "domain": 0.5 * (e[k] - e[k + 1])} for k in range(3)])
        for k in (1, 2):
            est = level_estimates(d, [False] * 4, k)
            assert est["regions"]["prostate"] == pytest.approx(e[k], rel=1e-12)
            assert est["worst_region"] == "prostate" and "richardson" in est["kind"]["prostate"]
        last = level_estimates(d, [False] * 4, 3)       # finest: extrapolated from the last difference
        assert last["regions"]["prostate"] == pytest.approx(e[3], rel=1e-12) and "extrapolated" in last["kind"]["prostate"]


def test_estimate_rate_is_clamped_and_local_levels_speak_for_no_region():
    d = _diffs([{"prostate": 0.8, "rectum": 0.2}, {"prostate": 0.01, "rectum": 0.0}])
    est = level_estimates(d, [False, False, True], 1)
    # a local (prostate-only) level misses the error carried in from the surroundings: not its 0.01
    assert est["regions"]["prostate"] == pytest.approx(0.8) and "extrapolated" in est["kind"]["prostate"]
    assert est["regions"]["rectum"] == pytest.approx(0.2)
    assert est["worst_region"] == "prostate"
    uni = level_estimates(d, [False] * 3, 1)
    assert uni["regions"]["prostate"] == pytest.approx(0.01 * 4 / 3)          # observed rate 6.3 -> 2
    slow = level_estimates(_diffs([{"prostate": 0.1}, {"prostate": 0.09}]), [False] * 3, 1)
    assert slow["regions"]["prostate"] == pytest.approx(0.09 * 2)             # observed 0.15 -> 1
    two = level_estimates(_diffs([{"prostate": 0.1}]), [False] * 2, 0)
    assert two["regions"]["prostate"] == pytest.approx(0.2) and "x2" in two["kind"]["prostate"]


def test_every_region_in_the_differences_gets_an_estimate():
    d = _diffs([{"domain": 0.1, "fat": 0.3, "prostate": 0.2}])
    est = level_estimates(d, [False] * 2, 1)
    assert set(est["regions"]) == {"domain", "fat", "prostate"}
    assert est["worst_region"] == "fat" and est["estimate_mm"] == pytest.approx(0.3)


def test_truth_uncertainty_is_the_largest_term_and_never_smaller_for_an_unmeasured_region():
    from solver.uncertainty import truth_uncertainty
    report = {"chosen_fine_voxels": 1.0, "levels": [
        {"fine_voxels": 2.0, "region_estimates_mm": {"domain": 9.0}},
        {"fine_voxels": 1.0, "region_estimates_mm": {"domain": 0.02, "prostate": 0.05}}]}
    box = {"regions": {"domain": {"mean": 0.03}, "prostate": {"mean": 0.001}}}
    self_score = {"domain": {"p95": 0.01}, "prostate": {"p95": 0.08}, "fat": {"p95": 0.001}}
    u, parts = truth_uncertainty(self_score, report, box, self_score)
    assert u == {"domain": pytest.approx(0.03), "prostate": pytest.approx(0.08), "fat": pytest.approx(0.05)}
    assert parts["fat"] == {"discretization": 0.05, "box": 0.03, "interpolation_p95": 0.001}
    none, _ = truth_uncertainty(["domain"], {"levels": []}, None, {})
    assert none == {"domain": None}


def test_growing_differences_give_no_optimistic_estimate():
    grow = level_estimates(_diffs([{"prostate": 0.05}, {"prostate": 0.08}]), [False] * 3, 1)
    assert grow["regions"]["prostate"] == pytest.approx(0.16)  # the larger difference x 2
    assert "not converging" in grow["kind"]["prostate"]
    last = level_estimates(_diffs([{"prostate": 0.05}, {"prostate": 0.08}]), [False] * 3, 2)
    # the finest level: not extrapolated with a clamped rate (0.08 / (2 - 1) = 0.08 would be optimistic)
    assert last["regions"]["prostate"] == pytest.approx(0.16) and "not converging" in last["kind"]["prostate"]


def test_a_rate_observed_with_a_level_coarser_than_a_voxel_is_not_trusted():
    d = _diffs([{"rectum": 0.3}, {"rectum": 0.075}])                     # observed rate 2
    trusted = level_estimates(d, [False] * 3, 2)
    assert trusted["regions"]["rectum"] == pytest.approx(0.075 / 3)
    coarse = level_estimates(d, [False] * 3, 2, coarse=[True, False, False])
    assert coarse["regions"]["rectum"] == pytest.approx(0.075)           # the pessimistic rate 1
    assert "not trusted" in coarse["kind"]["rectum"]
    # differences that grow are never extrapolated, trusted or not
    grow = level_estimates(_diffs([{"rectum": 0.05}, {"rectum": 0.08}]), [False] * 3, 2, coarse=[True] * 3)
    assert grow["regions"]["rectum"] == pytest.approx(0.16)
