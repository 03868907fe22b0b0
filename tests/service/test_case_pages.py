"""The case and submission pages: public cases show Fig. 2-style slices; hidden cases show metadata only."""
from __future__ import annotations

import io
from html import escape

import numpy as np
from matplotlib.image import imread

from tests.factories import register, score_all, truth_inverse, write_case


def test_public_case_page_shows_slices_and_truth_statistics(api, data_dir):
    register(api.factory, write_case(data_dir, "pub-1", "pub", t=[2.0, -1.0, 3.0]))
    r = api.client.get("/cases/pub-1")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    case = api.client.get("/api/v1/cases/pub-1").json()
    assert "/cases/pub-1/figure.png" in r.text
    assert f"{case['magnitude_mm']:.2f} mm" in r.text  # the page shows the API's figure, not another one
    png = api.client.get("/cases/pub-1/figure.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    img = imread(io.BytesIO(png.content))
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert np.ptp(img[..., :3]) > 0.5  # an image with content, not a blank canvas


def test_hidden_case_page_has_metadata_only(api, data_dir):
    register(api.factory, write_case(data_dir, "hid-1", "hid", visibility="hidden", t=[2.0, -1.0, 3.0]))
    r = api.client.get("/cases/hid-1")
    assert r.status_code == 200
    assert "figure.png" not in r.text and "magnitude" not in r.text and "<img" not in r.text
    fig = api.client.get("/cases/hid-1/figure.png")
    assert fig.status_code == 404 and fig.json()["error"]["code"] == "hidden_case"


def test_unknown_case_page_is_a_json_404(api):
    r = api.client.get("/cases/nope")
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_case"


def test_submission_page_shows_the_api_scores_and_warnings(api, data_dir):
    pub = write_case(data_dir, "pub-2", "pub", t=[3.0, -2.0, 4.0])
    register(api.factory, pub)
    sid = api.upload("pub-2", -truth_inverse(pub), method="flipped").json()["id"]
    score_all(api)
    body = api.client.get(f"/api/v1/submissions/{sid}").json()
    page = api.client.get(f"/submissions/{sid}").text
    assert body["status"] == "scored"
    assert f"{body['scores']['domain']['eps_abs']['mean']:.3f}" in page
    assert body["warnings"]  # a sign-flipped upload is warned about
    for w in body["warnings"]:
        assert escape(w["message"]) in page
    assert "/cases/pub-2" in page


HTML = {"Accept": "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8"}  # what Chromium sends


def test_error_map_is_the_scored_error_and_is_cached(api, data_dir):
    pub = write_case(data_dir, "pub-3", "pub", t=[3.0, -2.0, 4.0])
    register(api.factory, pub)
    sid = api.upload("pub-3", 0.5 * truth_inverse(pub), method="half").json()["id"]
    score_all(api)
    page = api.client.get(f"/cases/pub-3?submission={sid}")
    assert page.status_code == 200 and f"/cases/pub-3/error.png?submission={sid}" in page.text
    png = api.client.get(f"/cases/pub-3/error.png?submission={sid}")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    img = imread(io.BytesIO(png.content))
    assert img.shape[1] > 600 and np.ptp(img[..., :3]) > 0.5
    files = list(api.settings.exports_dir.rglob(f"error-{sid}.png"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime_ns
    assert api.client.get(f"/cases/pub-3/error.png?submission={sid}").content == png.content
    assert files[0].stat().st_mtime_ns == mtime  # served from the cache, not rendered again


def test_error_map_only_for_scored_submissions_of_this_public_case(api, data_dir):
    pub, other = (write_case(data_dir, f"pub-{n}", "pub", t=[2.0, 1.0, 0.0]) for n in (4, 5))
    hid = write_case(data_dir, "hid-2", "hid", visibility="hidden", t=[2.0, -1.0, 3.0])
    for p in (pub, other, hid):
        register(api.factory, p)
    queued = api.upload("pub-4", truth_inverse(pub), method="q").json()["id"]
    r = api.client.get(f"/cases/pub-4/error.png?submission={queued}")
    assert r.status_code == 409 and r.json()["error"]["code"] == "not_scored"
    hidden = api.upload("hid-2", truth_inverse(hid), method="h").json()["id"]
    score_all(api)
    r = api.client.get(f"/cases/pub-5/error.png?submission={queued}")  # a submission of another case
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_submission"
    for url in (f"/cases/hid-2/error.png?submission={hidden}", f"/cases/hid-2?submission={hidden}"):
        r = api.client.get(url)
        assert r.status_code == 404 and r.json()["error"]["code"] == "hidden_case"
    page = api.client.get("/cases/hid-2")
    assert "error.png" not in page.text and "<select" not in page.text


def test_page_errors_are_html_for_browsers_and_json_for_api_clients(api):
    for url, code in (("/cases/nope", "unknown_case"), ("/methods/999", "unknown_method"),
                      ("/submissions/999", "unknown_submission"), ("/leaderboard/nope", "unknown_suite")):
        r = api.client.get(url, headers=HTML)
        assert r.status_code == 404 and "text/html" in r.headers["content-type"], url
        assert code in r.text and "<h1>404" in r.text
        j = api.client.get(url)
        assert j.status_code == 404 and j.json()["error"]["code"] == code
