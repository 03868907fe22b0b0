"""physreg admin and the serve start-up (migrate, register bundles), against both databases."""
import argparse

import pytest
from fastapi.testclient import TestClient

from service import crud
from service.admin import admin_command
from service.app import create_app
from service.server import prepare

from tests.factories import make_settings, write_case


def test_admin_commands(fresh_db, data_dir, capsys):
    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    extra = write_case(data_dir.parent / "elsewhere", "h1", "hid", visibility="hidden")
    assert admin_command(argparse.Namespace(admin_command="create-team", name="mylab"), settings) == 0
    token = capsys.readouterr().out.strip()
    assert admin_command(argparse.Namespace(admin_command="create-team", name="mylab"), settings) == 1
    with factory() as s:
        team = crud.authenticate(s, token)
        assert team is not None and team.name == "mylab"
        assert crud.authenticate(s, token[:-1] + ("A" if token[-1] != "A" else "B")) is None
        secret = token.split("_", 2)[2]
        assert secret not in team.token_hash and len(team.token_hash) == 64  # only the hash is stored
    assert admin_command(argparse.Namespace(admin_command="import", paths=[str(extra)]), settings) == 0
    assert admin_command(argparse.Namespace(admin_command="import", paths=[str(extra)]), settings) == 0  # idempotent
    assert admin_command(argparse.Namespace(admin_command="release", suite="hid", hide=False), settings) == 0
    with factory() as s:
        suite = crud.get_suite(s, "hid")
        assert suite.visibility == "hidden" and suite.released and len(suite.cases) == 1
    assert admin_command(argparse.Namespace(admin_command="release", suite="nope", hide=False), settings) == 1


def test_prepare_registers_bundles_idempotently_and_serves(fresh_db, data_dir):
    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    write_case(data_dir, "c1", "s1")
    write_case(data_dir, "c2", "s1")
    (data_dir / "cases" / "s1" / "broken.h5").write_bytes(b"not hdf5")
    assert sorted(prepare(settings, demo=False)) == ["c1", "c2"]
    assert sorted(prepare(settings, demo=False)) == ["c1", "c2"]
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
        assert [(s["name"], s["n_cases"]) for s in client.get("/api/v1/suites").json()] == [("s1", 2)]


def test_admin_routes_need_the_admin_token(fresh_db, data_dir):
    url, factory = fresh_db
    with TestClient(create_app(make_settings(data_dir, url))) as client:
        assert client.post("/api/v1/admin/teams/x").status_code == 404  # disabled without a token
    with TestClient(create_app(make_settings(data_dir, url, admin_token="s3cret"))) as client:
        assert client.post("/api/v1/admin/teams/x", headers={"Authorization": "Bearer wrong"}).status_code == 401
        r = client.post("/api/v1/admin/teams/x", headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 201
        token = r.json()["token"]
        m = client.post("/api/v1/methods", json={"name": "a"}, headers={"Authorization": f"Bearer {token}"})
        assert m.status_code == 201 and m.json()["team"] == "x"


def test_admin_migrates_only_a_schema_that_is_behind(data_dir, capsys):
    """An empty database is migrated and the command says so; at head, nothing is said or migrated."""
    from service.db import schema_revisions

    url = f"sqlite:///{data_dir / 'admin.db'}"
    settings = make_settings(data_dir, url)
    assert schema_revisions(url)[0] is None
    assert admin_command(argparse.Namespace(admin_command="create-team", name="a"), settings) == 0
    err = capsys.readouterr().err
    current, head = schema_revisions(url)
    assert current == head and f"migrated to {head}" in err and "admin.db" in err  # names the database it wrote
    assert admin_command(argparse.Namespace(admin_command="create-team", name="b"), settings) == 0
    assert "migrated" not in capsys.readouterr().err


def test_admin_orphans_reports_then_removes(fresh_db, data_dir, capsys):
    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    stray = settings.uploads_dir / "7" / "lost.npy"
    stray.parent.mkdir(parents=True)
    stray.write_bytes(b"x" * 2048)
    args = argparse.Namespace(admin_command="orphans", remove=False, min_age_s=0.0)
    assert admin_command(args, settings) == 0
    out = capsys.readouterr()
    assert "uploads/7/lost.npy" in out.out and "1 orphaned upload(s)" in out.err and stray.exists()
    args.remove = True
    assert admin_command(args, settings) == 0
    assert "removed" in capsys.readouterr().err and not stray.exists()
