"""Creating teams: `physreg admin create-team` names the database it wrote to, and the admin API
(POST /api/v1/admin/teams with a JSON body, or /admin/teams/{name}) does the same on a running server."""
import argparse

from fastapi.testclient import TestClient

from service import crud
from service.admin import admin_command, database_label
from service.app import create_app

from tests.factories import make_settings

ADMIN = {"Authorization": "Bearer s3cret"}


def test_cli_create_team_prints_the_database_it_wrote_to(fresh_db, data_dir, capsys):
    url, factory = fresh_db
    assert admin_command(argparse.Namespace(admin_command="create-team", name="mylab"),
                         make_settings(data_dir, url)) == 0
    out = capsys.readouterr()
    assert f"created team mylab in database {database_label(url)}" in out.err and "PHYSREG_DATA_DIR" in out.err
    with factory() as s:
        assert crud.authenticate(s, out.out.strip()).name == "mylab"  # stdout is the token alone
    if "@" in url and ":" in url.split("@")[0].split("//")[1]:  # a password in the URL is never printed
        assert url.split("@")[0].split(":")[-1] not in out.err


def test_admin_api_creates_a_team_whose_token_works_on_that_server(fresh_db, data_dir):
    url, _ = fresh_db
    with TestClient(create_app(make_settings(data_dir, url))) as client:
        assert client.post("/api/v1/admin/teams", json={"name": "x"}).status_code == 404  # no admin token set
    with TestClient(create_app(make_settings(data_dir, url, admin_token="s3cret"))) as client:
        r = client.post("/api/v1/admin/teams", json={"name": "x"}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
        r = client.post("/api/v1/admin/teams", json={"name": "mylab"}, headers=ADMIN)
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["team"] == "mylab" and body["database"] == database_label(url)
        m = client.post("/api/v1/methods", json={"name": "a"}, headers={"Authorization": f"Bearer {body['token']}"})
        assert m.status_code == 201 and m.json()["team"] == "mylab"
        r = client.post("/api/v1/admin/teams", json={"name": "mylab"}, headers=ADMIN)
        assert r.status_code == 409 and "error" in r.json()
        r = client.post("/api/v1/admin/teams", json={"name": "=cmd"}, headers=ADMIN)
        assert r.status_code == 422 and r.json()["error"]["code"]
        assert client.post("/api/v1/admin/teams", json={}, headers=ADMIN).status_code == 422
        r = client.post("/api/v1/admin/teams/otherlab", headers=ADMIN)  # the path form answers the same
        assert r.status_code == 201 and r.json()["database"] == database_label(url)
