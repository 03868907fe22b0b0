"""``physreg admin``: create-team (prints the token once), import bundles, release hidden suites,
orphans, dispatch (the outbox), rescore (after a metric change) and export (the leaderboard).

Admin commands leave the schema alone unless it is behind the migrations' head; then they
migrate and say so on stderr.
"""
from __future__ import annotations

import logging
import sys

from sqlalchemy import select
from sqlalchemy.engine import make_url

from . import crud
from .config import Settings
from .db import ensure_schema, make_engine, make_session_factory, writing
from .models import Team

log = logging.getLogger(__name__)


def database_label(url: str) -> str:
    """The database URL as a person can check it, password hidden."""
    return make_url(url).render_as_string(hide_password=True)


def admin_command(args, settings: Settings | None = None) -> int:
    """Run one ``physreg admin`` subcommand, after bringing a lagging schema up to date; returns the exit code."""
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    note = ensure_schema(settings.database_url)
    if note:
        print(f"physreg admin: {note}", file=sys.stderr)
    cmd = args.admin_command
    if cmd == "import":
        from .registry import register_cases

        done = register_cases(settings, args.paths)
        for cid in done:
            print(cid)
        if not done:
            print("no case bundle registered", file=sys.stderr)
            return 1
        return 0
    if cmd == "orphans":
        return _orphans(args, settings)
    if cmd in _COMMANDS:
        return _COMMANDS[cmd](args, settings)
    engine = make_engine(settings.database_url)
    try:
        with writing(make_session_factory(engine)()) as s:
            if cmd == "create-team":
                if s.scalar(select(Team).where(Team.name == args.name)) is not None:
                    print(f"team {args.name!r} already exists in {database_label(settings.database_url)}",
                          file=sys.stderr)
                    return 1
                _, token = crud.create_team(s, args.name)
                s.commit()
                print(f"created team {args.name} in database {database_label(settings.database_url)} "
                      f"(data dir {settings.data_dir}); run the server with the same PHYSREG_DATA_DIR / "
                      "PHYSREG_DATABASE_URL. This token is shown once:", file=sys.stderr)
                print(token)
                return 0
            if cmd == "release":
                suite = crud.get_suite(s, args.suite)
                if suite is None:
                    print(f"no suite named {args.suite!r}", file=sys.stderr)
                    return 1
                suite.released = not args.hide
                s.commit()
                print(f"suite {suite.name}: per-case scores {'released' if suite.released else 'hidden'}",
                      file=sys.stderr)
                return 0
    finally:
        engine.dispose()
    raise AssertionError(cmd)


def _orphans(args, settings: Settings) -> int:
    """Print the orphaned upload files (one path per line, relative to the data dir) and their total size."""
    from .storage import find_orphans, remove_orphans

    found = (remove_orphans if args.remove else find_orphans)(settings, min_age_s=args.min_age_s)
    for p in found.stored + found.tmp:
        print(p.relative_to(settings.data_dir))
    verb = "removed" if args.remove else "found (use --remove to delete)"
    print(f"{len(found.stored)} orphaned upload(s) and {len(found.tmp)} temp file(s), "
          f"{found.nbytes / 2**20:.1f} MiB, {verb}", file=sys.stderr)
    return 0


def _session(settings: Settings):
    engine = make_engine(settings.database_url)
    return engine, make_session_factory(engine)


def _dispatch_all(factory, limit: int) -> tuple[int, int, str]:
    """Publish every pending outbox entry now (backoff ignored); (sent, dropped, error of a failed publish)."""
    from .outbox import dispatch_pending
    from .tasks import enqueue_celery

    sent = dropped = 0
    while True:
        r = dispatch_pending(factory, enqueue_celery, limit=limit, respect_backoff=False)
        sent, dropped = sent + len(r.sent), dropped + len(r.dropped)
        if r.failed or r.handled < limit:
            return sent, dropped, r.error


def _dispatch(args, settings: Settings) -> int:
    """Publish the outbox's pending scoring tasks to the broker; exit 1 if the broker refused one."""
    from .outbox import depth

    engine, factory = _session(settings)
    try:
        if not settings.broker_url:
            print("no broker configured (PHYSREG_BROKER_URL is empty): the embedded worker scores queued "
                  "submissions itself; nothing to dispatch", file=sys.stderr)
            return 0
        sent, dropped, error = _dispatch_all(factory, args.limit)
        with factory() as s:
            left = depth(s)
    finally:
        engine.dispose()
    print(f"published {sent}, dropped {dropped} no longer queued, {left.pending} pending"
          + (f"; the broker refused: {error}" if error else ""), file=sys.stderr)
    return 1 if error else 0


def _rescore(args, settings: Settings) -> int:
    """Queue a method's submissions scored with an older metric version (old scores stay until replaced)."""
    from solver.scoring import METRIC_VERSION

    from .rescore import RescoreError, rescore_method

    engine, factory = _session(settings)
    try:
        with writing(factory()) as s:
            try:
                plan = rescore_method(s, args.method, settings, suite=args.suite)
            except RescoreError as exc:
                s.rollback()
                print(f"physreg admin rescore: {exc}", file=sys.stderr)
                return 1
            s.commit()
        print(f"method {plan.method} (id {plan.method_id}), metric version {METRIC_VERSION}: queued "
              f"{len(plan.queued)}, already current {len(plan.current)}, in flight {len(plan.in_flight)}, "
              f"failed (not rescored) {len(plan.failed)}", file=sys.stderr)
        for sid in plan.queued:
            print(sid)
        if plan.queued and settings.broker_url:
            sent, _, error = _dispatch_all(factory, 100)
            print(f"published {sent} to the broker" + (f"; the rest wait in the outbox ({error})" if error else ""),
                  file=sys.stderr)
        elif plan.queued:
            print("the embedded worker of `physreg serve` (or `physreg worker`) picks them up at its next sweep",
                  file=sys.stderr)
        return 0
    finally:
        engine.dispose()


def _export(args, settings: Settings) -> int:
    """Write the leaderboard of a suite as CSV or JSON to ``-o FILE`` or stdout."""
    from pathlib import Path

    from .exports import export_leaderboard
    from .leaderboard import LeaderboardError, Query

    engine, factory = _session(settings)
    try:
        with factory() as s:
            q = Query(suite=args.suite, region=args.region, metric=args.metric, stat=args.stat,
                      per_case=args.per_case)
            try:
                text = export_leaderboard(s, q, args.format)
            except LeaderboardError as exc:
                print(f"physreg admin export: {exc.message}" + (f" ({exc.hint})" if exc.hint else ""),
                      file=sys.stderr)
                return 1
    finally:
        engine.dispose()
    if args.output in (None, "-"):
        sys.stdout.write(text)
        return 0
    out = Path(args.output)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    print(f"wrote {out} ({len(text.encode())} bytes)", file=sys.stderr)
    return 0


_COMMANDS = {"dispatch": _dispatch, "rescore": _rescore, "export": _export}
