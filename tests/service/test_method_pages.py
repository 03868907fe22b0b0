"""The method page and its API: per-case scores as the leaderboard uses them, and the history with
superseded submissions; the home page and the how-to guide."""
from __future__ import annotations

from html import escape

from tests.factories import register, truth_inverse, write_case
from tests.factories import score_all as _score_all


def test_method_detail_scores_history_and_page(api, data_dir):
    paths = [write_case(data_dir, f"m-{i}", "msuite", t=[2.0 + i, -1.0, 1.5]) for i in range(2)]
    for p in paths:
        register(api.factory, p)
    first = api.upload("m-0", 0.5 * truth_inverse(paths[0]), method="mine").json()["id"]
    _score_all(api)
    second = api.upload("m-0", 0.8 * truth_inverse(paths[0]), method="mine").json()["id"]
    other = api.upload("m-1", 0.8 * truth_inverse(paths[1]), method="mine").json()["id"]
    _score_all(api)
    mid = next(m["id"] for m in api.client.get("/api/v1/methods").json() if m["name"] == "mine")
    d = api.client.get(f"/api/v1/methods/{mid}").json()
    assert [c["case_id"] for c in d["cases"]] == ["m-0", "m-1"]
    by_case = {c["case_id"]: c for c in d["cases"]}
    assert by_case["m-0"]["submission_id"] == second and by_case["m-1"]["submission_id"] == other
    for c in d["cases"]:  # the same numbers as the submission's own JSON
        sub = api.client.get(f"/api/v1/submissions/{c['submission_id']}").json()
        assert c["scores"]["prostate"]["eps_abs"]["mean"] == sub["scores"]["prostate"]["eps_abs"]["mean"]
    hist = {h["id"]: h for h in d["history"]}
    assert [h["id"] for h in d["history"]] == sorted(hist, reverse=True)
    assert hist[first]["superseded_by"] == second and hist[second]["superseded_by"] is None
    page = api.client.get(f"/methods/{mid}").text
    assert "superseded by" in page and f"/submissions/{second}" in page and "/leaderboard/msuite" in page
    assert f"{by_case['m-1']['scores']['prostate']['eps_abs']['mean']:.3f}" in page
    assert page.index(">prostate<") < page.index(">domain<")  # prostate first


def test_method_declared_parameters_are_shown(api):
    r = api.client.post("/api/v1/methods", headers=api.auth, json={
        "name": "demons-2", "description": "SimpleITK <demons>", "parameters": {"iterations": 200, "sigma": 1.5}})
    mid = r.json()["id"]
    page = api.client.get(f"/methods/{mid}").text
    assert escape("SimpleITK <demons>") in page and '&quot;iterations&quot;: 200' in page
    assert api.client.get("/api/v1/methods/0").status_code == 422


def test_home_page_lists_suites_with_counts_and_links(api, data_dir):
    register(api.factory, write_case(data_dir, "h-0", "home"))
    register(api.factory, write_case(data_dir, "h-1", "home-test", visibility="hidden"))
    r = api.client.get("/")
    assert r.status_code == 200
    assert "Lee, Lin and Foskey" in r.text and "MICCAI 2008" in r.text
    assert "href='/leaderboard/home'" in r.text and "href='/leaderboard/home-test'" in r.text
    assert "href='/howto'" in r.text


def test_howto_page_renders_the_guide(api):
    r = api.client.get("/howto")
    assert r.status_code == 200 and "<h1>" in r.text
    assert r.text.count("<pre><code class=\"language-python\"") >= 5  # the tool snippets
    for tool in ("SimpleITK", "elastix", "ANTs", "VoxelMorph", "NiftyReg"):
        assert tool in r.text
