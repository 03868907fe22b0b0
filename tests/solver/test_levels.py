"""Discretization estimate and level selection (solver/levels.py): exact on geometric sequences, monotone in F."""
import pytest

from solver.levels import level_estimates


def _diffs(seq):
    return [{r: {"mean": v} for r, v in d.items()} for d in seq]


def test_estimate_is_exact_for_a_geometric_sequence_with_the_contraction_f():
    # errors e_k = E F^k; differences d_k = e_k - e_k+1; the estimate sums the differences still to come
    for F in (0.25, 0.5, 0.68):
        e = [0.4 * F ** k for k in range(4)]
        d = _diffs([{"prostate": e[k] - e[k + 1], "domain": 0.5 * (e[k] - e[k + 1])} for k in range(3)])
        for k in range(4):
            est = level_estimates(d, [False] * 4, k, contraction=F)
            assert est["regions"]["prostate"] == pytest.approx(e[k], rel=1e-12)
            assert est["regions"]["domain"] == pytest.approx(0.5 * e[k], rel=1e-12)
            assert est["worst_region"] == "prostate"
        assert "F/(1-F)" in level_estimates(d, [False] * 4, 3, contraction=F)["kind"]["prostate"]


def test_a_slower_contraction_never_gives_a_smaller_estimate():
    d = _diffs([{"prostate": 0.3}, {"prostate": 0.1}])
    ests = [level_estimates(d, [False] * 3, 2, contraction=F)["regions"]["prostate"] for F in (0.2, 0.5, 0.7)]
    assert ests == sorted(ests) and ests[1] == pytest.approx(0.1)
    # a coarser level carries every difference below it plus the finest level's error
    assert level_estimates(d, [False] * 3, 0, contraction=0.5)["regions"]["prostate"] == pytest.approx(0.5)


def test_local_levels_speak_for_no_region():
    d = _diffs([{"prostate": 0.8, "rectum": 0.2}, {"prostate": 0.01, "rectum": 0.0}])
    est = level_estimates(d, [False, False, True], 1, contraction=0.5)
    # a local (prostate-only) level misses the error carried in from the surroundings: not its 0.01
    assert est["regions"]["prostate"] == pytest.approx(0.8) and est["regions"]["rectum"] == pytest.approx(0.2)
    carried = level_estimates(d, [False, False, True], 2, contraction=0.5)
    assert carried["regions"] == est["regions"] and "carried" in carried["kind"]["prostate"]


def test_the_contraction_follows_the_load_type():
    from solver.levels import CALIBRATION, CONTRACTION, contraction_for
    from solver.scene import MatchLoad, PressureLoad, SurfaceLoad
    assert contraction_for(PressureLoad()) == (CONTRACTION["pressure"], "pressure")
    assert contraction_for(SurfaceLoad())[1] == contraction_for(MatchLoad())[1] == "dirichlet"
    assert all(0.0 < F < 1.0 for F in CONTRACTION.values())
    for kind, (lo, hi) in CALIBRATION["range_on_fit"].items():  # the fitted F lies inside what it was fitted on
        assert lo <= CONTRACTION[kind] <= hi


def test_every_region_in_the_differences_gets_an_estimate():
    d = _diffs([{"domain": 0.1, "fat": 0.3, "prostate": 0.2}])
    est = level_estimates(d, [False] * 2, 1, contraction=0.5)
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
