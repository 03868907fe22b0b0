"""Method and team names are validated in one place (service.names), the same on upload as on
POST /methods; bad names get a 4xx JSON error on SQLite and PostgreSQL, nothing is stored; the CSV
export cannot be turned into spreadsheet formulas."""
import csv
import io

import numpy as np
import pytest
from sqlalchemy import func, select

from service.models import Method, Submission, Team

from tests.factories import register, truth_inverse, uploads_on_disk, write_case
from tests.factories import score_all

BAD_METHOD_NAMES = {
    "formula": '=HYPERLINK("http://evil.example","x")',
    "plus": "+1+1", "minus": "-2+3", "at": "@SUM(A1)",
    "nul": "a\x00b", "cr_lf": "a\r\nb", "lf": "a\nb", "tab": "x\ty",
    "bidi_override": "abc\u202edcba", "bidi_isolate": "x\u2066y", "zero_width": "a\u200bb",
    "too_long": "a" * 101, "space": "my method", "html": "<b>x</b>", "empty_after_strip": " ",
}
BAD_TEAM_NAMES = {
    "formula": "=cmd|' /C calc'!A0", "at": "@lab", "nul": "lab\x00", "cr_lf": "lab\r\nx",
    "bidi_override": "lab\u202e", "too_long": "t" * 101, "leading_space": " lab",
}


@pytest.fixture
def case(api, data_dir):
    p = write_case(data_dir, "n1", "ns")
    register(api.factory, p)
    return p


def _counts(api) -> tuple[int, int, int]:
    with api.factory() as s:
        return tuple(s.scalar(select(func.count(m.id))) for m in (Method, Submission, Team))


@pytest.mark.parametrize("name", list(BAD_METHOD_NAMES.values()), ids=list(BAD_METHOD_NAMES))
def test_bad_method_names_are_refused_everywhere(api, case, name):
    before = _counts(api)
    r = api.client.post("/api/v1/methods", headers=api.auth, json={"name": name})
    assert 400 <= r.status_code < 500 and set(r.json()["error"]) == {"code", "message", "hint"}, r.text
    r = api.upload("n1", truth_inverse(case), method=name)
    assert 400 <= r.status_code < 500, r.text
    assert r.json()["error"]["code"] in ("bad_method_name", "missing_method"), r.text
    assert _counts(api) == before and uploads_on_disk(api.settings) == []


@pytest.mark.parametrize("name", list(BAD_TEAM_NAMES.values()), ids=list(BAD_TEAM_NAMES))
def test_bad_team_names_are_refused(api, name):
    from fastapi.testclient import TestClient

    from service.app import create_app

    from tests.factories import make_settings

    before = _counts(api)
    app = create_app(make_settings(api.settings.data_dir, api.settings.database_url, admin_token="adm"),
                     session_factory=api.factory)
    with TestClient(app) as client:
        from urllib.parse import quote

        r = client.post(f"/api/v1/admin/teams/{quote(name, safe='')}", headers={"Authorization": "Bearer adm"})
    assert 400 <= r.status_code < 500 and "error" in r.json(), r.text
    assert _counts(api) == before


def test_good_names_pass_and_csv_cells_cannot_be_formulas(api, case):
    from tests.factories import new_team

    for name in ("my-demons", "ants_syn.2", "v1+fast"):
        assert api.client.post("/api/v1/methods", headers=api.auth, json={"name": name}).status_code == 201
    token = new_team(api.factory, "Lab Ünïcode (TU)")
    assert api.upload("n1", truth_inverse(case), method="exact", token=token).status_code == 202
    score_all(api)
    from service import leaderboard as lb

    board = {"suite": "=1+1", "region": "+x", "metric": "-y", "stat": "@z", "unit": "mm",
             "rows": [dict(rank=1, kind="method", team="\tlab", method="m", mean=-0.5, std=0.1, display="-0.500",
                           cases_scored=1, cases_missing=0, mean_runtime_s=None, truth_uncertainty_mm=None)]}
    text = lb.to_csv(board)
    cells = [c for row in csv.reader(io.StringIO(text)) for c in row]
    assert not [c for c in cells if c[:1] in ("=", "+", "@", "\t", "\r") or (c[:1] == "-" and not _number(c))]
    assert "-0.5" in cells  # numbers stay numbers
    r = api.client.get("/api/v1/leaderboard", params={"suite": "ns", "format": "csv"})
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [x["team"] for x in rows if x["kind"] == "method"] == ["Lab Ünïcode (TU)"]


def _number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False
