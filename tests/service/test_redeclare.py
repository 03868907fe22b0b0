"""The duplicate key includes the declaration: the same file with another convention/frame/units is a
new submission, and once it is scored the old one is superseded (off the board, and its status says so)."""
import hashlib
import io

import numpy as np

from tests.factories import register, truth_inverse, wait_for, write_case
from tests.factories import score_all as _score_all

T = [3.0, -2.0, 4.0]


def _bytes(field) -> bytes:
    buf = io.BytesIO()
    np.save(buf, field)
    return buf.getvalue()


def _board(api, suite, method="m"):
    rows = api.client.get("/api/v1/leaderboard", params={"suite": suite, "region": "domain"}).json()["rows"]
    return [r for r in rows if r["kind"] == "method" and r["method"] == method]


def _board_mean(api, suite, expected):
    """The method's board mean once the cached board has caught up with the new score (stale-while-revalidate)."""
    return wait_for(lambda: [r["mean"] for r in _board(api, suite)] == [expected] and expected, timeout=10) \
        if expected else None


def _get(api, sid):
    return api.client.get(f"/api/v1/submissions/{sid}").json()


def test_a_corrected_declaration_replaces_the_wrong_one_on_the_board(api, data_dir):
    p = write_case(data_dir, "p1", "pub", t=T)
    register(api.factory, p)
    data = _bytes(truth_inverse(p))
    sha = hashlib.sha256(data).hexdigest()
    wrong = api.upload("p1", data, convention="forward")  # the user's mistake: an inverse field declared forward
    assert wrong.status_code == 202
    _score_all(api)
    wrong_eps = _get(api, wrong.json()["id"])["scores"]["domain"]["eps_abs"]["mean"]
    assert _board(api, "pub")[0]["mean"] == wrong_eps > 1.0
    again = api.upload("p1", data, convention="forward")  # same file, same declaration: a duplicate
    assert again.status_code == 200 and again.json()["duplicate"] and again.json()["id"] == wrong.json()["id"]

    fixed = api.upload("p1", data)  # same file, declared right: a new submission
    assert fixed.status_code == 202 and not fixed.json()["duplicate"] and fixed.json()["sha256"] == sha
    assert fixed.json()["id"] != wrong.json()["id"]
    assert _get(api, wrong.json()["id"])["status"] == "scored"  # not superseded until the new one is scored
    _score_all(api)
    old, new = _get(api, wrong.json()["id"]), _get(api, fixed.json()["id"])
    assert old["status"] == "superseded" and old["superseded_by"] == new["id"]
    assert old["scores"]["domain"]["eps_abs"]["mean"] == wrong_eps  # its scores stay visible on its page
    assert new["status"] == "scored" and new["superseded_by"] is None and new["convention"] == "inverse"
    assert old["sha256"] == new["sha256"] == sha  # both report the file's own sha256
    assert new["scores"]["domain"]["eps_abs"]["mean"] < 1e-4
    assert _board_mean(api, "pub", new["scores"]["domain"]["eps_abs"]["mean"])  # one row: the corrected one


def test_going_back_to_an_earlier_declaration_is_a_new_submission(api, data_dir):
    p = write_case(data_dir, "p2", "pub2", t=T)
    register(api.factory, p)
    data = _bytes(truth_inverse(p))
    first = api.upload("p2", data).json()["id"]
    second = api.upload("p2", data, frame="ras").json()["id"]
    _score_all(api)
    assert _get(api, first)["status"] == "superseded"
    back = api.upload("p2", data)  # the first reading again: its submission is superseded, so this is new
    assert back.status_code == 202 and back.json()["id"] not in (first, second)
    _score_all(api)
    assert _get(api, second)["superseded_by"] == back.json()["id"]
    assert _board_mean(api, "pub2", _get(api, back.json()["id"])["scores"]["domain"]["eps_abs"]["mean"]) < 1e-4
    assert {_get(api, i)["sha256"] for i in (first, second, back.json()["id"])} == {hashlib.sha256(data).hexdigest()}
    assert api.upload("p2", data).json() == {**back.json(), "status": "scored", "duplicate": True}


def test_a_hidden_case_refuses_the_same_file_with_another_declaration(api, data_dir):
    p = write_case(data_dir, "h1", "hid", visibility="hidden", t=T)
    register(api.factory, p)
    data = _bytes(truth_inverse(p))
    assert api.upload("h1", data).status_code == 202
    r = api.upload("h1", data, convention="forward")  # else a team could try every reading on the hidden case
    assert r.status_code == 409 and r.json()["error"]["code"] == "hidden_resubmission"
    assert "another" in r.json()["error"]["hint"]
    assert api.upload("h1", data).json()["duplicate"] is True
