"""``physreg serve``: migrate, register the bundles on disk (or build the demo suite), then run uvicorn."""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from .config import Settings
from .db import make_engine, migrate
from .registry import register_cases

log = logging.getLogger(__name__)


def wait_for_database(url: str, timeout_s: float = 30.0) -> None:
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
    try:
        from solver.suites import build_suite_command
    except ImportError as exc:
        raise SystemExit(f"no case under {settings.cases_dir} and the demo suite builder (solver.suites) is not "
                         f"available ({exc}); run `physreg build-suite NAME`, `physreg admin import PATH`, "
                         "or start with --no-demo") from exc
    log.info("no case registered: building the demo suite %s into %s", settings.demo_suite, settings.cases_dir)
    rc = build_suite_command(argparse.Namespace(name=settings.demo_suite, out=str(settings.cases_dir), force=False,
                                                json=False, verbose=False))
    if rc:
        raise SystemExit(f"building the demo suite failed (exit {rc})")


def clean_tmp(settings: Settings) -> list[Path]:
    """Partial uploads of a killed server: unlocked temp files not modified for ``tmp_grace_s``."""
    from .storage import clean_tmp as clean_upload_tmp

    return clean_upload_tmp(settings.uploads_dir, settings.tmp_grace_s)


def prepare(settings: Settings, demo: bool = True) -> list[str]:
    """The prestart order: wait for the DB, ``alembic upgrade head``, then seed the cases; partial
    uploads of an earlier process are removed first."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    clean_tmp(settings)
    wait_for_database(settings.database_url)
    migrate(settings.database_url)
    cases = register_cases(settings)
    if not cases and demo:
        build_demo(settings)
        cases = register_cases(settings)
    log.info("%d case(s) registered", len(cases))
    return cases


def serve_command(args) -> int:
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
