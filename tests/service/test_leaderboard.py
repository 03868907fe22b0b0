"""Leaderboard aggregates, ranks, exports; hidden suites show aggregates only and never serve truth."""
import csv
import io
import re

import numpy as np
import pytest

from service import crud
from service.leaderboard import IDENTITY, PERFECT
from solver.fields import norm
from solver.bundle import read_bundle

from tests.factories import new_team, register, truth_inverse, wait_for, write_case
from tests.factories import get_paths, score_all


@pytest.fixture
def suite(api, data_dir):
    """Two public cases of different load kinds and splits."""
    paths = [write_case(data_dir, "c1", "s", kind="surface", split="train"),
             write_case(data_dir, "c2", "s", kind="pressure", split="test", A=np.diag([0.03, 0.01, -0.02]))]
    for p in paths:
        register(api.factory, p)
    return paths


def _board(api, **params):
    r = api.client.get("/api/v1/leaderboard", params={"suite": "s", **params})
    assert r.status_code == 200, r.text
    return r.json()


def _methods(board) -> list[dict]:
    """The submitted methods' rows (not the built-in perfect and identity rows)."""
    return [r for r in board["rows"] if r["kind"] == "method"]


def _settled_board(api, **params):
    """The board once the cache has caught up with this process's latest scores (no debounce wait:
    the first read serves the stale entry and refreshes it, the second reads the refreshed one)."""
    api.client.app.state.board_cache.debounce_s = 0.0
    api.client.get("/api/v1/leaderboard", params={"suite": "s", **params})
    cache = api.client.app.state.board_cache
    wait_for(lambda: not cache.refreshing(), timeout=10)
    return _board(api, **params)


def test_ranks_aggregates_and_exports(api, suite):
    c1, c2 = suite
    for p, cid in ((c1, "c1"), (c2, "c2")):
        assert api.upload(cid, truth_inverse(p), method="exact", runtime_s=1.0).status_code == 202
        assert api.upload(cid, np.zeros_like(truth_inverse(p)), method="zero", runtime_s=3.0).status_code == 202
    other = new_team(api.factory, "other")
    assert api.upload("c1", truth_inverse(c1) + 0.1, method="partial", token=other).status_code == 202
    score_all(api)

    b = _board(api)
    assert b["n_cases"] == 2 and b["unit"] == "mm" and b["better"] == "lower"
    perfect, identity, *rows = b["rows"]
    assert perfect["kind"] == "perfect" and perfect["method"] == PERFECT and perfect["rank"] is None
    # coverage rule: "partial" (one of two cases) is listed after the complete methods, unranked
    assert [(r["method"], r["rank"], r["cases_scored"], r["cases_missing"]) for r in rows] == [
        ("exact", 1, 2, 0), ("zero", 2, 2, 0), ("partial", None, 1, 1)]
    # the built-in identity row, computed from the truth, equals what an uploaded zero field scores
    assert identity["kind"] == "identity" and identity["method"] == IDENTITY and identity["rank"] is None
    assert identity["mean"] == pytest.approx(rows[1]["mean"], rel=1e-9)
    assert identity["std"] == pytest.approx(rows[1]["std"], rel=1e-9)
    # the zero field scores mean |u| per case; the aggregate is their mean and (population) std
    per_case = []
    for p in (c1, c2):
        bb = read_bundle(p)
        per_case.append(norm(bb.forward.astype(float))[bb.valid].mean())
    zero = rows[1]
    assert zero["mean"] == pytest.approx(np.mean(per_case), rel=1e-6)
    assert zero["std"] == pytest.approx(np.std(per_case), rel=1e-5)
    assert zero["display"] == f"{zero['mean']:.3f}({zero['std']:.3f})"
    assert zero["mean_runtime_s"] == pytest.approx(3.0)
    cases = {c["case_id"]: c for c in api.client.get("/api/v1/cases", params={"suite": "s"}).json()}
    assert perfect["mean"] == pytest.approx(np.mean([cases[k]["truth_self_score"]["domain"]["mean"] for k in cases]))
    assert rows[0]["mean"] == pytest.approx(perfect["mean"], abs=1e-6)  # the exact inverse scores the floor

    # higher-is-better metric ranks the other way round; combined metric names work
    # The deformed labels are the reference labels warped by the truth, so the exact inverse overlaps
    # perfectly (Dice 1) and the zero field does not.
    dice = _board(api, metric="dice", region="prostate")
    assert dice["better"] == "higher"
    assert [(r["method"], r["rank"]) for r in dice["rows"]][:2] == [("exact", 1), ("zero", 2)]
    assert dice["rows"][0]["mean"] == 1.0 > dice["rows"][1]["mean"]
    assert all(r["kind"] == "method" for r in dice["rows"])  # no perfect row for non-eps metrics
    assert _board(api, metric="eps_abs_p95")["stat"] == "p95"

    # filters
    assert _board(api, split="train")["n_cases"] == 1
    only_p = _board(api, load_kind="pressure")
    assert only_p["n_cases"] == 1 and [r["method"] for r in _methods(only_p)] == ["exact", "zero"]

    # CSV carries the same rows
    r = api.client.get("/api/v1/leaderboard", params={"suite": "s", "format": "csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    got = list(csv.DictReader(io.StringIO(r.text)))
    assert [g["method"] for g in got] == [x["method"] for x in b["rows"]]
    assert float(got[2]["mean"]) == pytest.approx(rows[0]["mean"])
    assert got[1]["kind"] == "identity" and float(got[1]["mean"]) == pytest.approx(identity["mean"])

    # per-case values on a public suite
    pc = _board(api, per_case="true")
    assert set(_methods(pc)[0]["cases"]) == {"c1", "c2"}

    for bad, code in (({"metric": "nope"}, 422), ({"suite": "nope"}, 404)):
        r = api.client.get("/api/v1/leaderboard", params={"suite": "s", **bad})
        assert r.status_code == code and "error" in r.json()


def test_latest_submission_per_method_and_case_counts(api, suite):
    c1, _ = suite
    api.upload("c1", np.zeros_like(truth_inverse(c1)), method="m")
    api.upload("c1", truth_inverse(c1), method="m")
    score_all(api)
    b = _board(api, split="train")
    perfect, m = b["rows"][0], _methods(b)[0]
    assert m["cases_scored"] == 1 and m["mean"] == pytest.approx(perfect["mean"], abs=1e-6)


@pytest.fixture
def hidden(api, data_dir):
    p = write_case(data_dir, "h1", "hid", visibility="hidden")
    register(api.factory, p)
    return p


def test_hidden_suite_shows_aggregates_only_until_released(api, hidden):
    r = api.upload("h1", truth_inverse(hidden), method="exact")
    assert r.status_code == 202
    score_all(api)
    sub = api.client.get(r.json()["status_url"]).json()
    assert sub["status"] == "scored" and sub["scores"] is None and sub["scores_hidden"] is True
    assert sub["warnings"] == []
    board = api.client.get("/api/v1/leaderboard", params={"suite": "hid"}).json()
    assert board["per_case_visible"] is False and board["rows"][1]["cases_scored"] == 1
    assert all(r["cases"] is None for r in board["rows"])
    r = api.client.get("/api/v1/leaderboard", params={"suite": "hid", "per_case": "true"})
    assert r.status_code == 403 and r.json()["error"]["code"] == "hidden_suite"
    assert api.client.get("/api/v1/suites/hid").json()["visibility"] == "hidden"

    with api.factory() as s:
        crud.get_suite(s, "hid").released = True
        s.commit()
    sub = api.client.get(f"/api/v1/submissions/{sub['id']}").json()
    assert sub["scores_hidden"] is False and sub["scores"]["domain"]["eps_abs"]["mean"] < 1e-3
    # released scores do not make the truth downloadable
    assert api.client.get("/api/v1/cases/h1/files/truth_inverse.nii.gz").status_code == 404


def test_hidden_suite_filters_cannot_isolate_cases(api, data_dir):
    """A filter leaving one case would show its score; mean and std of two cases give both scores."""
    paths = {cid: write_case(data_dir, cid, "hid3", visibility="hidden", kind=kind, scale=1.0 + i)
             for i, (cid, kind) in enumerate((("k1", "surface"), ("k2", "pressure"), ("k3", "pressure")))}
    for p in paths.values():
        register(api.factory, p)
    for cid, p in paths.items():
        assert api.upload(cid, truth_inverse(p) + 0.25, method="m").status_code == 202
    score_all(api)
    for params in ({"load_kind": "surface"}, {"load_kind": "pressure"}, {"split": "test", "load_kind": "surface"}):
        r = api.client.get("/api/v1/leaderboard", params={"suite": "hid3", **params})
        assert r.status_code == 403 and r.json()["error"]["code"] == "hidden_suite", params
    whole = api.client.get("/api/v1/leaderboard", params={"suite": "hid3"}).json()
    row = whole["rows"][-1]
    assert row["cases_scored"] == 3 and row["mean"] == pytest.approx(0.25 * 3 ** 0.5, abs=0.005)  # ladder step
    # a filter that keeps every case is the whole suite and stays allowed
    assert api.client.get("/api/v1/leaderboard", params={"suite": "hid3", "split": "test"}).status_code == 200

    two = {cid: write_case(data_dir, cid, "hid2", visibility="hidden") for cid in ("t1", "t2")}
    for cid, p in two.items():
        register(api.factory, p)
        assert api.upload(cid, truth_inverse(p) + (0.1 if cid == "t1" else 0.3), method="m").status_code == 202
    score_all(api)
    row = api.client.get("/api/v1/leaderboard", params={"suite": "hid2"}).json()["rows"][-1]
    assert row["cases_scored"] == 2 and row["std"] is None and "(" not in row["display"]


TRUTH_NAMES = ["truth_forward.nii.gz", "truth_inverse.nii.gz", "truth_valid.nii.gz", "deformed_labels.nii.gz",
               "truth", "truth/forward", "truth/inverse", "deformed/labels", "mesh/nodes", "mesh/displacement",
               "truth_forward.nii", "truth_inverse.mha", "h1.h5", "bundle.h5", "../h1.h5", "..%2Fh1.h5",
               "forward", "inverse", "deformed_labels", "mesh.h5"]


def test_no_route_serves_truth_of_a_hidden_case(api, hidden):
    from service.exports import PUBLIC_FILES

    sub = api.upload("h1", truth_inverse(hidden), method="exact").json()
    score_all(api)
    values = {"case_id": "h1", "suite": "hid", "submission_id": str(sub["id"]), "name": None}
    import SimpleITK as sitk

    bundle_bytes = hidden.read_bytes()
    b = read_bundle(hidden)
    tmp = api.settings.data_dir / "probe.nii.gz"
    checked = 0
    paths = get_paths(api.client.app.routes)
    assert {"/api/v1/cases/{case_id}/files/{name}", "/api/v1/submissions/{submission_id}"} <= set(paths)
    for route_path in paths:
        params = re.findall(r"{(\w+)}", route_path)
        names = TRUTH_NAMES + list(PUBLIC_FILES) if "name" in params else [None]
        for name in names:
            path = route_path
            for p in params:
                path = path.replace("{" + p + "}", name if p == "name" else values.get(p, "x"))
            for query in ({}, {"suite": "hid"}, {"suite": "hid", "per_case": "true"}):
                r = api.client.get(path, params=query)
                checked += 1
                if name in TRUTH_NAMES:
                    assert r.status_code == 404, (path, r.status_code)
                assert bundle_bytes[:4096] not in r.content
                if r.status_code == 200 and r.headers["content-type"] == "application/gzip":
                    assert name in PUBLIC_FILES
                    tmp.write_bytes(r.content)
                    arr = sitk.GetArrayFromImage(sitk.ReadImage(str(tmp)))
                    assert arr.ndim == 3  # a scalar image, never a vector field
                    for truth in (b.forward, b.inverse):
                        assert not np.allclose(arr, truth[..., 0])
                for leak in ("/h1/files/truth", "/h1/files/deformed_labels"):
                    assert leak not in r.text, path
    assert checked > 50


def test_html_pages_escape_and_match_the_json(api, suite):
    c1, _ = suite
    r = api.upload("c1", truth_inverse(c1), method="<b>x</b>")
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_method_name"
    api.upload("c1", truth_inverse(c1), method="m", token=new_team(api.factory, "<b>x</b>"))  # team names are freer
    score_all(api)
    assert "/leaderboard/s" in api.client.get("/").text
    page = api.client.get("/leaderboard/s")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "&lt;b&gt;x&lt;/b&gt;" in page.text and "<b>x</b>" not in page.text
    assert _board(api)["rows"][1]["display"] in page.text
    assert api.client.get("/leaderboard/nope").status_code == 404


def test_cors_is_off_by_default(api):
    r = api.client.options("/api/v1/suites", headers={"Origin": "https://evil.example",
                                                      "Access-Control-Request-Method": "GET"})
    assert "access-control-allow-origin" not in r.headers


def test_new_scores_refresh_the_cache_debounced(api, suite):
    """A new score makes entries stale, not missing: an entry younger than debounce_s is still served,
    then one request serves it stale and refreshes it, and the next sees the new score."""
    import time

    c1, _ = suite
    cache = api.client.app.state.board_cache
    assert api.settings.leaderboard_cache_s > 0
    cache.debounce_s = 1.0
    api.upload("c1", truth_inverse(c1), method="m")
    assert [r["kind"] for r in _board(api)["rows"]] == ["perfect"]  # queued, not scored yet
    score_all(api)
    assert [r["kind"] for r in _board(api)["rows"]] == ["perfect"]  # within debounce_s: the old board
    time.sleep(1.05)
    assert [r["kind"] for r in _board(api)["rows"]] == ["perfect"]  # stale, refreshed in the background
    wait_for(lambda: [r["method"] for r in _board(api)["rows"]] == [PERFECT, IDENTITY, "m"], timeout=10)


def test_hidden_suite_withholds_aggregates_over_a_subset_of_cases(api, data_dir):
    paths = [write_case(data_dir, f"h{i}", "hid2", visibility="hidden") for i in (1, 2)]
    for p in paths:
        register(api.factory, p)
    api.upload("h1", truth_inverse(paths[0]), method="m")
    score_all(api)
    row = api.client.get("/api/v1/leaderboard", params={"suite": "hid2"}).json()["rows"][1]
    assert (row["mean"], row["display"], row["cases_scored"], row["cases_missing"]) == (None, "incomplete", 1, 1)
    api.upload("h2", truth_inverse(paths[1]), method="m")
    score_all(api)
    row = _settled_board(api, suite="hid2")["rows"][1]
    assert row["mean"] is not None and row["cases_missing"] == 0 and row["rank"] == 1


def test_stale_entry_is_served_then_refreshed(api, suite):
    """Scores written by another process (simulated: rows changed behind this process's back) show up
    after the TTL: the first request past it gets the stale body and triggers the refresh."""
    import time

    from sqlalchemy import update

    from service.models import LatestScore

    c1, _ = suite
    api.client.app.state.board_cache.ttl_s = 0.2
    api.upload("c1", truth_inverse(c1), method="m")
    score_all(api)
    before = _methods(_board(api))[0]["mean"]
    with api.factory() as s:  # bypasses the generation counter, as a Celery worker's write would
        s.execute(update(LatestScore).where(LatestScore.metric == "eps_abs", LatestScore.region == "domain")
                  .values(mean=7.0))
        s.commit()
    assert _methods(_board(api))[0]["mean"] == before  # fresh cache entry
    time.sleep(0.3)
    assert _methods(_board(api))[0]["mean"] == before  # stale: served once more, refreshed in the background
    wait_for(lambda: _methods(_board(api))[0]["mean"] == pytest.approx(7.0), timeout=10)


def test_fast_path_answers_exactly_as_the_route(api, suite, db):
    """A repeated query string is answered from the cache before routing (FastPath): same status,
    headers and bytes as the routed response; errors are never remembered; CORS still applies."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    from tests.factories import make_settings

    c1, _ = suite
    api.upload("c1", truth_inverse(c1), method="m")
    score_all(api)
    cache = api.client.app.state.board_cache
    for params in ({"suite": "s", "region": "prostate"}, {"suite": "s", "format": "csv"}):
        qs = api.client.build_request("GET", "/api/v1/leaderboard", params=params).url.query  # raw bytes
        assert cache.key_for_query(qs) is None
        routed = api.client.get("/api/v1/leaderboard", params=params)
        assert routed.status_code == 200 and cache.key_for_query(qs) is not None
        fast = api.client.get("/api/v1/leaderboard", params=params)
        def same(r):  # every response carries its own request id
            return r.status_code, r.content, {k: v for k, v in r.headers.items() if k != "x-request-id"}

        assert same(fast) == same(routed)
        assert fast.headers["x-request-id"] != routed.headers["x-request-id"]
    for _ in range(2):
        assert api.client.get("/api/v1/leaderboard", params={"suite": "nope"}).status_code == 404
    assert cache.key_for_query(b"suite=nope") is None

    origin = "https://lab.example"
    app = create_app(make_settings(api.settings.data_dir, api.settings.database_url, cors_origins=[origin]),
                     session_factory=db)
    with TestClient(app) as client:
        for _ in range(2):  # routed, then fast
            r = client.get("/api/v1/leaderboard", params={"suite": "s"}, headers={"Origin": origin})
            assert r.status_code == 200 and r.headers["access-control-allow-origin"] == origin
        assert app.state.board_cache.key_for_query(b"suite=s") is not None
