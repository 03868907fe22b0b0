"""The HTTP API on the real app, real DB and real files."""
import csv
import io

import numpy as np
import pytest
from sqlalchemy import func, select

from service.models import Method, Submission
from tests.factories import score_all
from solver.fields import norm

from tests.factories import register, truth_inverse, uploads_on_disk, write_case


@pytest.fixture
def case(api, data_dir):
    path = write_case(data_dir, "affine-1", "test", kind="surface", split="test")
    register(api.factory, path)
    return path


def _n_submissions(api):
    with api.factory() as s:
        return s.scalar(select(func.count(Submission.id)))


def test_discovery_endpoints(api, case):
    c = api.client
    h = c.get("/healthz")
    assert h.status_code == 200 and h.json()["cases"] == 1
    suites = c.get("/api/v1/suites").json()
    assert [(s["name"], s["n_cases"], s["visibility"]) for s in suites] == [("test", 1, "public")]
    assert c.get("/api/v1/suites/test").json()["cases"][0]["case_id"] == "affine-1"
    assert [x["case_id"] for x in c.get("/api/v1/cases", params={"suite": "test"}).json()] == ["affine-1"]
    assert c.get("/api/v1/cases", params={"suite": "nope"}).json() == []
    d = c.get("/api/v1/cases/affine-1").json()
    assert d["grid"]["size"] == [24, 20, 16] and d["load_kind"] == "surface" and d["split"] == "test"
    assert set(d["organs"]) == {"soft_tissue", "prostate"}
    assert d["truth_self_score"]["prostate"]["mean"] < 1e-3
    assert d["magnitude_mm"] == pytest.approx(float(np.max(norm(
        __import__("solver.bundle", fromlist=["x"]).read_bundle(case).forward.astype(float))[
        __import__("solver.bundle", fromlist=["x"]).read_bundle(case).valid])), rel=1e-6)
    r = c.get("/api/v1/cases/nope")
    assert r.status_code == 404 and set(r.json()["error"]) == {"code", "message", "hint"}
    assert c.get("/api/v1/suites/nope").json()["error"]["code"] == "unknown_suite"


def test_public_files_keep_geometry_and_public_truth_is_served(api, case):
    import SimpleITK as sitk

    from solver.bundle import read_bundle
    from solver.grid import Grid

    b = read_bundle(case)
    r = api.client.get("/api/v1/cases/affine-1/files/reference.nii.gz")
    assert r.status_code == 200
    p = api.settings.data_dir / "dl.nii.gz"
    p.write_bytes(r.content)
    img = sitk.ReadImage(str(p))
    assert Grid.from_sitk(img).mismatch(b.grid) == []
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), b.reference_image)
    r = api.client.get("/api/v1/cases/affine-1/files/truth_inverse.nii.gz")
    assert r.status_code == 200
    p.write_bytes(r.content)
    np.testing.assert_allclose(sitk.GetArrayFromImage(sitk.ReadImage(str(p))), b.inverse)
    assert api.client.get("/api/v1/cases/affine-1/files/../../physreg.db").status_code == 404
    assert api.client.get("/api/v1/cases/affine-1/files/mesh.h5").json()["error"]["code"] == "unknown_file"


def test_methods(api):
    r = api.client.post("/api/v1/methods", json={"name": "demons", "version": "2", "parameters": {"it": 5}},
                        headers=api.auth)
    assert r.status_code == 201 and r.json()["team"] == "lab"
    assert api.client.post("/api/v1/methods", json={"name": "demons"}, headers=api.auth).status_code == 409
    assert api.client.post("/api/v1/methods", json={"name": "x"}).status_code == 401
    bad = api.client.post("/api/v1/methods", json={"name": "../x"}, headers=api.auth)
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "invalid_request"
    assert [m["name"] for m in api.client.get("/api/v1/methods").json()] == ["demons"]


def test_upload_then_score(api, case):
    r = api.upload("affine-1", truth_inverse(case), method="exact", runtime_s=2.5)
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["status"] == "queued" and body["status_url"] == f"/api/v1/submissions/{body['id']}"
    assert api.client.get(body["status_url"]).json()["status"] == "queued"
    score_all(api)
    s = api.client.get(body["status_url"]).json()
    assert s["status"] == "scored" and s["runtime_s"] == 2.5 and s["method"] == "exact" and not s["scores_hidden"]
    recorded = api.client.get("/api/v1/cases/affine-1").json()["truth_self_score"]
    for region in ("domain", "prostate"):
        assert s["scores"][region]["eps_abs"]["mean"] == pytest.approx(recorded[region]["mean"], abs=1e-6)
    stored = uploads_on_disk(api.settings)
    assert len(stored) == 1 and stored[0].suffix == ".npy" and "field" not in stored[0].name


BAD = [
    # (name, filename, payload builder, form, status, code)
    ("wrong grid", "f.npy", lambda g: np.zeros((4, 5, 6, 3), np.float32), {}, 422, "wrong_grid"),
    ("components", "f.npy", lambda g: np.zeros(g + (2,), np.float32), {}, 422, "bad_components"),
    ("nan", "f.npy", lambda g: np.full(g + (3,), np.nan, np.float32), {}, 422, "non_finite"),
    ("int dtype", "f.npy", lambda g: np.zeros(g + (3,), np.int16), {}, 422, "bad_dtype"),
    ("corrupt", "f.npy", lambda g: b"\x93NUMPY garbage", {}, 422, "corrupt_file"),
    ("pickle", "f.npy", lambda g: np.array([{"a": 1}], dtype=object), {}, 422, ("pickle_refused", "corrupt_file")),
    ("format", "f.exe", lambda g: b"MZ", {}, 415, "unknown_format"),
    ("convention", "f.npy", lambda g: np.zeros(g + (3,), np.float32), {"convention": "sideways"}, 422,
     "bad_declaration"),
    ("runtime", "f.npy", lambda g: np.zeros(g + (3,), np.float32), {"runtime_s": "-1"}, 422, "bad_runtime"),
]


@pytest.mark.parametrize("name,filename,make,form,status,code", BAD, ids=[b[0] for b in BAD])
def test_bad_inputs_give_4xx_and_store_nothing(api, case, name, filename, make, form, status, code):
    payload = make((16, 20, 24))
    if isinstance(payload, np.ndarray):
        buf = io.BytesIO()
        np.save(buf, payload, allow_pickle=True)
        payload = buf.getvalue()
    r = api.upload("affine-1", payload, filename=filename, **form)
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] in ((code,) if isinstance(code, str) else code) and err["message"] and "hint" in err
    assert _n_submissions(api) == 0 and uploads_on_disk(api.settings) == []
    with api.factory() as s:
        assert s.scalar(select(func.count(Method.id))) == 0


def test_auth_case_and_form_errors(api, case):
    field = np.zeros((16, 20, 24, 3), np.float32)
    assert api.upload("affine-1", field, token="prb_nope_nope").status_code == 401
    r = api.client.post("/api/v1/cases/affine-1/submissions", files={"field": ("f.npy", b"x")})
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    assert r.headers["www-authenticate"] == "Bearer"
    assert api.upload("nope", field).status_code == 404
    r = api.client.post("/api/v1/cases/affine-1/submissions", headers=api.auth, data={"method": "m"})
    assert r.status_code == 415 and r.json()["error"]["code"] == "not_multipart"
    r = api.client.post("/api/v1/cases/affine-1/submissions", headers=api.auth, files={"other": ("a.npy", b"1")},
                        data={"method": "m"})
    assert r.status_code == 422
    r = api.upload("affine-1", field, method="")
    assert r.status_code == 422 and r.json()["error"]["code"] == "missing_method"
    assert _n_submissions(api) == 0 and uploads_on_disk(api.settings) == []


def test_upload_limit_is_enforced_while_streaming(api, case):
    api.settings.max_upload_mb = 0.1  # 105 kB: the field is 92 kB as float32, 184 kB as float64
    assert api.upload("affine-1", np.zeros((16, 20, 24, 3), np.float32)).status_code == 202
    r = api.upload("affine-1", np.ones((16, 20, 24, 3), np.float64))
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"

    # No Content-Length: a chunked body must be cut off by the running limit, not buffered.
    boundary = "b0undary"

    def body():
        yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"method\"\r\n\r\nm\r\n"
               f"--{boundary}\r\nContent-Disposition: form-data; name=\"field\"; filename=\"f.npy\"\r\n"
               "Content-Type: application/octet-stream\r\n\r\n").encode()
        for _ in range(100):
            yield b"\0" * 4096
        yield f"\r\n--{boundary}--\r\n".encode()

    r = api.client.post("/api/v1/cases/affine-1/submissions", content=body(),
                        headers={**api.auth, "Content-Type": f"multipart/form-data; boundary={boundary}"})
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"
    assert len(uploads_on_disk(api.settings)) == 1 and _n_submissions(api) == 1  # only the accepted one
    assert not list((api.settings.uploads_dir / ".tmp").glob("*"))


def test_duplicate_is_idempotent_and_limit_counts_per_method_per_suite(api, case):
    api.settings.submissions_per_day = 2
    f = truth_inverse(case)
    r1 = api.upload("affine-1", f, method="a")
    r2 = api.upload("affine-1", f, method="a")
    assert r1.status_code == 202 and r2.status_code == 200
    assert r2.json()["id"] == r1.json()["id"] and r2.json()["duplicate"] is True
    assert api.upload("affine-1", f + 0.5, method="a").status_code == 202
    r = api.upload("affine-1", f + 1.0, method="a")
    assert r.status_code == 429 and r.json()["error"]["code"] == "rate_limited"
    assert api.upload("affine-1", f, method="a").status_code == 200  # a duplicate is not a new submission
    assert api.upload("affine-1", f + 1.0, method="b").status_code == 202  # the limit is per method
    assert _n_submissions(api) == 3 and len(uploads_on_disk(api.settings)) == 3


def test_new_method_names_do_not_lift_the_team_limit(api, case):
    api.settings.submissions_per_day = 0
    api.settings.team_submissions_per_day = 2
    f = truth_inverse(case)
    assert api.upload("affine-1", f, method="m1").status_code == 202
    assert api.upload("affine-1", f + 0.5, method="m2").status_code == 202
    r = api.upload("affine-1", f + 1.0, method="m3")
    assert r.status_code == 429 and "team" in r.json()["error"]["message"]
    assert api.upload("affine-1", f, method="m1").status_code == 200  # duplicates still answer
    assert _n_submissions(api) == 2 and len(uploads_on_disk(api.settings)) == 2


def test_declared_frame_units_and_convention_reach_the_scorer(api, case):
    from solver.bundle import read_bundle
    from solver.fields import mm_to_voxel, ras_to_lps

    b = read_bundle(case)
    w = b.inverse.astype(np.float64)
    ids = [api.upload("affine-1", ras_to_lps(w).astype(np.float32), method="ras", frame="ras").json()["id"],
           api.upload("affine-1", mm_to_voxel(w, b.grid).astype(np.float32), method="vox", units="voxel").json()["id"],
           api.upload("affine-1", b.forward, method="fwd", convention="Forward").json()["id"],
           api.upload("affine-1", ras_to_lps(w).astype(np.float32), method="undeclared").json()["id"]]
    score_all(api)
    eps = [api.client.get(f"/api/v1/submissions/{i}").json()["scores"]["domain"]["eps_abs"]["mean"] for i in ids]
    assert max(eps[:3]) < 1e-3  # each declared reading converted back to the exact map
    assert eps[3] > 100 * max(eps[:3])  # the same RAS field declared as LPS is scored as it reads
    sub = api.client.get(f"/api/v1/submissions/{ids[2]}").json()
    assert (sub["convention"], sub["frame"], sub["units"]) == ("forward", "lps", "mm")


def test_hidden_case_metadata_shows_no_truth_statistics(db, data_dir, settings):
    from fastapi.testclient import TestClient

    from service.app import create_app

    from tests.factories import register, write_case

    register(db, write_case(data_dir, "hidden-1", suite="secret", visibility="hidden"))
    register(db, write_case(data_dir, "open-1", suite="open", visibility="public"))
    with TestClient(create_app(settings, session_factory=db)) as client:
        hidden = client.get("/api/v1/cases/hidden-1").json()
        public = client.get("/api/v1/cases/open-1").json()
    assert hidden["magnitude_mm"] is None and hidden["truth_self_score"] is None
    assert public["magnitude_mm"] > 0 and public["truth_self_score"]["prostate"]["max"] < 1e-4
