"""Service test fixtures: every DB test runs on SQLite and on the real PostgreSQL.

Isolation, two ways:
- ``db`` (most tests): one migrated template per backend per session, cloned once per module;
  each test runs inside an outer transaction on one connection (sessions join it through
  SAVEPOINTs) that is rolled back at the end. Nothing is wiped, nothing leaks. Work that a worker would do runs in the test thread.
- ``fresh_db`` (embedded-worker and restart tests): the worker thread and the TestClient's portal
  thread use the DB *concurrently*, which one shared connection cannot do safely (neither
  SQLAlchemy's Connection nor the DBAPI connection are thread-safe). These tests get a new database
  cloned from a migrated template (PostgreSQL ``CREATE DATABASE ... TEMPLATE``, SQLite file copy):
  ~0.1 s, still migrated by Alembic, dropped afterwards.
"""
from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

from service.config import Settings
from service.db import make_engine, make_session_factory, migrate
from tests.factories import redis_client, LEASE_S, PG_HOST, PG_USERS, REDIS_URL, Api, make_settings, new_team, pg_admin_url, pg_exec

@dataclass
class Backend:
    name: str
    template_url: str
    clone: callable
    drop: callable


def _make_sqlite(root: Path) -> Backend:
    template = root / "template.db"
    url = f"sqlite:///{template}"
    migrate(url)
    make_engine(url).dispose()

    def clone(name: str) -> str:
        dst = root / f"{name}.db"
        shutil.copyfile(template, dst)
        return f"sqlite:///{dst}"

    return Backend("sqlite", url, clone, lambda url: None)


def _make_postgres(admin: str, created: list[str]) -> Backend:
    tmpl = f"physreg_t_{uuid.uuid4().hex[:10]}"
    pg_exec(admin, f'CREATE DATABASE "{tmpl}"')
    created.append(tmpl)
    url = f"postgresql+psycopg://{admin.split('://', 1)[1]}/{tmpl}"
    migrate(url)  # migrate() disposes its engine: the template is idle, as CREATE ... TEMPLATE needs

    def clone(name: str) -> str:
        db = f"{tmpl}_{name}"
        pg_exec(admin, f'CREATE DATABASE "{db}" TEMPLATE "{tmpl}"')
        created.append(db)
        return f"postgresql+psycopg://{admin.split('://', 1)[1]}/{db}"

    def drop(url: str) -> None:
        db = url.rsplit("/", 1)[1]
        pg_exec(admin, f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')
        created.remove(db)

    return Backend("postgresql", url, clone, drop)


@pytest.fixture(scope="session")
def _backends(tmp_path_factory):
    """Migrated templates, built once per session on first use; every database is dropped at the end."""
    made: dict[str, Backend | str] = {}
    created: list[str] = []
    admin = None

    def get(name: str) -> Backend:
        nonlocal admin
        if name not in made:
            if name == "sqlite":
                made[name] = _make_sqlite(tmp_path_factory.mktemp("sqlite"))
            else:
                admin = pg_admin_url()
                if admin is None:
                    made[name] = f"PostgreSQL not reachable on {PG_HOST} as {' or '.join(PG_USERS)}"
                else:
                    made[name] = _make_postgres(admin, created)
        b = made[name]
        if isinstance(b, str):
            if os.environ.get("CI"):
                pytest.fail(b)
            pytest.skip(b)
        return b

    yield get
    for db in list(created):
        pg_exec(admin, f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')


# Module scope (with session-wide templates): pytest then runs each module's tests together per
# backend instead of interleaving modules, so module-scoped fixtures of other files (e.g. a Redis
# environment) are set up once per module.
@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def backend(request, _backends) -> Backend:
    """The database backend of this module's run (SQLite, then PostgreSQL)."""
    return _backends(request.param)


@pytest.fixture(scope="module")
def shared_engine(backend):
    """The per-module database of the ``db`` fixture (a clone, so the template stays idle)."""
    url = backend.clone(uuid.uuid4().hex[:8])
    engine = make_engine(url)
    yield engine
    engine.dispose()
    backend.drop(url)


@pytest.fixture
def db(shared_engine):
    """A session factory whose every commit is a SAVEPOINT inside one transaction rolled back after the test."""
    from sqlalchemy.orm import sessionmaker

    conn = shared_engine.connect()
    outer = conn.begin()
    factory = sessionmaker(bind=conn, expire_on_commit=False, join_transaction_mode="create_savepoint")
    try:
        yield factory
    finally:
        outer.rollback()
        conn.close()


@pytest.fixture
def fresh_db(backend):
    """(url, session factory) of a brand-new migrated database, for tests with concurrent threads."""
    url = backend.clone(uuid.uuid4().hex[:8])
    engine = make_engine(url)
    yield url, make_session_factory(engine)
    engine.dispose()
    backend.drop(url)


# -- files and cases ---------------------------------------------------------------
@pytest.fixture
def data_dir(tmp_path) -> Path:
    """An empty data dir under the test's tmp_path."""
    d = tmp_path / "data"
    d.mkdir()
    return d


@pytest.fixture
def settings(data_dir, shared_engine) -> Settings:
    """Settings on the module's database and the test's data dir (embedded worker off)."""
    return make_settings(data_dir, shared_engine.url.render_as_string(hide_password=False))


@pytest.fixture
def api(db, settings):
    """The real app on the rolled-back ``db``; the embedded worker is off, tests score in their own thread."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    app = create_app(settings, session_factory=db)
    with TestClient(app) as client:
        yield Api(client, new_team(db), settings, db)


# -- the real Redis (Celery tests) -------------------------------------------------------
@pytest.fixture(scope="module")
def redis_env():
    """The real Redis with a queue and key prefix of this module's own (skipped without Redis, failed under CI)."""
    client = redis_client()
    tag = f"physreg-test-{uuid.uuid4().hex[:10]}"
    env = {"PHYSREG_BROKER_URL": REDIS_URL, "PHYSREG_CELERY_QUEUE": tag, "PHYSREG_CELERY_KEY_PREFIX": tag + ":",
           "PHYSREG_LEASE_S": str(LEASE_S), "PHYSREG_SWEEP_INTERVAL_S": "0.5",
           "PHYSREG_CELERY_VISIBILITY_TIMEOUT_S": "5", "PHYSREG_CELERY_RESTORE_INTERVAL_S": "0.2",
           "PHYSREG_CELERY_RETRY_BACKOFF_S": "0.3", "PHYSREG_CELERY_RETRY_BACKOFF_MAX_S": "1",
           "PHYSREG_CELERY_MAX_RETRIES": "10"}
    mp = pytest.MonkeyPatch()
    for k, v in env.items():  # this process publishes with the same settings as the workers
        mp.setenv(k, v)
    from service.tasks import runtime
    runtime.cache_clear()
    try:
        yield {"env": env, "redis": client, "prefix": tag + ":", "queue": tag}
    finally:
        mp.undo()
        runtime.cache_clear()
        for key in client.scan_iter(match=f"*{tag}*"):
            client.delete(key)
        client.close()
