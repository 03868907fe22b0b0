"""The leaderboard, case and submission pages in headless Chromium, against a live server whose
submissions were uploaded over HTTP and scored by its embedded worker."""
from __future__ import annotations

import io
import re
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from .browser import REPO, browser, live_server
from tests.factories import truth_inverse, write_case

SCALES = (0.5, 2.0, 6.0)  # translation scale of each public case: small to large motion


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    data = tmp_path_factory.mktemp("pages")
    paths = [write_case(data, f"pub-{i}", "webs", t=s * np.array([1.0, -0.5, 0.8])) for i, s in enumerate(SCALES)]
    write_case(data, "hid-0", "webh", visibility="hidden")
    with live_server(data) as (url, env):
        out = subprocess.run([sys.executable, "-m", "physreg", "admin", "create-team", "weblab"], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=120, check=True).stdout
        token = re.search(r"prb_\S+", out).group(0)
        ids = []
        for i, p in enumerate(paths):
            inv = truth_inverse(p)
            for method, field, runtime in (("exact", inv, 1.0), ("half", 0.5 * inv, 3.0),
                                           ("zero", np.zeros_like(inv), 0.1)):
                buf = io.BytesIO()
                np.save(buf, field.astype(np.float32))
                r = httpx.post(f"{url}/api/v1/cases/pub-{i}/submissions", headers={"Authorization": f"Bearer {token}"},
                               files={"field": ("f.npy", buf.getvalue())},
                               data={"method": method, "runtime_s": str(runtime)}, timeout=60)
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
        t_end = time.monotonic() + 120
        while any(httpx.get(f"{url}/api/v1/submissions/{i}").json()["status"] != "scored" for i in ids):
            assert time.monotonic() < t_end, "submissions not scored in time"
            time.sleep(0.5)
        yield url, ids


def _api_rows(url: str, region: str) -> list[dict]:
    return httpx.get(f"{url}/api/v1/leaderboard", params={"suite": "webs", "region": region}).json()["rows"]


def test_leaderboard_page_matches_the_api_sorts_and_picks(scored):
    url, _ = scored
    with browser() as new_page:
        p = new_page(url)
        p.page.goto(f"{url}/leaderboard/webs")
        api = _api_rows(url, "prostate")
        names = p.page.locator("table.board tbody tr td:nth-child(2)").all_inner_texts()
        assert names == [r["method"] for r in api]
        headers = p.page.locator("table.board thead th").all_inner_texts()
        col = headers.index("prostate")
        cells = p.page.locator(f"table.board tbody tr td:nth-child({col + 1})").all_inner_texts()
        assert cells == [r["display"] for r in api]
        # identity and perfect rows are there, unranked; methods are ranked exact < half < zero
        assert [r["method"] for r in api if r["rank"]] == ["exact", "half", "zero"]
        # one point per method with a declared runtime, and the Pareto front drawn
        assert p.page.locator("svg.speed-chart circle.point[data-series$='(weblab)']").count() == 3
        assert p.page.locator("svg.speed-chart polyline.series-line").count() == 1
        # stability: one line per method, and the zero field fails (error = motion > 0.5 x motion)
        assert p.page.locator("svg.stability-chart polyline.series-line").count() == 3
        assert p.page.locator("svg.stability-chart text.mark").count() >= 1
        p.screenshot("leaderboard")
        # sorting by the prostate column, descending on the second click
        p.page.locator("table.board thead th").nth(col).click()
        p.page.locator("table.board thead th").nth(col).click()
        vals = [float(v) for v in p.page.locator(f"table.board tbody tr td:nth-child({col + 1})")
                .evaluate_all("tds => tds.map(td => td.dataset.v).filter(v => v !== '')")]
        assert vals == sorted(vals, reverse=True) and len(vals) >= 4
        # the region picker re-ranks without editing the URL
        p.page.select_option("form.picker select[name=region]", "domain")
        p.page.wait_for_url(re.compile(r"region=domain"))
        names = p.page.locator("table.board tbody tr td:nth-child(2)").all_inner_texts()
        assert names == [r["method"] for r in _api_rows(url, "domain")]
        assert p.errors == []


def test_case_pages_show_slices_for_public_and_nothing_of_the_truth_for_hidden(scored):
    url, ids = scored
    with browser() as new_page:
        p = new_page(url)
        p.page.goto(f"{url}/cases/pub-2")
        p.page.wait_for_function("document.images.length > 0 && document.images[0].complete")
        assert p.page.evaluate("document.images[0].naturalWidth") > 300
        p.screenshot("case")
        p.page.goto(f"{url}/cases/hid-0")
        assert p.page.locator("img").count() == 0 and "magnitude" not in p.page.content()
        p.page.goto(f"{url}/submissions/{ids[0]}")
        assert "Scores" in p.page.content() and "prostate" in p.page.content()
        p.screenshot("submission")
        assert p.errors == []


def test_unknown_region_and_context_metric_on_the_page(scored):
    url, _ = scored
    r = httpx.get(f"{url}/leaderboard/webs", params={"region": "nope"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "unknown_region"
    board = httpx.get(f"{url}/api/v1/leaderboard", params={"suite": "webs", "metric": "truth_disp"}).json()
    assert board["ranked"] is False and all(row["rank"] is None for row in board["rows"])


def test_home_page_lists_the_suites(scored):
    url, _ = scored
    with browser() as new_page:
        p = new_page(url)
        p.page.goto(url + "/")
        suites = httpx.get(f"{url}/api/v1/suites").json()
        names = p.page.locator("table.suites tbody tr td:nth-child(1)").all_inner_texts()
        assert names == sorted(s["name"] for s in suites)
        counts = p.page.locator("table.suites tbody tr td:nth-child(3)").all_inner_texts()
        assert counts == [str(s["n_cases"]) for s in sorted(suites, key=lambda s: s["name"])]
        assert "Lee, Lin and Foskey" in p.page.inner_text("body")
        p.screenshot("home")
        p.page.click("table.suites a[href='/leaderboard/webs']")
        p.page.wait_for_url(re.compile(r"/leaderboard/webs$"))
        assert p.errors == []


def test_method_page_rows_match_the_api(scored):
    url, _ = scored
    mid = next(m["id"] for m in httpx.get(f"{url}/api/v1/methods").json() if m["name"] == "half")
    api = httpx.get(f"{url}/api/v1/methods/{mid}").json()
    with browser() as new_page:
        p = new_page(url)
        p.page.goto(f"{url}/leaderboard/webs")
        p.page.click("table.board a:text-is('half')")  # the board links each method to its page
        p.page.wait_for_url(re.compile(rf"/methods/{mid}$"))
        rows = p.page.locator("table.method-scores tbody tr").evaluate_all(
            "trs => trs.map(tr => Array.from(tr.cells).map(td => td.innerText))")
        want = []
        for c in api["cases"]:
            regions = [r for r in ("prostate", "periprostatic", "moving", "bladder", "rectum", "domain")
                       if r in c["scores"]] + sorted(r for r in c["scores"] if r not in
                                                     ("prostate", "periprostatic", "moving", "bladder", "rectum",
                                                      "domain"))
            for i, region in enumerate(regions):
                e = c["scores"][region]["eps_abs"]
                want.append([c["case_id"] if i == 0 else "", region, f"{e['mean']:.3f}", f"{e['std']:.3f}"])
        assert [r[:4] for r in rows] == want and len(want) >= 3 * len(SCALES)
        assert rows[0][1] == "prostate"
        history = p.page.locator("table.history tbody tr").count()
        assert history == len(api["history"]) == len(SCALES)
        p.screenshot("method")
        assert p.errors == []


def test_case_page_draws_the_error_map_of_a_chosen_submission(scored):
    url, ids = scored
    with browser() as new_page:
        p = new_page(url)
        p.page.goto(f"{url}/cases/pub-2")
        sid = ids[-2]  # the "half" field on pub-2
        p.page.select_option("form.error-picker select", str(sid))
        p.page.wait_for_url(re.compile(rf"submission={sid}"))
        p.page.wait_for_function("Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)",
                                 timeout=60_000)
        assert p.page.evaluate("document.querySelector('img.error-map').naturalWidth") > 600
        p.screenshot("case-error-map")
        p.page.goto(f"{url}/cases/hid-0")
        assert p.page.locator("form.error-picker").count() == 0
        p.page.goto(f"{url}/howto")
        assert p.page.locator("h1").inner_text() == "How to submit"
        assert p.page.locator("pre code.language-python").count() >= 6
        p.screenshot("howto")
        assert p.errors == []
        r = p.page.goto(f"{url}/methods/999999")  # a browser gets an HTML 404, not JSON
        assert r.status == 404 and "unknown_method" in p.page.inner_text("body")
