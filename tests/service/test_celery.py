"""Celery scale-out against the real Redis on 127.0.0.1:6379 and a real worker process.

Each test session uses its own queue name and Redis key prefix. Under CI a missing Redis
fails the tests instead of skipping them.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from service import crud
from service.models import Score, Submission
from tests.factories import (LEASE_S, REDIS_URL, add_submission, celery_worker, make_settings, pg_admin_url, pg_exec,
                             register, truth_inverse, wait_for, write_case)

REPO = Path(__file__).resolve().parents[2]


def _sub(factory, sid) -> Submission:
    with factory() as s:
        return s.get(Submission, sid)


def _assert_scored_like_solver(factory, sid):
    with factory() as s:
        scores = crud.scores_of(s, sid)
        recorded = crud.get_case(s, "affine-1").truth_self_score
        n = s.scalar(select(func.count(Score.id)).where(Score.submission_id == sid))
    assert scores["domain"]["eps_abs"]["mean"] == pytest.approx(recorded["domain"]["mean"], abs=1e-6)
    return n


def _settings(data_dir, url, redis_env):
    return make_settings(data_dir, url, broker_url=REDIS_URL, lease_s=LEASE_S)


def test_submit_is_scored_by_a_celery_worker(fresh_db, data_dir, redis_env, tmp_path):
    from service.tasks import enqueue_celery

    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    log_path = tmp_path / "worker.log"
    with celery_worker(redis_env, data_dir, url, log_path):
        wait_for(lambda: b" ready." in log_path.read_bytes(), timeout=30)
        # Added after the worker's start-up sweep: only the published task can get it scored.
        sid = add_submission(factory, _settings(data_dir, url, redis_env), "affine-1", truth_inverse(case))
        assert enqueue_celery(sid) is True
        wait_for(lambda: _sub(factory, sid).status in ("scored", "failed"), timeout=30)
    sub = _sub(factory, sid)
    assert sub.status == "scored", (sub.error, log_path.read_text()[-3000:])
    assert sub.attempts == 1
    assert _assert_scored_like_solver(factory, sid) > 0


def test_worker_killed_mid_task_is_scored_exactly_once_after_restart(fresh_db, data_dir, redis_env, tmp_path):
    """The first worker is held inside the task (claimed, its scores not yet written: PostgreSQL's
    scores table locked, or SQLite's write lock taken once it claimed) until it is SIGKILLed: a real
    lost worker, deterministically. (Uploads that are FIFOs are refused outright since the ingest
    hardening, so they can no longer hold a worker.)"""
    from .procs import scores_locked, sqlite_write_locked

    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    sid = add_submission(factory, _settings(data_dir, url, redis_env), "affine-1", truth_inverse(case))
    r, prefix, queue = redis_env["redis"], redis_env["prefix"], redis_env["queue"]

    log_a, log_b = tmp_path / "worker-a.log", tmp_path / "worker-b.log"
    pg = url.startswith("postgresql")
    with contextlib.ExitStack() as held:
        if pg:
            held.enter_context(scores_locked(url))
        with celery_worker(redis_env, data_dir, url, log_a) as a:  # its start-up sweep publishes the queued row
            if not pg:
                assert held.enter_context(sqlite_write_locked(url.split("sqlite:///", 1)[1], sid))
            wait_for(lambda: _sub(factory, sid).status == "scoring", timeout=30)
            os.killpg(a.pid, signal.SIGKILL)
            a.wait()
    sub = _sub(factory, sid)
    assert sub.status == "scoring" and sub.attempts == 1  # lost mid-task
    assert r.hlen(prefix + "unacked") == 1  # acks_late: the message was not acknowledged

    with celery_worker(redis_env, data_dir, url, log_b):
        wait_for(lambda: _sub(factory, sid).status in ("scored", "failed"), timeout=30)
        # The unacked message comes back after the visibility timeout: a duplicate delivery.
        wait_for(lambda: r.hlen(prefix + "unacked") == 0 and r.llen(prefix + queue) == 0
                 and b"not claimable" in log_b.read_bytes(), timeout=30)
        time.sleep(0.5)
    sub = _sub(factory, sid)
    assert sub.status == "scored", (sub.error, log_b.read_text()[-3000:])
    assert sub.attempts == 2  # one lost attempt, one scoring; the duplicate did nothing
    assert _assert_scored_like_solver(factory, sid) > 0


def test_database_outage_is_retried_then_scored(backend, fresh_db, data_dir, redis_env, tmp_path):
    """A real transient error: the PostgreSQL database refuses connections for a while."""
    from service.tasks import enqueue_celery

    if backend.name != "postgresql":
        pytest.skip("needs a server database that can refuse connections")
    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    admin, db = pg_admin_url(), url.rsplit("/", 1)[1]
    log_path = tmp_path / "worker.log"
    with celery_worker(redis_env, data_dir, url, log_path):
        wait_for(lambda: b" ready." in log_path.read_bytes(), timeout=30)
        # Added after the worker's start-up sweep, so that the only message is the one sent while the
        # database is down (a start-up publish could be claimed before the outage begins).
        sid = add_submission(factory, _settings(data_dir, url, redis_env), "affine-1", truth_inverse(case))
        pg_exec(admin, f'ALTER DATABASE "{db}" ALLOW_CONNECTIONS false')
        pg_exec(admin, f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{db}'")
        try:
            assert enqueue_celery(sid) is True
            try:
                wait_for(lambda: log_path.read_bytes().count(b"transient error") >= 2, timeout=30)
            except AssertionError:
                raise AssertionError("no retried transient error; worker log:\n" + log_path.read_text()[-4000:])
        finally:
            pg_exec(admin, f'ALTER DATABASE "{db}" ALLOW_CONNECTIONS true')
        wait_for(lambda: _sub(factory, sid).status in ("scored", "failed"), timeout=30)
    sub = _sub(factory, sid)
    assert sub.status == "scored" and sub.attempts == 1, (sub.error, log_path.read_text()[-3000:])
    _assert_scored_like_solver(factory, sid)


def test_retry_delay_backs_off_with_a_cap():
    import random

    from service.tasks import CelerySettings, retry_delay

    cs = CelerySettings(retry_backoff_s=1.0, retry_backoff_max_s=10.0)
    rng = random.Random(0)
    delays = [retry_delay(k, cs, rng) for k in range(8)]
    assert all(0.5 * min(10.0, 2.0 ** k) <= d <= min(10.0, 2.0 ** k) for k, d in enumerate(delays))
    assert max(delays) <= 10.0 and delays[5] >= 5.0


def test_worker_without_broker_runs_the_embedded_worker(fresh_db, data_dir, tmp_path):
    """``physreg worker`` with no broker: the embedded polling worker, standalone against the DB."""
    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    sid = add_submission(factory, make_settings(data_dir, url), "affine-1", truth_inverse(case))
    env = {**os.environ, "PHYSREG_DATA_DIR": str(data_dir), "PHYSREG_DATABASE_URL": url, "PHYSREG_BROKER_URL": "",
           "PHYSREG_SWEEP_INTERVAL_S": "0.5"}
    log_path = tmp_path / "embedded.log"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "physreg", "worker"], cwd=REPO, env=env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_for(lambda: _sub(factory, sid).status in ("scored", "failed"), timeout=30)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
    assert _sub(factory, sid).status == "scored", log_path.read_text()[-3000:]
    assert rc == 0
    _assert_scored_like_solver(factory, sid)


def test_start_up_sweep_republishes_only_what_the_broker_lost(fresh_db, data_dir, redis_env):
    """A backlog already on the broker is not published again by a starting worker (each start would add one
    delivery per queued row); an empty broker (restarted without its data) gets every queued row again."""
    from service.tasks import app, enqueue_celery, runtime
    from service.worker import LeaseSweeper, broker_queue_length

    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    settings = _settings(data_dir, url, redis_env)
    sids = [add_submission(factory, settings, "affine-1", truth_inverse(case), method=f"m{i}") for i in range(3)]
    queue = runtime().celery.queue
    assert broker_queue_length(app, queue) == 0
    assert all(enqueue_celery(sid) is True for sid in sids)
    assert broker_queue_length(app, queue) == 3

    published: list[int] = []
    LeaseSweeper(factory, settings, published.append).start_with_full_sweep(
        lambda: broker_queue_length(app, queue)).stop()
    assert published == []  # all three are on the broker
    assert redis_env["redis"].delete(redis_env["prefix"] + queue) == 1  # the broker lost them
    LeaseSweeper(factory, settings, published.append).start_with_full_sweep(
        lambda: broker_queue_length(app, queue)).stop()
    assert sorted(published) == sorted(sids)
    published.clear()
    LeaseSweeper(factory, settings, published.append).start_with_full_sweep(lambda: None).stop()
    assert sorted(published) == sorted(sids)  # unknown queue length: republish, duplicates are no-ops


def test_first_publishes_from_many_threads_configure_the_app_once(fresh_db, data_dir, redis_env):
    """Threads that publish first at once (a dispatcher and a request; a sweeper and a task) share one runtime:
    a second configuration would drop the connections the first is publishing on. Five rounds of eight threads
    (one round alone caught the unlocked race about one time in four)."""
    import threading

    from service.tasks import app, enqueue_celery, runtime
    from service.worker import broker_queue_length

    url, factory = fresh_db
    case = write_case(data_dir)
    register(factory, case)
    settings = _settings(data_dir, url, redis_env)
    sids = [add_submission(factory, settings, "affine-1", truth_inverse(case), method=f"m{i}") for i in range(8)]
    for _ in range(5):
        before = broker_queue_length(app, runtime().celery.queue)
        runtime.cache_clear()
        barrier, seen, ok = threading.Barrier(len(sids)), [], []

        def first_publish(sid):
            barrier.wait()
            seen.append(runtime())
            ok.append(enqueue_celery(sid))

        threads = [threading.Thread(target=first_publish, args=(sid,)) for sid in sids]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert len({id(r) for r in seen}) == 1 and ok == [True] * len(sids)
        assert broker_queue_length(app, runtime().celery.queue) - before == len(sids)
