"""`physreg submit` end to end: a real `physreg serve` subprocess, a token from `physreg admin`,
uploads over HTTP through the participant client (the ``server`` fixture is in conftest.py)."""
import json

import httpx
import numpy as np
import pytest

from solver.bundle import BundleReader
from tests.factories import run_physreg


def test_submit_exact_inverse_scores_the_recorded_floor(server, tmp_path):
    with BundleReader(server["bundle"]) as b:
        inverse = b.array("truth/inverse")
        floor = b.stats.get("truth_self_score")
    field = tmp_path / "inverse.npy"
    np.save(field, inverse)
    r = run_physreg(server["env"], "submit", "--url", server["url"], "--token", server["token"], "--case", "client-1",
             "--method", "exact", "--field", str(field), "--runtime-s", "2.5", "--wait", "--json", check=False)
    assert r.returncode == 0, r.stderr + r.stdout
    body = json.loads(r.stdout)
    assert body["status"] == "scored"
    assert body["scores"]["domain"]["eps_abs"]["max"] < 1e-4  # analytic affine case: exact to float32
    case = httpx.get(server["url"] + "/api/v1/cases/client-1").json()
    expected = case["truth_self_score"] if floor is None else floor
    assert body["scores"]["prostate"]["eps_abs"]["mean"] == pytest.approx(expected["prostate"]["mean"], abs=1e-6)


def test_submit_reports_the_servers_error_and_exits_non_zero(server, tmp_path):
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 4, 5, 3), np.float32))
    r = run_physreg(server["env"], "submit", "--url", server["url"], "--token", server["token"], "--case", "client-1",
             "--method", "m", "--field", str(bad), check=False)
    assert r.returncode == 1
    assert "wrong_grid" in r.stderr and "expected" in r.stderr
    r = run_physreg(server["env"], "submit", "--url", server["url"], "--token", "prb_nope_nope", "--case", "client-1",
             "--method", "m", "--field", str(bad), check=False)
    assert r.returncode == 1 and "401" in r.stderr
    env = {k: v for k, v in server["env"].items() if k != "PHYSREG_TOKEN"}
    r = run_physreg(env, "submit", "--url", server["url"], "--case", "client-1", "--method", "m", "--field", str(bad),
             check=False)
    assert r.returncode == 2 and "PHYSREG_TOKEN" in r.stderr


def _run_reference(server, tmp_path, method, params=None, check=True):
    args = ["run-reference", method, "--url", server["url"], "--token", server["token"], "--suite", "clienttest",
            "--cache", str(tmp_path / "cache"), "--json"]
    if params:
        args += ["--params", json.dumps(params)]
    r = run_physreg(server["env"], *args, check=False)
    assert not check or r.returncode == 0, r.stderr
    return r


def test_run_reference_identity_scores_mean_displacement_and_demons_beats_it(server, tmp_path):
    ident = json.loads(_run_reference(server, tmp_path, "identity").stdout)["submissions"][0]
    assert ident["status"] == "scored"
    p = ident["scores"]["prostate"]
    assert p["eps_abs"]["mean"] == pytest.approx(p["truth_disp"]["mean"], rel=1e-6)  # zero field: ε = |u|
    out = json.loads(_run_reference(server, tmp_path, "demons", {"iterations": 30, "levels": 2}).stdout)
    dem = out["submissions"][0]
    assert dem["status"] == "scored" and dem["runtime_s"] > 0
    assert dem["scores"]["prostate"]["eps_abs"]["mean"] < 0.5 * p["eps_abs"]["mean"]
    # the parameters travel with the method, and non-default ones get their own method name
    assert out["name"].startswith("demons-") and out["name"] == dem["method"]
    meth = next(m for m in httpx.get(server["url"] + "/api/v1/methods").json() if m["name"] == out["name"])
    assert meth["parameters"]["iterations"] == 30 and meth["parameters"]["method"] == "demons"


def test_run_reference_downloads_once_into_the_cache(server, tmp_path):
    _run_reference(server, tmp_path, "identity")
    files = sorted((tmp_path / "cache").rglob("*.nii.gz"))
    assert [f.name for f in files] == ["deformed.nii.gz", "reference.nii.gz"]
    stamps = [f.stat().st_mtime_ns for f in files]
    again = json.loads(_run_reference(server, tmp_path, "identity").stdout)["submissions"][0]
    assert [f.stat().st_mtime_ns for f in files] == stamps
    assert again["status"] == "scored"


def test_run_reference_refuses_bad_params_and_unknown_methods(server, tmp_path):
    r = _run_reference(server, tmp_path, "demons", {"iterations": -3}, check=False)
    assert r.returncode == 1 and "iterations" in r.stderr
    r = _run_reference(server, tmp_path, "demons", {"iteration": 3}, check=False)
    assert r.returncode == 1 and "iteration" in r.stderr
    r = _run_reference(server, tmp_path, "no-such-method", check=False)
    assert r.returncode == 1 and "viscous-fluid" in r.stderr


def test_scores_and_warnings_print_in_plain_words():
    from benchmarks.client import format_scores
    body = {"id": 7, "case_id": "c", "method": "m", "status": "scored", "error": None,
            "warnings": [{"code": "sign", "message": "the negated field scores 3x better; did you swap fixed and moving?"}],
            "scores": {"domain": {"eps_abs": {"mean": 0.5, "p95": 1.0}, "eps_rel": {"mean": 0.2},
                                  "fold_fraction": {"mean": 0.001}},
                       "prostate": {"eps_abs": {"mean": 0.25, "p95": 0.5}}}}
    lines = format_scores(body)
    assert lines[0] == "submission 7 c m: scored"
    assert lines[1].split()[0] == "prostate" and "0.250 mm" in lines[1]  # prostate first
    assert "folding 0.10%" in lines[2]
    assert lines[-1] == "  warning: the negated field scores 3x better; did you swap fixed and moving?"
