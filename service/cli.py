"""The service's ``physreg`` sub-commands: ``serve``, ``worker`` and ``admin`` (plug-in, see physreg.cli)."""
from __future__ import annotations

import logging


def _setup_logging() -> None:
    from .observability import configure_logging

    configure_logging()  # request and submission ids on every line; JSON with PHYSREG_LOG_JSON=1
    logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)  # one line per plugin otherwise


def _serve(args) -> int:
    from .server import serve_command

    _setup_logging()
    return serve_command(args)


def _worker(args) -> int:
    from .worker import worker_command

    _setup_logging()
    return worker_command(args)


def _admin(args) -> int:
    from .admin import admin_command

    _setup_logging()
    return admin_command(args)


def register(sub) -> None:
    """Add the service's sub-commands to the argparse sub-parsers action ``sub``."""
    s = sub.add_parser("serve", help="API plus embedded worker")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--no-demo", action="store_true", help="do not build the demo suite when no case exists")
    s.set_defaults(func=_serve)

    s = sub.add_parser("worker", help="standalone scoring worker (Celery when PHYSREG_BROKER_URL is set)")
    s.add_argument("--concurrency", type=int, default=None,
                   help="Celery worker processes (default $PHYSREG_CELERY_CONCURRENCY or 1, the solo pool)")
    s.set_defaults(func=_worker)

    s = sub.add_parser("admin", help="administration (create-team, import, release, orphans, dispatch, "
                                      "rescore, export)")
    asub = s.add_subparsers(dest="admin_command", required=True)
    a = asub.add_parser("create-team", help="create a team and print its API token once")
    a.add_argument("name")
    a = asub.add_parser("import", help="register case bundles (files or folders)")
    a.add_argument("paths", nargs="+")
    a = asub.add_parser("release", help="release (or hide) per-case scores of a hidden suite")
    a.add_argument("suite")
    a.add_argument("--hide", action="store_true")
    a = asub.add_parser("orphans", help="report (or remove) upload files no submission points at, and "
                                        "temp files of interrupted uploads")
    a.add_argument("--remove", action="store_true", help="delete them (default: only report)")
    a.add_argument("--min-age-s", type=float, default=3600.0, help="only files older than this")
    a = asub.add_parser("dispatch", help="publish the scoring tasks waiting in the outbox (broker mode) now")
    a.add_argument("--limit", type=int, default=100, help="entries per pass")
    a = asub.add_parser("rescore", help="re-score a method's submissions scored with an older metric version "
                                        "(old scores stay until the new ones land)")
    a.add_argument("--method", required=True, help="method id, TEAM/NAME, or a name only one team uses")
    a.add_argument("--suite", default=None, help="only this suite's submissions")
    a = asub.add_parser("export", help="write a suite's leaderboard as CSV or JSON (as the API serves it)")
    a.add_argument("--suite", required=True)
    a.add_argument("--format", choices=("csv", "json"), default="csv")
    a.add_argument("-o", "--output", default=None, help="file to write (default: stdout)")
    a.add_argument("--region", default="domain")
    a.add_argument("--metric", default="eps_abs")
    a.add_argument("--stat", choices=("mean", "std", "median", "p95", "max"), default="mean")
    a.add_argument("--per-case", action="store_true", help="per-case values too (JSON; public or released suites)")
    s.set_defaults(func=_admin)
