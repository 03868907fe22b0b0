"""Hidden suites serve no statistic of their truth, and a hide takes effect on the next request,
in every process, even when the cache's background refresh fails (issue 9, holes 3 and 4)."""
import re
import time

import numpy as np
import pytest

from service import crud

from tests.factories import register, truth_inverse, write_case
from tests.factories import score_all
from tests.factories import get_paths

TRUTH_KEYS = ("magnitude_mm", "truth_self_score", "truth_uncertainty_mm", "truth_disp")


@pytest.fixture
def hidden2(api, data_dir):
    paths = {cid: write_case(data_dir, cid, "hv", visibility="hidden", scale=1.0 + i)
             for i, cid in enumerate(("v1", "v2"))}
    for p in paths.values():
        register(api.factory, p)
    return paths


def _truth_values(json) -> list:
    """Every non-null value under a truth-statistic key, anywhere in a JSON document."""
    out = []
    if isinstance(json, dict):
        for k, v in json.items():
            if k in TRUTH_KEYS and v not in (None, {}, []):
                out.append((k, v))
            out += _truth_values(v)
    elif isinstance(json, list):
        for v in json:
            out += _truth_values(v)
    return out


def test_hidden_suite_routes_serve_no_truth_statistic(api, hidden2, data_dir):
    public = write_case(data_dir, "pub1", "pv")
    register(api.factory, public)
    assert api.client.get("/api/v1/suites/pv").json()["cases"][0]["magnitude_mm"] > 0  # shown when public
    values = {"suite": "hv", "case_id": "v1", "name": "reference.nii.gz", "submission_id": "1"}
    checked = 0
    for path in get_paths(api.client.app.routes):
        if path.startswith(("/openapi", "/docs", "/redoc")) or not set(re.findall(r"{(\w+)}", path)) <= set(values):
            continue
        url = re.sub(r"{(\w+)}", lambda m: values[m.group(1)], path)
        for query in ({}, {"suite": "hv"}):
            r = api.client.get(url, params=query)
            if r.headers.get("content-type", "").startswith("application/json") and r.status_code == 200:
                body = r.json()
                if query or "hv" in url or "v1" in url:
                    hidden_part = [x for x in (body if isinstance(body, list) else [body])
                                   if not (isinstance(x, dict) and x.get("name") == "pv")
                                   and not (isinstance(x, dict) and x.get("suite") == "pv")]
                    assert _truth_values(hidden_part) == [], (url, query)
                checked += 1
    assert checked >= 6
    for metric in ("truth_disp", "truth_disp_mean"):
        r = api.client.get("/api/v1/leaderboard", params={"suite": "hv", "metric": metric})
        assert r.status_code == 403 and r.json()["error"]["code"] == "hidden_suite"


def _per_case(api):
    return api.client.get("/api/v1/leaderboard", params={"suite": "hv", "per_case": "true"})


def _set_release(api, released: bool) -> None:
    """As ``physreg admin release [--hide]`` does it from another process: a database change only,
    nothing in this process's memory is told."""
    with api.factory() as s:
        crud.set_release(s, crud.get_suite(s, "hv"), released)
        s.commit()


@pytest.mark.parametrize("refresh_fails", [False, True])
def test_hide_takes_effect_on_the_next_request(api, hidden2, monkeypatch, refresh_fails):
    from service.api.routes import leaderboard as route

    for cid, p in hidden2.items():
        assert api.upload(cid, truth_inverse(p) + 0.2, method="m").status_code == 202
    score_all(api)
    assert _per_case(api).status_code == 403
    _set_release(api, True)
    first = _per_case(api)
    assert first.status_code == 200 and set(first.json()["rows"][-1]["cases"]) == {"v1", "v2"}
    assert _per_case(api).content == first.content  # the fast path, from the cache
    cache = api.client.app.state.board_cache
    if refresh_fails:
        def failing_refresh(cache, key, *a):
            cache.end_refresh(key)  # as if the render had raised: the stale entry stays in the cache
        monkeypatch.setattr(route, "_refresh", failing_refresh)
        cache.ttl_s = 0.05
        time.sleep(0.1)
        assert _per_case(api).content == first.content  # stale, served, "refreshed" in vain
    _set_release(api, False)
    for _ in range(2):  # the routed request, then the fast path's query string
        r = _per_case(api)
        assert r.status_code == 403 and r.json()["error"]["code"] == "hidden_suite"
    board = api.client.get("/api/v1/leaderboard", params={"suite": "hv"}).json()
    assert board["per_case_visible"] is False and board["ladder_step"] == 0.01
    assert all(r["std"] is None for r in board["rows"])
    assert "rounded to 0.01" in api.client.get("/leaderboard/hv").text


def test_release_and_hide_bump_the_generation(api, hidden2):
    with api.factory() as s:
        g0 = crud.suite_generation(s, "hv")
    _set_release(api, True)
    _set_release(api, True)  # no change, no bump
    _set_release(api, False)
    with api.factory() as s:
        assert crud.suite_generation(s, "hv") == g0 + 2
        assert crud.suite_generation(s, "nope") is None
        crud.get_suite(s, "hv").released = True  # as service/admin.py sets it: still a generation change
        s.commit()
        assert crud.suite_generation(s, "hv") == g0 + 3


def test_admin_cli_hide_refuses_the_cached_per_case_board(fresh_db, data_dir):
    """``physreg admin release --hide`` (service.admin, its own engine, as from another process)
    against a server that has the per-case board cached: the next request is refused."""
    import argparse

    from fastapi.testclient import TestClient

    from service.admin import admin_command
    from service.app import create_app

    from tests.factories import make_settings, new_team

    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    p = write_case(data_dir, "cli1", "hc", visibility="hidden")
    register(factory, p)
    with factory() as s:
        crud.set_release(s, crud.get_suite(s, "hc"), True)
        s.commit()
    token = new_team(factory)
    with TestClient(create_app(settings, session_factory=factory)) as client:
        r = client.post("/api/v1/cases/cli1/submissions", headers={"Authorization": f"Bearer {token}"},
                        files={"field": ("f.npy", _npy(truth_inverse(p)), "application/octet-stream")},
                        data={"method": "m"})
        assert r.status_code == 202, r.text
        from service.scoring import TruthCache, process_submission

        process_submission(r.json()["id"], factory, settings, cache=TruthCache(1))
        params = {"suite": "hc", "per_case": "true"}
        for _ in range(2):
            assert client.get("/api/v1/leaderboard", params=params).status_code == 200
        assert admin_command(argparse.Namespace(admin_command="release", suite="hc", hide=True), settings) == 0
        for _ in range(2):
            assert client.get("/api/v1/leaderboard", params=params).status_code == 403


def _npy(a) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()
