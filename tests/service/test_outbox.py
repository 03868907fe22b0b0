"""The outbox (service.outbox): uploads accepted while the broker is down are kept with their intent to be
published, and scored exactly once when it is back. Real brokers only: an address where nothing listens
(redis://127.0.0.1:1/0), then the real Redis on 127.0.0.1:6379 (db 7, a key prefix and queue per run)
and a real Celery worker process. Under CI a missing Redis fails the tests instead of skipping them.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import uuid

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update

from service import crud, outbox
from service.models import OutboxEntry, Score, Submission

from tests.factories import redis_client, Api, add_submission, make_settings, new_team, register, truth_inverse, wait_for, write_case
from tests.factories import REPO, celery_worker

REDIS_URL = "redis://127.0.0.1:6379/7"
DEAD_BROKER = "redis://127.0.0.1:1/0"


@pytest.fixture
def redis7():
    """The real Redis under a queue and key prefix of this test's own: each test has a fresh database whose
    submission ids start at 1 again, so a message another test left on a shared queue would name one of them."""
    client = redis_client(REDIS_URL)
    tag = f"physreg-outbox-{uuid.uuid4().hex[:10]}"
    env = {"PHYSREG_BROKER_URL": REDIS_URL, "PHYSREG_CELERY_QUEUE": tag, "PHYSREG_CELERY_KEY_PREFIX": tag + ":",
           "PHYSREG_SWEEP_INTERVAL_S": "0.5", "PHYSREG_CELERY_RESTORE_INTERVAL_S": "0.2",
           "PHYSREG_CELERY_OUTBOX_INTERVAL_S": "0.2", "PHYSREG_CELERY_OUTBOX_BACKOFF_S": "0.2",
           "PHYSREG_CELERY_OUTBOX_BACKOFF_MAX_S": "1"}
    try:
        yield {"env": env, "redis": client, "prefix": tag + ":", "queue": tag}
    finally:
        for key in client.scan_iter(match=f"*{tag}*"):
            client.delete(key)
        client.close()


@pytest.fixture
def broker(redis7, monkeypatch):
    """``broker(url)`` points this process's Celery publisher at ``url`` (as PHYSREG_BROKER_URL does)."""
    from service.tasks import runtime

    def use(url: str) -> None:
        for k, v in {**redis7["env"], "PHYSREG_BROKER_URL": url}.items():
            monkeypatch.setenv(k, v)
        runtime.cache_clear()

    yield use
    monkeypatch.undo()
    runtime.cache_clear()


def _queued_messages(redis7) -> int:
    return redis7["redis"].llen(redis7["prefix"] + redis7["queue"])


def _entries(factory) -> list[OutboxEntry]:
    with factory() as s:
        return list(s.scalars(select(OutboxEntry).order_by(OutboxEntry.id)))


def _staged(factory, settings, case_id: str, n: int) -> list[int]:
    """n queued submissions, each with its outbox entry."""
    ids = [add_submission(factory, settings, case_id, truth_inverse(settings.cases_dir / "test" / f"{case_id}.h5"),
                          method=f"m{i}") for i in range(n)]
    with factory() as s:
        for sid in ids:
            outbox.stage(s, s.get(Submission, sid), settings)
        s.commit()
    return ids


def test_dispatch_backs_off_while_the_broker_is_down_then_publishes_each_entry_once(fresh_db, data_dir, broker,
                                                                                  redis7):
    from service.tasks import enqueue_celery

    url, factory = fresh_db
    settings = make_settings(data_dir, url, broker_url=DEAD_BROKER)
    register(factory, write_case(data_dir))
    ids = _staged(factory, settings, "affine-1", 3)
    broker(DEAD_BROKER)
    r = outbox.dispatch_pending(factory, enqueue_celery, backoff_base_s=30.0)
    assert r.failed == 1 and r.sent == [] and r.error
    first, *rest = _entries(factory)
    assert first.attempts == 1 and first.last_error and all(e.attempts == 0 for e in rest)
    assert all(e.claimed_until is None and e.next_attempt_at is not None for e in [first, *rest])
    with factory() as s:
        assert outbox.depth(s).as_dict() | {"oldest_age_s": 0} == {"pending": 3, "oldest_age_s": 0, "failing": 1}
    again = outbox.dispatch_pending(factory, enqueue_celery)  # all wait out their backoff: nothing is tried
    assert (again.sent, again.dropped, again.failed) == ([], [], 0) and _entries(factory)[0].attempts == 1

    with factory() as s:  # a worker's sweep got this one scored meanwhile: its entry goes, unsent
        s.execute(update(Submission).where(Submission.id == ids[1]).values(status="scored"))
        s.commit()
    broker(REDIS_URL)
    before = _queued_messages(redis7)
    r = outbox.dispatch_pending(factory, enqueue_celery, respect_backoff=False)
    assert sorted(r.sent) == [ids[0], ids[2]] and r.dropped == [ids[1]] and r.failed == 0
    assert _queued_messages(redis7) - before == 2 and _entries(factory) == []
    r = outbox.dispatch_pending(factory, enqueue_celery, respect_backoff=False)
    assert r.handled == 0 and _queued_messages(redis7) - before == 2  # nothing is sent twice


def test_concurrent_dispatchers_send_every_entry_exactly_once(fresh_db, data_dir, broker, redis7):
    from service.tasks import enqueue_celery

    url, factory = fresh_db
    settings = make_settings(data_dir, url, broker_url=REDIS_URL)
    register(factory, write_case(data_dir))
    ids = _staged(factory, settings, "affine-1", 24)
    broker(REDIS_URL)
    before = _queued_messages(redis7)
    sent: list[list[int]] = []
    barrier = threading.Barrier(3)

    def run():
        barrier.wait()
        mine = []
        while True:
            r = outbox.dispatch_pending(factory, enqueue_celery, limit=5)
            mine += r.sent
            if r.handled == 0:
                break
        sent.append(mine)

    threads = [threading.Thread(target=run) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    everything = [sid for part in sent for sid in part]
    assert sorted(everything) == sorted(ids)  # each once, none lost
    assert _queued_messages(redis7) - before == len(ids) and _entries(factory) == []


def test_admin_dispatch_fails_on_a_dead_broker_then_publishes(fresh_db, data_dir, redis7):
    url, factory = fresh_db
    settings = make_settings(data_dir, url, broker_url=REDIS_URL)
    register(factory, write_case(data_dir))
    ids = _staged(factory, settings, "affine-1", 2)
    env = {**os.environ, **redis7["env"], "PHYSREG_DATA_DIR": str(data_dir), "PHYSREG_DATABASE_URL": url}

    def dispatch(broker_url):
        return subprocess.run([sys.executable, "-m", "physreg", "admin", "dispatch"], cwd=REPO, capture_output=True,
                              text=True, timeout=120, env={**env, "PHYSREG_BROKER_URL": broker_url})

    before = _queued_messages(redis7)
    p = dispatch(DEAD_BROKER)
    assert p.returncode == 1 and "published 0" in p.stderr and "2 pending" in p.stderr, p.stderr
    assert len(_entries(factory)) == 2 and _queued_messages(redis7) == before
    p = dispatch(REDIS_URL)
    assert p.returncode == 0 and "published 2" in p.stderr and "0 pending" in p.stderr, p.stderr
    assert _entries(factory) == [] and _queued_messages(redis7) - before == 2
    p = dispatch(REDIS_URL)
    assert p.returncode == 0 and "published 0" in p.stderr and _queued_messages(redis7) - before == 2
    with factory() as s:
        assert [s.get(Submission, i).status for i in ids] == ["queued", "queued"]


def _metric(client, name: str) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    text = client.get("/metrics").text
    return next(s.value for f in text_string_to_metric_families(text) for s in f.samples if s.name == name)


def _score_rows(factory, sid) -> int:
    with factory() as s:
        return s.scalar(select(func.count(Score.id)).where(Score.submission_id == sid))


def test_upload_while_the_broker_is_down_is_kept_then_scored_exactly_once(fresh_db, data_dir, broker, redis7,
                                                                          tmp_path):
    from service.app import create_app
    from service.tasks import enqueue_celery

    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    log_w = tmp_path / "worker.log"
    # The worker's own sweep republishes only rows queued for an hour: only the outbox can get this one scored.
    worker_env = {**redis7["env"], "PHYSREG_REPUBLISH_AFTER_S": "3600"}
    with celery_worker({**redis7, "env": worker_env}, data_dir, url, log_w):
        wait_for(lambda: b" ready." in log_w.read_bytes(), timeout=60)
        broker(DEAD_BROKER)
        settings = make_settings(data_dir, url, broker_url=DEAD_BROKER)
        with TestClient(create_app(settings)) as client:
            api = Api(client, new_team(factory), settings, factory)
            t0 = time.perf_counter()
            r = api.upload("affine-1", truth_inverse(case))
            upload_s = time.perf_counter() - t0
            assert r.status_code == 202, r.text
            sid = r.json()["id"]
            # A hang guard, not a speed target: the upload never waits on the broker.
            assert upload_s < 10.0, upload_s
            wait_for(lambda: any(e.attempts >= 1 for e in _entries(factory)), timeout=30)  # the dispatcher tried
            with factory() as s:
                sub = s.get(Submission, sid)
                assert (sub.status, sub.attempts) == ("queued", 0)
            [entry] = _entries(factory)
            assert entry.submission_id == sid and entry.reason == "upload" and entry.last_error
            ready = client.get("/readyz")
            assert ready.status_code == 503 and ready.json()["checks"]["broker"].startswith("unreachable")
            assert ready.json()["outbox"]["pending"] == 1 and ready.json()["outbox"]["failing"] == 1
            assert _metric(client, "physreg_outbox_depth") == 1 and _metric(client, "physreg_outbox_failing") == 1
            broker(REDIS_URL)  # the broker is back: the same dispatcher now reaches it
            wait_for(lambda: _status(factory, sid) in ("scored", "failed"), timeout=60)
            wait_for(lambda: not _entries(factory), timeout=10)
            assert _metric(client, "physreg_outbox_depth") == 0
        n_rows = _score_rows(factory, sid)
        # A duplicate publish (a dispatcher killed between its publish and the delete) is a no-op.
        assert enqueue_celery(sid, task_id=f"duplicate-{sid}") is True
        wait_for(lambda: b"not claimable" in log_w.read_bytes(), timeout=30)
    with factory() as s:
        sub = s.get(Submission, sid)
        assert sub.status == "scored" and sub.attempts == 1, (sub.error, log_w.read_text()[-3000:])
        recorded = crud.get_case(s, "affine-1").truth_self_score
        assert crud.scores_of(s, sid)["domain"]["eps_abs"]["mean"] == pytest.approx(recorded["domain"]["mean"],
                                                                                     abs=1e-6)
    assert n_rows > 0 and _score_rows(factory, sid) == n_rows
    assert log_w.read_text().count(f"scored submission {sid} ") == 1


def _status(factory, sid) -> str:
    with factory() as s:
        return s.get(Submission, sid).status
