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
