"""``physreg admin rescore`` and ``physreg admin export`` on real rows (both databases).

Rows "from an older metric version" are real scores of the real scorer, rewritten by
``crud.write_scores`` with ``metric_version=0`` (what every row written before migration 0004 has).
"""
from __future__ import annotations

import argparse
import csv
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service import crud
from service.admin import admin_command
from service.models import LatestScore, OutboxEntry, Score, Submission
from service.scoring import process_submission

from tests.factories import add_submission, make_settings, register, truth_inverse, write_case


def _rescore(settings, method, suite=None) -> int:
    return admin_command(argparse.Namespace(admin_command="rescore", method=method, suite=suite), settings)


def _export(settings, suite, fmt, out=None, **kw) -> int:
    args = dict(admin_command="export", suite=suite, format=fmt, output=out, region="domain", metric="eps_abs",
                stat="mean", per_case=False) | kw
    return admin_command(argparse.Namespace(**args), settings)


def _rows(factory, sid) -> list[tuple]:
    with factory() as s:
        return sorted((r.region, r.metric, r.mean, r.p95, r.metric_version)
                      for r in s.scalars(select(Score).where(Score.submission_id == sid)))


def _age(factory, sid) -> None:
    """Rewrite a submission's scores as an older metric version computed them (same values)."""
    with factory() as s:
        crud.write_scores(s, sid, crud.scores_of(s, sid), metric_version=0)
        s.commit()


@pytest.fixture
def scored(fresh_db, data_dir):
    """Two suites; method m of team lab scored on three cases, method n on one; every row current."""
    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    paths = {c: write_case(data_dir, c, suite, t=t) for c, suite, t in
             (("affine-1", "test", None), ("affine-2", "test", (0.5, -0.25, 0.75)), ("o-1", "other", None))}
    for p in paths.values():
        register(factory, p)
    ids = {(m, c): add_submission(factory, settings, c, truth_inverse(p) + off, method=m)
           for (m, c, off) in (("m", "affine-1", 0.3), ("m", "affine-2", 0.0), ("m", "o-1", 0.0),
                               ("n", "affine-1", 0.1)) for p in [paths[c]]}
    for sid in ids.values():
        process_submission(sid, factory, settings)
    return settings, factory, ids


def test_rescore_queues_older_rows_keeps_them_until_replaced_and_is_idempotent(scored, capsys):
    from solver.scoring import METRIC_VERSION

    settings, factory, ids = scored
    target, other_suite, untouched = ids["m", "affine-1"], ids["m", "o-1"], ids["n", "affine-1"]
    for sid in (target, other_suite, untouched):
        _age(factory, sid)
    before = _rows(factory, target)
    assert before and {r[-1] for r in before} == {0}
    assert _export(settings, "test", "csv") == 0
    board_before = capsys.readouterr().out

    assert _rescore(settings, "m", suite="test") == 0
    out = capsys.readouterr()
    assert out.out.split() == [str(target)] and "queued 1, already current 1" in out.err
    with factory() as s:
        sub = s.get(Submission, target)
        assert (sub.status, sub.attempts, sub.error) == ("queued", 0, None)
        assert s.get(Submission, untouched).status == "scored" and s.get(Submission, other_suite).status == "scored"
        latest = s.scalars(select(LatestScore).where(LatestScore.submission_id == target)).all()
        assert latest  # the leaderboard still has the old scores
    assert _rows(factory, target) == before  # kept until new ones land
    assert _export(settings, "test", "csv") == 0
    assert capsys.readouterr().out == board_before

    assert _rescore(settings, "m", suite="test") == 0  # again: it is in flight, nothing more is queued
    out = capsys.readouterr()
    assert out.out == "" and "queued 0" in out.err and "in flight 1" in out.err

    process_submission(target, factory, settings)  # the worker's part
    after = _rows(factory, target)
    assert {r[-1] for r in after} == {METRIC_VERSION} and len(after) == len(before)
    assert [r[:2] for r in after] == [r[:2] for r in before]
    np.testing.assert_allclose([r[2] for r in after if r[2] is not None],
                               [r[2] for r in before if r[2] is not None], rtol=1e-12)  # same code, same values
    with factory() as s:
        assert s.get(Submission, target).attempts == 1

    assert _rescore(settings, "m", suite="test") == 0
    assert "queued 0, already current 2" in capsys.readouterr().err
    assert _rescore(settings, "m") == 0  # every suite: the other suite's aged row now
    assert capsys.readouterr().out.split() == [str(other_suite)]


def test_submission_api_reports_the_metric_version_of_its_scores(scored):
    """GET /submissions/{id} says which metric definition its scores come from: the current one after
    scoring, 0 for rows aged as before migration 0004, and the current one again after a rescore."""
    from service.app import create_app
    from solver.scoring import METRIC_VERSION

    settings, factory, ids = scored
    sid = ids["m", "affine-2"]
    with TestClient(create_app(settings)) as client:
        def version():
            body = client.get(f"/api/v1/submissions/{sid}").json()
            assert body["current_metric_version"] == METRIC_VERSION
            return body["status"], body["metric_version"]
        assert version() == ("scored", METRIC_VERSION)
        _age(factory, sid)
        assert version() == ("scored", 0)
        assert _rescore(settings, "m", suite="test") == 0
        assert version() == ("queued", None)  # no scores shown while it is rescored
        process_submission(sid, factory, settings)
        assert version() == ("scored", METRIC_VERSION)


def test_rescore_finds_methods_by_id_team_and_name_and_refuses_ambiguity(scored, capsys):
    settings, factory, ids = scored
    add_submission(factory, settings, "affine-1", np.zeros((16, 20, 24, 3)), team="lab2", method="m")
    assert _rescore(settings, "m") == 1
    assert "2 teams have a method named 'm'" in capsys.readouterr().err
    assert _rescore(settings, "lab/m") == 0 and "method lab/m" in capsys.readouterr().err
    with factory() as s:
        mid = s.get(Submission, ids["n", "affine-1"]).method_id
    assert _rescore(settings, str(mid)) == 0 and "method lab/n" in capsys.readouterr().err
    assert _rescore(settings, "nope") == 1 and _rescore(settings, "m", suite="nosuch") == 1


def test_rescore_in_broker_mode_stages_outbox_entries(scored, capsys, monkeypatch):
    from service.tasks import runtime

    settings, factory, ids = scored
    dead = "redis://127.0.0.1:1/0"
    monkeypatch.setenv("PHYSREG_BROKER_URL", dead)  # the publisher's broker: nothing listens there
    runtime.cache_clear()
    try:
        _age(factory, ids["m", "affine-2"])
        assert _rescore(settings.model_copy(update={"broker_url": dead}), "m") == 0
        err = capsys.readouterr().err
        assert "queued 1" in err and "the rest wait in the outbox" in err
        with factory() as s:
            [entry] = s.scalars(select(OutboxEntry)).all()
            assert entry.submission_id == ids["m", "affine-2"] and entry.reason == "rescore" and entry.attempts == 1
    finally:
        monkeypatch.undo()
        runtime.cache_clear()


def test_export_writes_what_the_api_serves(scored, tmp_path, capsys):
    from service.app import create_app

    settings, factory, ids = scored
    out_csv, out_json = tmp_path / "board.csv", tmp_path / "board.json"
    assert _export(settings, "test", "csv", str(out_csv)) == 0
    assert _export(settings, "test", "json", str(out_json), region="domain", metric="eps_abs", stat="p95") == 0
    with TestClient(create_app(settings)) as client:
        api_csv = client.get("/api/v1/leaderboard", params={"suite": "test", "format": "csv"})
        api_json = client.get("/api/v1/leaderboard", params={"suite": "test", "stat": "p95"})
    assert api_csv.status_code == 200 and out_csv.read_text() == api_csv.text
    assert json.loads(out_json.read_text()) == api_json.json()
    rows = {r["method"]: r for r in csv.DictReader(io.StringIO(out_csv.read_text()))}
    assert {"m", "n"} <= set(rows) and rows["m"]["cases_scored"] == "2" and rows["n"]["cases_missing"] == "1"
    with factory() as s:  # method m's mean over the suite's two cases, from its score rows
        vals = [crud.scores_of(s, ids["m", c])["domain"]["eps_abs"]["mean"] for c in ("affine-1", "affine-2")]
    assert float(rows["m"]["mean"]) == pytest.approx(np.mean(vals), rel=1e-9)
    assert _export(settings, "nosuch", "csv") == 1
    assert "nosuch" in capsys.readouterr().err


def test_migration_0004_round_trips_with_rows_and_marks_old_scores_version_0(scored):
    """downgrade 0003 keeps every score row (the column goes, the table is not copied); upgrade gives them 0."""
    from alembic import command
    from sqlalchemy import inspect

    from service.db import alembic_config, make_engine, migrate

    settings, factory, ids = scored
    url = settings.database_url
    with factory() as s:
        n_scores = s.query(Score).count()
    factory.kw["bind"].dispose()
    command.downgrade(alembic_config(url), "0003")
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            assert "outbox" not in inspect(conn).get_table_names()
            assert "metric_version" not in {c["name"] for c in inspect(conn).get_columns("scores")}
            assert conn.exec_driver_sql("SELECT COUNT(*) FROM scores").scalar() == n_scores
        migrate(url)
        with engine.connect() as conn:
            versions = conn.exec_driver_sql("SELECT DISTINCT metric_version FROM scores").scalars().all()
            assert versions == [0] and conn.exec_driver_sql("SELECT COUNT(*) FROM scores").scalar() == n_scores
    finally:
        engine.dispose()
