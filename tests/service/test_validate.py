"""POST /api/v1/validate on the real app: the upload's reader and checks, diagnostics and the score it
would get, nothing stored, no quota used, hidden cases refused."""
import io

import numpy as np
import pytest
from sqlalchemy import func, select

from service.models import Submission
from solver.fields import ras_to_lps

from tests.factories import register, truth_inverse, uploads_on_disk, write_case

T = [3.0, -2.0, 4.0]


def _validate(api, case_id, field, filename="field.npy", token=None, **form):
    buf = io.BytesIO()
    np.save(buf, field)
    return api.client.post("/api/v1/validate", headers={"Authorization": f"Bearer {token or api.token}"},
                           files={"field": (filename, buf.getvalue(), "application/octet-stream")},
                           data={"case": case_id, **form})


@pytest.fixture
def pub(api, data_dir):
    path = write_case(data_dir, "p1", "pub", t=T)
    register(api.factory, path)
    return truth_inverse(path)


def _rows(api) -> int:
    with api.factory() as s:
        return s.scalar(select(func.count(Submission.id)))


def test_a_correct_field_validates_with_its_score_and_stores_nothing(api, pub):
    r = _validate(api, "p1", pub)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["ok"] and body["warnings"] == [] and body["stored"] is False
    assert body["grid"]["match"] == "exact" and body["grid"]["case_shape"] == list(pub.shape[:3])
    assert body["would_score"]["domain"]["eps_abs"]["max"] < 1e-4  # the exact inverse of an affine map
    d = body["diagnostics"]
    assert d["declared_eps_abs_mean"] < 1e-4 < d["zero_field_eps_abs_mean"]
    assert d["zero_field_eps_abs_mean"] == pytest.approx(np.linalg.norm(T), rel=0.05)  # ~ |t|: a near-translation
    assert {x["reading"] for x in d["readings"]} >= {"negated", "frame=ras", "units=voxel", "convention=forward"}
    # a dry run is no submission: no row, so no quota used, and no file left behind
    assert _rows(api) == 0 and uploads_on_disk(api.settings) == []


def test_half_resolution_is_reported_as_such(api, pub):
    r = _validate(api, "p1", pub[::2, ::2, ::2].copy())
    assert r.status_code == 200, r.text
    assert r.json()["grid"]["match"] == "half_resolution"


@pytest.mark.parametrize("how, form, code", [
    ("forward", {"convention": "forward"}, "convention_suspected"),
    ("negated", {}, "sign_flip_suspected"),
    ("ras", {"frame": "ras"}, "frame_suspected"),
])
def test_wrong_readings_are_named_and_scored_as_declared(api, pub, how, form, code):
    field = -pub if how == "negated" else pub
    body = _validate(api, "p1", field, **form).json()
    codes = [w["code"] for w in body["warnings"]]
    assert not body["ok"] and code in codes
    assert body["declared"] == {"convention": "inverse", "frame": "lps", "units": "mm", **form}
    if body["diagnostics"]["declared_eps_abs_mean"] > body["diagnostics"]["zero_field_eps_abs_mean"]:
        assert codes[0] == "worse_than_zero" and "worse than doing nothing" in body["warnings"][0]["message"]
    # the score is the declared reading's: what the upload would really get
    assert body["would_score"]["domain"]["eps_abs"]["mean"] > 1.0


def test_validate_refuses_what_upload_refuses_and_hidden_cases(api, data_dir, pub):
    hid = write_case(data_dir, "h1", "hid", visibility="hidden", t=T)
    register(api.factory, hid)
    r = _validate(api, "h1", truth_inverse(hid))
    assert r.status_code == 403 and r.json()["error"]["code"] == "hidden_case"
    assert "reveal" in r.json()["error"]["message"]
    r = _validate(api, "p1", np.zeros((3, 4, 5, 3), np.float32))
    assert r.status_code == 422 and r.json()["error"]["code"] == "wrong_grid"
    assert _validate(api, "nope", pub).status_code == 404
    r = api.client.post("/api/v1/validate", headers=api.auth, files={"field": ("f.npy", b"x")})
    assert r.status_code == 422 and r.json()["error"]["code"] == "missing_case"
    r = _validate(api, "p1", pub, units="furlongs")
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_declaration"
    assert _validate(api, "p1", pub, token="prb_x_y").status_code == 401
    assert _rows(api) == 0 and uploads_on_disk(api.settings) == []


def test_a_ras_field_declared_ras_validates_clean(api, pub):
    body = _validate(api, "p1", ras_to_lps(pub), frame="ras").json()
    assert body["ok"], body["warnings"]


def test_dry_runs_use_no_daily_limit(api, pub):
    api.settings.submissions_per_day = 1
    for _ in range(3):
        assert _validate(api, "p1", pub).status_code == 200
    assert api.upload("p1", pub).status_code == 202  # the one submission of the day is still there
    r = api.upload("p1", pub + 0.5)
    assert r.status_code == 429 and r.json()["error"]["code"] == "rate_limited"
    assert _validate(api, "p1", pub).status_code == 200  # and a dry run still answers past the limit
