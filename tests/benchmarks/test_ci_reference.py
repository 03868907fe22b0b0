"""The CI gate's rules on constructed summaries (the live job itself is `make ci-reference`)."""
import copy

from benchmarks.ci_reference import ABS_TOL_MM, REL_TOL, check


def _summary():
    def case(p, d):
        return {"prostate": {"eps_abs": p, "truth_disp": 2.0, "fold_fraction": 0.0},
                "domain": {"eps_abs": d, "truth_disp": 0.5, "fold_fraction": 0.0}}
    s = {"identity": {"params": {}, "cases": {"c1": case(2.0, 0.5)}, "mean": {"prostate": 2.0, "domain": 0.5}},
         "demons": {"params": {"iterations": 60}, "cases": {"c1": case(0.8, 0.6)}, "mean": {"prostate": 0.8, "domain": 0.6}}}
    runs = {m: {"errors": [], "submissions": [{"id": i, "case_id": "c1", "status": "scored"}]}
            for i, m in enumerate(s)}
    return s, runs


def _baseline(s):
    return {"methods": {m: {k: copy.deepcopy(v[k]) for k in ("params", "cases", "mean")} for m, v in s.items()}}


def test_a_clean_run_against_its_own_baseline_passes():
    s, runs = _summary()
    assert check(s, runs, _baseline(s)) == []


def test_identity_off_mean_displacement_fails():
    s, runs = _summary()
    s["identity"]["cases"]["c1"]["prostate"]["eps_abs"] = 2.0 * 1.02
    assert any("identity c1 prostate" in f for f in check(s, runs, None))


def test_not_beating_identity_in_the_prostate_fails():
    s, runs = _summary()
    s["demons"]["mean"]["prostate"] = 2.0
    assert any("does not beat identity" in f for f in check(s, runs, None))


def test_unscored_submissions_and_raised_methods_fail():
    s, runs = _summary()
    runs["demons"]["submissions"][0]["status"] = "failed"
    runs["demons"]["errors"].append({"case_id": "c2", "error": "RuntimeError: boom"})
    fails = check(s, runs, None)
    assert any("is failed" in f for f in fails) and any("boom" in f for f in fails)


def test_drift_beyond_the_stated_tolerance_fails_and_within_passes():
    s, runs = _summary()
    base = _baseline(s)
    tol = max(ABS_TOL_MM, REL_TOL * 0.8)
    s["demons"]["cases"]["c1"]["prostate"]["eps_abs"] = 0.8 + 0.9 * tol
    assert check(s, runs, base) == []
    s["demons"]["cases"]["c1"]["prostate"]["eps_abs"] = 0.8 + 1.1 * tol
    assert any("drifted" in f for f in check(s, runs, base))


def test_changed_cases_or_params_ask_for_a_new_baseline():
    s, runs = _summary()
    base = _baseline(s)
    for m in s:
        s[m]["cases"]["c1"]["prostate"]["truth_disp"] = 3.0
    assert any("regenerate the baseline" in f for f in check(s, runs, base))
    s, runs = _summary()
    s["demons"]["params"] = {"iterations": 61}
    assert any("differ from the baseline" in f for f in check(s, runs, base))
