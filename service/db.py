"""Engine and session factory. SQLite runs in WAL mode with a busy timeout; PostgreSQL via psycopg 3."""
from __future__ import annotations

import logging
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

SQLITE_BUSY_TIMEOUT_MS = 30_000
REPO_ROOT = Path(__file__).resolve().parent.parent
WRITE_OPTION = "physreg_write"


def writing(session: Session) -> Session:
    """Mark the session's next transaction as a writer (BEGIN IMMEDIATE on SQLite; no-op elsewhere).

    Call it before the session's first statement.
    """
    if not session.in_transaction():
        session.connection(execution_options={WRITE_OPTION: True})
    return session


def make_engine(url: str, **kwargs) -> Engine:
    """A SQLAlchemy engine for ``url`` (SQLite: folder created, foreign keys and WAL on)."""
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        # isolation_level=None hands transaction control to SQLAlchemy (BEGIN is emitted below), the
        # documented fix for pysqlite's own transaction handling, which breaks SAVEPOINT.
        engine = create_engine(url, connect_args={"check_same_thread": False, "isolation_level": None}, **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn):
            # A deferred transaction that reads and later writes fails at once (SQLITE_BUSY_SNAPSHOT, no
            # busy wait) if another connection wrote in between; writers therefore begin IMMEDIATE.
            conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get(WRITE_OPTION) else "BEGIN")

        return engine
    if u.drivername in ("postgresql", "postgres"):
        url = u.set(drivername="postgresql+psycopg").render_as_string(hide_password=False)
    return create_engine(url, pool_pre_ping=True, **kwargs)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory whose objects stay readable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False)


def migrations_root() -> Path:
    """The folder holding alembic.ini and alembic/: the source tree, else the working directory
    (a non-editable install, e.g. the Docker image, runs from the checkout root)."""
    for root in (REPO_ROOT, Path.cwd()):
        if (root / "alembic" / "env.py").is_file():
            return root
    raise RuntimeError(f"alembic/ migrations not found under {REPO_ROOT} or {Path.cwd()}")


def alembic_config(url: str):
    """The alembic configuration of this package's migrations, pointed at ``url``."""
    from alembic.config import Config

    root = migrations_root()
    cfg = Config(str(root / "alembic.ini"))
    cfg.set_main_option("script_location", str(root / "alembic"))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def migrate(url: str, revision: str = "head") -> None:
    """``alembic upgrade head``: migrations are the only source of the schema."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)


def schema_revisions(url: str) -> tuple[str | None, str]:
    """(revision the database is at, or None for an empty one; the migrations' head revision)."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    head = ScriptDirectory.from_config(alembic_config(url)).get_current_head()
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            current = MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()
    return current, head


def ensure_schema(url: str) -> str | None:
    """Migrate only when the schema is behind the migrations' head; returns a message saying so, else None."""
    current, head = schema_revisions(url)
    if current == head:
        return None
    migrate(url)
    return f"database schema was at {current or 'empty'}, migrated to {head}"
