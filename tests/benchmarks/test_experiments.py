"""The experiment harness: failures are records, never crashes; Pareto front; failure definition."""
import pytest

from benchmarks.experiments.common import failure, trial
from benchmarks.experiments.speed_accuracy import pareto
from benchmarks.experiments.table1 import PAPER, findings
from solver.bundle import write_bundle
from tests.factories import smooth_affine_case


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return write_bundle(tmp_path_factory.mktemp("c") / "t" / "exp-1.h5", smooth_affine_case("exp-1"))


def test_a_raising_method_and_a_missing_case_are_failed_records(bundle, tmp_path):
    rec = trial(bundle, "demons", {"iterations": -1})
    assert rec["status"] == "failed" and "iterations" in rec["reason"]
    rec = trial(tmp_path / "missing.h5", "identity")
    assert rec["status"] == "failed" and rec["reason"]
    assert failure(rec) == rec["reason"]


def test_a_slow_method_times_out_as_a_record(bundle):
    rec = trial(bundle, "viscous-fluid", {"iterations": 5000, "levels": 1}, timeout_s=1.0)
    assert rec["status"] == "timeout" and rec["wall_s"] < 15


def test_identity_trial_fails_by_definition_and_scores_mean_displacement(bundle):
    rec = trial(bundle, "identity")
    p = rec["scores"]["prostate"]
    assert rec["status"] == "ok" and p["eps_abs_mean"] == pytest.approx(p["truth_disp_mean"], rel=1e-9)
    assert "prostate eps_abs" in failure(rec)  # ε = |u| > 50 % of |u|


def test_failure_definition_on_folding_and_nonfinite():
    base = {"status": "ok", "finite": True, "scores": {"prostate": {"eps_abs_mean": 0.1, "truth_disp_mean": 1.0},
                                                       "domain": {"fold_fraction": 0.0}}}
    assert failure(base) is None
    assert "folding" in failure({**base, "scores": {**base["scores"], "domain": {"fold_fraction": 0.02}}})
    assert failure({**base, "finite": False}) == "non-finite field"


def test_pareto_front_keeps_exactly_the_non_dominated_points():
    pts = [(1.0, 5.0), (2.0, 3.0), (3.0, 4.0), (4.0, 1.0), (0.5, 9.0), (2.0, 2.5)]
    front = pareto(pts)
    assert [pts[i] for i in front] == [(0.5, 9.0), (1.0, 5.0), (2.0, 2.5), (4.0, 1.0)]
    for i, p in enumerate(pts):
        dominated = any(q[0] <= p[0] and q[1] <= p[1] and q != p for q in pts)
        assert (i in front) == (not dominated)


def test_the_papers_own_numbers_reproduce_its_findings():
    """The claims checker, fed the paper's Table 1, must find the paper's findings (prostate and domain)."""
    got = {f["finding"]: f["holds"] for f in findings(PAPER)}
    assert got["exp1, domain: Demons has the lowest ε_abs"] and got["exp1, prostate: Demons has the lowest ε_abs"]
    assert got["exp1, domain: level-set has the highest ε_abs"]
    assert got["prostate: exp2 errors smaller than exp1 (every method)"]


def test_stability_limit_is_the_first_failure_above_a_pass():
    from benchmarks.experiments.stability import limits
    rows = [{"magnitude": m, "failure": f} for m, f in ((4.0, "folding"), (0.5, "rel"), (1.0, None), (2.0, None),
                                                         (8.0, "raised"))]
    lim = limits(rows)
    assert lim == {"failing": [0.5, 4.0, 8.0], "first_pass": 1.0, "breaks_at": 4.0, "reason": "folding"}
    assert limits([{"magnitude": 1.0, "failure": "x"}])["breaks_at"] is None


def test_noise_of_the_ladder_has_its_sigma_its_own_realisation_per_seed_and_a_ct_spectrum(bundle):
    """White noise is flat in frequency. The case's CT model (a ramp-filtered noise power spectrum with a
    Hann cutoff, as filtered back-projection leaves it) is weak near zero frequency and near Nyquist.
    Both have exactly the σ asked for, and each seed is its own realisation."""
    import numpy as np

    from benchmarks.experiments.common import added_noise
    from benchmarks.local import LocalCase
    case = LocalCase.open(bundle)

    def shells(model):  # mean power in frequency shells, over 8 realisations: (low, mid, high) / mid
        pw = np.mean([np.abs(np.fft.fftn(added_noise(case, 40.0, s, model))) ** 2 for s in range(8)], axis=0)
        k = np.sqrt(sum(np.meshgrid(*[np.fft.fftfreq(n) ** 2 for n in pw.shape], indexing="ij", sparse=True)))
        low, mid, high = (pw[(k > a) & (k < b)].mean() for a, b in ((0.0, 0.1), (0.2, 0.3), (0.5, 0.9)))
        return low / mid, high / mid

    for model in ("ct", "white"):
        a, b = added_noise(case, 40.0, 1, model), added_noise(case, 40.0, 2, model)
        assert a.shape == case.truth.grid.shape and a.std() == pytest.approx(40.0, rel=1e-4)
        assert np.array_equal(a, added_noise(case, 40.0, 1, model))
        assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.05
    low, high = shells("ct")
    assert low < 0.6 and high < 0.3
    low, high = shells("white")
    assert 0.8 < low < 1.25 and 0.8 < high < 1.25
    with pytest.raises(ValueError, match="noise model"):
        added_noise(case, 40.0, 1, "pink")


def test_a_noise_level_fails_when_most_of_its_realisations_fail():
    from benchmarks.experiments.stability import pooled
    rows = [{"failure": f, "rel": r, "eps_abs": 5 * r, "truth_disp": 5.0, "runtime_s": 1.0}
            for f, r in ((None, 0.3), ("prostate eps_abs", 0.6), (None, 0.4))]
    one = pooled(rows, 25.0)
    assert one["failure"] is None and one["failed_repeats"] == 1 and one["rel"] == 0.4
    assert one["rel_range"] == [0.3, 0.6] and one["eps_abs"] == pytest.approx(2.0)
    two = pooled(rows[1:2] * 2 + rows[:1], 50.0)
    assert two["failure"].startswith("2 of 3 realisations failed: prostate eps_abs")


def test_the_controlled_ladder_ends_at_its_first_failed_build_or_crushed_free_element():
    import numpy as np

    from benchmarks.experiments.stability import HONEST_DET_F, crushed_elements, ladder_summary
    # two tets sharing a face; node 4 moved 0.9 of the way to that face: tet 1 (nodes 1-4) keeps 0.1 of its volume
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    u = np.zeros_like(nodes)
    u[4] = -0.9 * (nodes[4] - nodes[1:4].mean(axis=0))
    got = crushed_elements(nodes, tets, u, prescribed=[0])
    assert got["min_det_F"] == pytest.approx(0.1) and got["crushed"] == 1 and got["crushed_free"] == 1
    assert crushed_elements(nodes, tets, u, prescribed=[4])["crushed_free"] == 0   # the data set it

    def rung(s, u, free):
        return (s, f"x{s:g}", {"model": "neo-hookean", "prostate_mean_displacement_mm": u, "min_det_jacobian": 0.1,
                               "truth_uncertainty_mm": {"prostate": 0.1 * u}},
                {"elements": 100, "crushed": free + 3, "crushed_free": free})
    rungs = [rung(2.0, 3.0, 0), rung(0.5, 0.7, 0), rung(8.0, 15.0, 0), rung(12.0, 21.0, 5)]
    got = ladder_summary(rungs, [(16.0, "NewtonError: reached load 0.75 of 1")])
    assert [r["scale"] for r in got["rungs"]] == [0.5, 2.0, 8.0, 12.0]
    assert got["prostate_mean_u_range_mm"] == [0.7, 21.0]
    assert got["build_fails_at"] == {"scale": 16.0, "reason": "NewtonError: reached load 0.75 of 1"}
    assert got["ends_at"]["scale"] == 12.0 and "5 element(s)" in got["ends_at"]["reason"]
    assert got["honest_up_to"] == {"scale": 8.0, "prostate_mean_u_mm": 15.0} and got["det_F_limit"] == HONEST_DET_F
    # a build failing below the crushed rung ends the ladder there
    early = ladder_summary(rungs, [(4.0, "FoldedFieldError")])
    assert early["ends_at"] == {"scale": 4.0, "reason": "FoldedFieldError"} and early["honest_up_to"]["scale"] == 2.0
