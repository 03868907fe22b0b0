"""Faults with real processes: a SIGKILLed scorer or API, a killed upload, a broker that is down,
and a backlog over its limit. Nothing accepted is lost; nothing waits for the 600 s lease."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from datetime import timedelta

import httpx
import pytest
from sqlalchemy import func, select

from service import crud
from service.heartbeat import Heartbeat, expire_dead, scorer_alive, scorer_id
from service.models import Score, Submission, utcnow

from tests.factories import add_submission, make_settings, new_team, register, truth_inverse, wait_for, write_case
from .procs import Server, scores_locked, scoring_child, session_members, sqlite_write_locked, upload

CASE = "fault-1"
SIZE = (64, 64, 48)  # scoring takes long enough on SQLite to catch the attempt in 'scoring'


# -- liveness in the database -------------------------------------------------------
def _dead_process_scorer() -> str:
    p = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    me = scorer_id(p.pid)
    p.kill()
    p.wait()
    return me


def test_expire_dead_retakes_gone_and_silent_scorers_only(db, settings):
    register(db, write_case(settings.data_dir))
    field = truth_inverse(settings.cases_dir / "test" / "affine-1.h5")
    now, later = utcnow(), utcnow() + timedelta(hours=1)
    host = scorer_id().rsplit(":", 2)[0]
    rows = {  # name: (scorer, heartbeat_at, retaken?)
        "gone": (_dead_process_scorer(), now, True),
        "reused_pid": (f"{host}:{os.getpid()}:1", now, True),  # this pid, another start time
        "silent_remote": ("elsewhere:123:456", now - timedelta(seconds=60), True),
        "beating_remote": ("elsewhere:123:456", now, False),
        "live_here": (scorer_id(), now, False),
        "legacy": (None, None, False),  # claimed before the heartbeat existed: its lease alone decides
    }
    ids = {name: add_submission(db, settings, "affine-1", field + i, method=name, status="scoring", attempts=1,
                                started_at=now - timedelta(minutes=5), lease_expires_at=later, scorer=sc,
                                heartbeat_at=beat)
           for i, (name, (sc, beat, _)) in enumerate(rows.items())}
    assert scorer_alive(rows["gone"][0]) is False and scorer_alive(scorer_id()) is True
    assert scorer_alive("elsewhere:1:2") is None and scorer_alive(None) is None
    with db() as s:
        retaken = set(expire_dead(s, timeout_s=20.0))
        queued = set(crud.requeue_stale(s, settings.max_attempts))
    expected = {ids[n] for n, (_, _, r) in rows.items() if r}
    assert retaken == expected and queued == expected
    with db() as s:
        assert {n for n, i in ids.items() if s.get(Submission, i).status == "scoring"} == \
            {n for n, (_, _, r) in rows.items() if not r}


def test_heartbeat_beats_only_for_its_own_attempt(db, settings):
    register(db, write_case(settings.data_dir))
    sid = add_submission(db, settings, "affine-1", truth_inverse(settings.cases_dir / "test" / "affine-1.h5"))
    with db() as s:
        assert crud.claim(s, sid, 600.0, 3)
        first = s.get(Submission, sid).heartbeat_at
        assert s.get(Submission, sid).scorer == scorer_id()
    time.sleep(0.01)
    hb = Heartbeat(db, sid, 0.05)
    assert hb.beat()
    with db() as s:
        sub = s.get(Submission, sid)
        assert sub.heartbeat_at > first
        sub.scorer = "elsewhere:1:1"  # another scorer retook it
        s.commit()
    assert not hb.beat()


# -- real processes ------------------------------------------------------------------
@pytest.fixture
def world(fresh_db, data_dir, tmp_path):
    """A case on disk, a team, and the environment of ``physreg serve`` on this database."""
    from benchmarks.synthetic import make_case
    from solver.bundle import BundleReader, write_bundle

    url, factory = fresh_db
    path = write_bundle(data_dir / "cases" / "faults" / f"{CASE}.h5", make_case(SIZE, CASE, "faults", "public"))
    with BundleReader(path) as b:
        inverse = b.array("truth/inverse")
    env = {"PHYSREG_DATA_DIR": str(data_dir), "PHYSREG_DATABASE_URL": url, "PHYSREG_BROKER_URL": "",
           "PHYSREG_EMBEDDED_MODE": "process", "PHYSREG_LEASE_S": "600", "PHYSREG_SWEEP_INTERVAL_S": "1",
           "PHYSREG_HEARTBEAT_TIMEOUT_S": "300", "PHYSREG_ACCESS_LOG": "0", "PHYSREG_SUBMISSIONS_PER_DAY": "0",
           "PHYSREG_TEAM_SUBMISSIONS_PER_DAY": "0"}
    return dict(url=url, factory=factory, data_dir=data_dir, env=env, inverse=inverse, tmp=tmp_path,
                token=new_team(factory))


@contextmanager
def pinned_upload(w, server: Server, method: str):
    """Upload the exact inverse; inside the block its attempt is held in ``scoring`` (a real claim,
    a live heartbeat, its scores not yet written). Yields the submission id."""
    if w["url"].startswith("postgresql"):
        with scores_locked(w["url"]):
            sid = upload(server.url, w["token"], CASE, w["inverse"], method).json()["id"]
            wait_for(lambda: _sub(w, sid).status == "scoring", timeout=30)
            yield sid
        return
    for attempt in range(5):  # SQLite: catch the attempt between its claim and its write
        r = upload(server.url, w["token"], CASE, w["inverse"], f"{method}-{attempt}")
        assert r.status_code == 202, r.text
        sid = r.json()["id"]
        with sqlite_write_locked(w["url"].split("sqlite:///", 1)[1], sid) as caught:
            if caught:
                yield sid
                return
    raise AssertionError("never caught an attempt in 'scoring'")


def _sub(w, sid) -> Submission:
    with w["factory"]() as s:
        return s.get(Submission, sid)


def _assert_scored_once(w, sid, attempts: int):
    sub = _sub(w, sid)
    assert sub.status == "scored", sub.error
    assert sub.attempts == attempts
    with w["factory"]() as s:
        scores = crud.scores_of(s, sid)
        n = s.scalar(select(func.count(Score.id)).where(Score.submission_id == sid))
    assert scores["domain"]["eps_abs"]["mean"] < 1e-3  # the exact inverse of an affine map
    assert n == sum(len(m) for m in scores.values())


def test_killed_scoring_child_is_retaken_at_once(world):
    with Server(world["env"], world["tmp"] / "a.log") as server:
        with pinned_upload(world, server, "child") as sid:
            child = scoring_child(server.proc.pid)
            os.kill(child, signal.SIGKILL)
            t_kill = time.monotonic()
        wait_for(lambda: _sub(world, sid).status in ("scored", "failed"), timeout=30)
        waited = time.monotonic() - t_kill
        assert httpx.get(server.url + "/healthz").status_code == 200
        assert scoring_child(server.proc.pid) != child  # a new child took over
    _assert_scored_once(world, sid, attempts=2)
    assert waited < 30, server.log_text()


def test_hung_scoring_child_is_killed_after_its_lease_and_retaken(world):
    env = {**world["env"], "PHYSREG_LEASE_S": "6"}  # heartbeat timeout stays 300 s: the lease decides
    with Server(env, world["tmp"] / "a.log") as server:
        with pinned_upload(world, server, "hung") as sid:
            child = scoring_child(server.proc.pid)
            os.kill(child, signal.SIGSTOP)  # alive, silent, never finishing
        wait_for(lambda: _sub(world, sid).status in ("scored", "failed"), timeout=40)
        assert scoring_child(server.proc.pid) != child
    assert not os.path.exists(f"/proc/{child}") or open(f"/proc/{child}/stat").read().split(")")[1].split()[0] == "Z"
    _assert_scored_once(world, sid, attempts=2)


def test_killed_api_leaves_no_process_and_a_restart_retakes_at_once(world):
    server = Server(world["env"], world["tmp"] / "a.log").start()
    try:
        with pinned_upload(world, server, "api") as sid:
            scoring_child(server.proc.pid)
            assert len(session_members(server.proc.pid)) >= 3  # API, scoring child, resource tracker
            server.kill()
            # the scoring child (parent-death signal) and the resource tracker (its pipe closes) follow
            wait_for(lambda: not session_members(server.proc.pid), timeout=10)
    finally:
        server.stop()
    sub = _sub(world, sid)
    assert sub.status == "scoring" and sub.attempts == 1  # lost mid-score; lease 600 s, heartbeat timeout 300 s
    t0 = time.monotonic()
    with Server(world["env"], world["tmp"] / "b.log") as again:
        wait_for(lambda: _sub(world, sid).status in ("scored", "failed"), timeout=30)
    assert time.monotonic() - t0 < 30, again.log_text()
    _assert_scored_once(world, sid, attempts=2)


def test_killed_upload_leaves_a_temp_file_that_a_restart_removes(world):
    import socket

    env = {**world["env"], "PHYSREG_TMP_GRACE_S": "0"}
    tmp = world["data_dir"] / "uploads" / ".tmp"
    server = Server(env, world["tmp"] / "a.log").start()
    try:
        stored = upload(server.url, world["token"], CASE, world["inverse"], "kept").json()["id"]
        head = (b'--B\r\nContent-Disposition: form-data; name="method"\r\n\r\nm\r\n--B\r\nContent-Disposition: '
                b'form-data; name="field"; filename="f.npy"\r\nContent-Type: application/octet-stream\r\n\r\n')
        with socket.create_connection(("127.0.0.1", server.port)) as sock:
            sock.sendall(b"POST /api/v1/cases/%s/submissions HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n"
                         b"Content-Type: multipart/form-data; boundary=B\r\nContent-Length: 3000000\r\n\r\n"
                         % (CASE.encode(), world["token"].encode()) + head + b"\0" * 1_000_000)
            wait_for(lambda: any(p.stat().st_size > 0 for p in tmp.glob("tmp-*")), timeout=20)
            server.kill()
    finally:
        server.stop()
    assert list(tmp.glob("tmp-*"))  # the killed upload's partial file
    with Server(env, world["tmp"] / "b.log"):
        assert not list(tmp.glob("tmp-*"))
        assert (world["data_dir"] / _sub(world, stored).file_path).is_file()  # stored uploads untouched


def test_clean_tmp_keeps_recent_files_then_removes_them_once_untouched(tmp_path):
    from service.config import Settings
    from service.server import clean_tmp, clean_tmp_at_start

    settings = Settings(data_dir=tmp_path, tmp_grace_s=0.5)
    tmp = settings.uploads_dir / ".tmp"
    tmp.mkdir(parents=True)
    old, fresh, busy = tmp / "tmp-old.npy", tmp / "tmp-fresh.npy", tmp / "tmp-busy.npy"
    for p in (old, fresh, busy):
        p.write_bytes(b"x" * 10)
    os.utime(old, (time.time() - 120, time.time() - 120))
    assert clean_tmp_at_start(settings) == [old]
    assert fresh.exists() and busy.exists() and not old.exists()
    late = tmp / "tmp-late.npy"  # an upload of this process after start: never the timer's business
    late.write_bytes(b"z" * 10)
    os.utime(late, (time.time() - 120, time.time() - 120))
    t_end = time.monotonic() + 10
    while fresh.exists() and time.monotonic() < t_end:  # a live upload keeps writing until the second pass
        busy.write_bytes(b"y" * 10)
        time.sleep(0.02)
    assert not fresh.exists() and busy.exists() and late.exists()
    assert clean_tmp(settings, only={"tmp-late.npy"})[0] == [late]


# -- broker down ---------------------------------------------------------------------
from tests.factories import celery_worker  # noqa: E402 (redis_env is a conftest fixture)


def test_broker_down_uploads_return_fast_and_the_sweep_publishes_them(world, redis_env):
    env = {**world["env"], **redis_env["env"], "PHYSREG_BROKER_URL": "redis://127.0.0.1:1/0"}
    worker_env = {"PHYSREG_REPUBLISH_AFTER_S": "1", "PHYSREG_SWEEP_INTERVAL_S": "0.5",
                  "PHYSREG_HEARTBEAT_TIMEOUT_S": "300", "PHYSREG_LEASE_S": "600"}  # one attempt each
    log_w = world["tmp"] / "worker.log"
    with celery_worker({**redis_env, "env": {**redis_env["env"], **worker_env}}, world["data_dir"], world["url"],
                       log_w):
        wait_for(lambda: b" ready." in log_w.read_bytes(), timeout=60)
        with Server(env, world["tmp"] / "api.log") as server:
            health, stop = [], threading.Event()

            def poll():
                while not stop.is_set():
                    t = time.perf_counter()
                    assert httpx.get(server.url + "/healthz", timeout=30).status_code == 200
                    health.append(time.perf_counter() - t)
                    time.sleep(0.02)

            def one(i):
                t = time.perf_counter()
                r = upload(server.url, world["token"], CASE, world["inverse"], f"m{i}")
                assert r.status_code == 202, r.text
                return r.status_code, r.json()["id"], time.perf_counter() - t

            poller = threading.Thread(target=poll)
            poller.start()
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(8) as ex:
                results = list(ex.map(one, range(8)))
            stop.set()
            poller.join()
        assert [c for c, _, _ in results] == [202] * 8
        # The event loop never waits on the broker: before, each upload blocked it ~1.5 s (8 uploads: /healthz
        # stalled 7.7 s here); the margins leave room for a loaded 2-core machine.
        assert max(health) < 2.0, (max(health), server.log_text())
        assert max(t for _, _, t in results) < 8.0
        ids = [i for _, i, _ in results]
        wait_for(lambda: all(_sub(world, i).status in ("scored", "failed") for i in ids), timeout=60)
    for i in ids:
        _assert_scored_once(world, i, attempts=1)


# -- the backlog limit ---------------------------------------------------------------
def test_full_queue_answers_429_with_retry_after_and_stores_nothing(db, data_dir, shared_engine):
    from fastapi.testclient import TestClient

    from service.app import create_app

    from tests.factories import Api, uploads_on_disk

    settings = make_settings(data_dir, shared_engine.url.render_as_string(hide_password=False), max_queued=2)
    path = write_case(data_dir)
    register(db, path)
    field = truth_inverse(path)
    with TestClient(create_app(settings, session_factory=db)) as client:
        api = Api(client, new_team(db), settings, db)
        ids = [api.upload("affine-1", field + i, method=f"m{i}").json()["id"] for i in range(2)]
        r = api.upload("affine-1", field + 5, method="over")
        assert r.status_code == 429 and r.json()["error"]["code"] == "queue_full"
        assert int(r.headers["Retry-After"]) >= 1
        with db() as s:
            assert s.scalar(select(func.count(Submission.id))) == 2
        assert len(uploads_on_disk(settings)) == 2
        with db() as s:  # one is scored: room for one more
            sub = s.get(Submission, ids[0])
            sub.status, sub.finished_at = "scored", utcnow()
            s.commit()
        assert api.upload("affine-1", field + 5, method="over").status_code == 202
        assert api.upload("affine-1", field + 6, method="over2").status_code == 429
        settings.max_queued = 0  # no limit
        assert api.upload("affine-1", field + 6, method="over2").status_code == 202
