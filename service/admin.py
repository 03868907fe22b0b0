"""``physreg admin``: create-team (prints the token once), import bundles, release hidden suites.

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
