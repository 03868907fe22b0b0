"""The case and submission pages: public cases show Fig. 2-style slices; hidden cases show metadata only."""
from __future__ import annotations

import io
from html import escape

import numpy as np
from matplotlib.image import imread

from tests.factories import register, truth_inverse, write_case
from tests.factories import score_all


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
