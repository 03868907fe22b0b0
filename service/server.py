"""``physreg serve``: migrate, register the bundles on disk (or build the demo suite), then run uvicorn."""
from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path

from solver.suites import build_suite_command

from .config import Settings
from .db import make_engine, migrate
from .orphans import remove_if_unused
from .registry import register_cases

log = logging.getLogger(__name__)


def wait_for_database(url: str, timeout_s: float = 30.0) -> None:
    """Wait until the database answers ``SELECT 1``; RuntimeError after ``timeout_s`` seconds."""
    engine = make_engine(url)
    t_end = time.monotonic() + timeout_s
    try:
        while True:
            try:
                with engine.connect() as conn:
                    conn.exec_driver_sql("SELECT 1")
                return
            except Exception as exc:  # noqa: BLE001 - retried until the deadline
                if time.monotonic() > t_end:
                    raise RuntimeError(f"database not reachable after {timeout_s:.0f} s: {exc}") from exc
                time.sleep(1.0)
    finally:
        engine.dispose()


def build_demo(settings: Settings) -> None:
    """Build the demo suite into the cases folder; SystemExit if the build fails."""
    log.info("no case registered: building the demo suite %s into %s", settings.demo_suite, settings.cases_dir)
    rc = build_suite_command(argparse.Namespace(name=settings.demo_suite, out=str(settings.cases_dir), force=False,
                                                json=False, verbose=False))
    if rc:
        raise SystemExit(f"building the demo suite failed (exit {rc})")


def clean_tmp(settings: Settings, now: float | None = None, only: set[str] | None = None) -> tuple[list[Path], list[Path]]:
    """Remove partial uploads left in ``uploads/.tmp`` by a killed server: files not modified for
    ``tmp_grace_s`` (a live upload of another process sharing the data dir keeps writing to its
    file). ``only``: consider these file names alone. Returns (removed, kept for being too recent)."""
    tmp = settings.uploads_dir / ".tmp"
    now = time.time() if now is None else now
    removed, young = [], []
    for p in sorted(tmp.iterdir()) if tmp.is_dir() else []:
        if only is not None and p.name not in only:
            continue
        try:
            st = p.lstat()
            if not p.is_file() or p.is_symlink():
                continue
            if now - st.st_mtime < settings.tmp_grace_s:
                young.append(p)
                continue
            if not remove_if_unused(p):  # an upload still being received holds its file's lock
                continue
            removed.append(p)
            log.info("removed partial upload %s (%d bytes)", p.name, st.st_size)
        except FileNotFoundError:
            continue
    return removed, young


def clean_tmp_at_start(settings: Settings) -> list[Path]:
    """:func:`clean_tmp` now, and once more ``tmp_grace_s`` later for the files that were too recent
    at start (a restart right after a kill), if they have not been touched since."""
    removed, young = clean_tmp(settings)
    if young:
        names = {p.name for p in young}
        timer = threading.Timer(settings.tmp_grace_s + 1.0, clean_tmp, args=(settings,), kwargs={"only": names})
        timer.daemon = True
        timer.start()
    return removed


def prepare(settings: Settings, demo: bool = True) -> list[str]:
    """The prestart order: wait for the DB, ``alembic upgrade head``, then seed the cases; partial
    uploads of an earlier process are removed first."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    clean_tmp_at_start(settings)
    wait_for_database(settings.database_url)
    migrate(settings.database_url)
    cases = register_cases(settings)
    if not cases and demo:
        build_demo(settings)
        cases = register_cases(settings)
    log.info("%d case(s) registered", len(cases))
    return cases


def serve_command(args) -> int:
    """``physreg serve``: migrate, register cases (or build the demo), run uvicorn; returns the exit code."""
    import uvicorn

    from .app import create_app

    settings = Settings()
    prepare(settings, demo=not getattr(args, "no_demo", False))
    app = create_app(settings)
    log.info("serving on http://%s:%s (docs at /docs)", args.host, args.port)
    from .http_limits import LimitedHttpToolsProtocol  # 431 for oversized request heads, before parsing
    from .observability import json_logs_enabled

    # JSON logs: uvicorn's loggers propagate to the root handler instead of using their own format
    uvicorn.run(app, host=args.host, port=args.port, log_level="info", access_log=settings.access_log,
                http=LimitedHttpToolsProtocol, **({"log_config": None} if json_logs_enabled() else {}))
    return 0
