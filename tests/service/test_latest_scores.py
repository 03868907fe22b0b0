"""latest_scores: kept by write_scores (latest submission id per method and case wins, whatever the
scoring order), rebuilt identically by the migration's backfill; the truth uncertainty beside the board."""
import csv
import io

import numpy as np
import pytest
from sqlalchemy import select, text

from service import crud
from service.models import Case, LatestScore
from service.scoring import TruthCache, process_submission

from tests.factories import add_submission, make_settings, register, truth_inverse, write_case
from tests.factories import score_all


def _latest(factory) -> list[tuple]:
    with factory() as s:
        return sorted(s.execute(select(LatestScore.method_id, LatestScore.case_id, LatestScore.region,
                                       LatestScore.metric, LatestScore.submission_id, LatestScore.mean)).all())


def test_latest_submission_wins_whatever_the_scoring_order(db, data_dir):
    settings = make_settings(data_dir, "sqlite://")
    p = write_case(data_dir, "l1", "ls")
    register(db, p)
    old = add_submission(db, settings, "l1", np.zeros_like(truth_inverse(p)))
    new = add_submission(db, settings, "l1", truth_inverse(p))
    for sid in (new, old):  # the newer one is scored first
        process_submission(sid, db, settings, cache=TruthCache(1))
    rows = _latest(db)
    assert rows and {r[4] for r in rows} == {new}
    dom = [r for r in rows if r[2] == "domain" and r[3] == "eps_abs"][0]
    assert dom[5] < 1e-3  # the exact inverse's score, not the zero field's
    with db() as s:
        assert crud.scores_of(s, old)["domain"]["eps_abs"]["mean"] > 0.5  # the old one keeps its own scores


def test_migration_backfill_equals_the_maintained_table(fresh_db, data_dir):
    from alembic import command

    from service.db import alembic_config, migrate

    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    p = write_case(data_dir, "b1", "bs")
    register(factory, p)
    for field, method in ((np.zeros_like(truth_inverse(p)), "a"), (truth_inverse(p), "a"), (truth_inverse(p), "b")):
        sid = add_submission(factory, settings, "b1", field, method=method)
        process_submission(sid, factory, settings, cache=TruthCache(1))
    maintained = _latest(factory)
    assert len({(r[0], r[1]) for r in maintained}) == 2
    with factory() as s:
        n_scores = s.execute(text("SELECT count(*) FROM scores")).scalar()
    command.downgrade(alembic_config(url), "0001")
    with factory() as s:  # the downgrade lost nothing: a batch-mode table copy on SQLite DROPs the old
        # table, and with foreign keys on that DROP cascades to every row that references it
        assert s.execute(text("SELECT count(*) FROM submissions WHERE status = 'scored'")).scalar() == 3
        assert s.execute(text("SELECT count(*) FROM scores")).scalar() == n_scores > 0
    migrate(url)
    assert _latest(factory) == maintained


def test_truth_uncertainty_beside_the_scores(api, data_dir):
    paths = [write_case(data_dir, f"u{i}", "us") for i in (1, 2)]
    for p in paths:
        register(api.factory, p)
    with api.factory() as s:
        for cid, unc in (("u1", {"domain": 0.02, "prostate": 0.05}), ("u2", {"domain": 0.04})):
            c = s.scalar(select(Case).where(Case.case_id == cid))
            c.stats = dict(c.stats, truth_uncertainty_mm=unc)
        s.commit()
    for p, cid in zip(paths, ("u1", "u2")):
        api.upload(cid, truth_inverse(p) + 0.1, method="m")
    score_all(api)
    b = api.client.get("/api/v1/leaderboard", params={"suite": "us"}).json()
    assert b["truth_uncertainty_mm"] == pytest.approx(0.03)
    assert "not significant" in b["uncertainty_note"]
    assert [r["truth_uncertainty_mm"] for r in b["rows"]] == [pytest.approx(0.03)] * len(b["rows"])
    text = api.client.get("/api/v1/leaderboard", params={"suite": "us", "format": "csv"}).text
    assert [float(r["truth_uncertainty_mm"]) for r in csv.DictReader(io.StringIO(text))] == \
        [pytest.approx(0.03)] * len(b["rows"])
    page = api.client.get("/leaderboard/us", params={"region": "domain"}).text  # the page defaults to prostate
    assert "Truth uncertainty 0.03 mm" in page and "not significant" in page
    # a case without it for the region, or a metric not in mm: omitted, not guessed
    for params in ({"region": "prostate"}, {"metric": "dice"}):
        b = api.client.get("/api/v1/leaderboard", params={"suite": "us", **params}).json()
        assert b["truth_uncertainty_mm"] is None and b["uncertainty_note"] is None
        assert "Truth uncertainty" not in api.client.get("/leaderboard/us", params=params).text
        text = api.client.get("/api/v1/leaderboard", params={"suite": "us", "format": "csv", **params}).text
        assert {r["truth_uncertainty_mm"] for r in csv.DictReader(io.StringIO(text))} <= {""}


def test_a_failed_hidden_submission_frees_its_slot(api, data_dir):
    p = write_case(data_dir, "f1", "fs", visibility="hidden")
    register(api.factory, p)
    from service.models import Submission

    bad = api.upload("f1", truth_inverse(p), method="m")
    assert bad.status_code == 202
    with api.factory() as s:
        s.get(Submission, bad.json()["id"]).status = "failed"
        s.commit()
    assert api.upload("f1", truth_inverse(p) + 0.5, method="m").status_code == 202
    r = api.upload("f1", truth_inverse(p) + 0.7, method="m")
    assert r.status_code == 409 and r.json()["error"]["code"] == "hidden_resubmission"
    assert api.upload("f1", truth_inverse(p) + 0.5, method="m").json()["duplicate"] is True
