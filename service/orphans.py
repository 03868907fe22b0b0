"""Leftovers of interrupted uploads: temp files under ``uploads/.tmp`` and stored files no row points at.

:func:`clean_tmp` runs at service start; :func:`find_orphans` / :func:`remove_orphans` back the
``physreg admin orphans`` command. Both are re-exported by :mod:`service.storage`.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

TMP_DIR = ".tmp"
TMP_GRACE_S = 60.0


def clean_tmp(uploads_dir: Path, older_than_s: float = TMP_GRACE_S) -> int:
    """Remove temp files of interrupted uploads under ``uploads_dir/.tmp``; returns how many.

    Run at service start. Only files not written for ``older_than_s`` go: another API process
    sharing the data dir may be receiving an upload right now (its file's mtime moves with every
    chunk); a file left by a killed upload is older than that by the time anyone restarts."""
    tmp = Path(uploads_dir) / TMP_DIR
    if not tmp.is_dir():
        return 0
    now, n = time.time(), 0
    for p in tmp.iterdir():
        try:
            if p.is_file() and not p.is_symlink() and now - p.stat().st_mtime >= older_than_s:
                p.unlink()
                n += 1
        except OSError as exc:
            log.warning("could not remove a leftover upload temp file: %s", exc)
    if n:
        log.info("removed %d leftover upload temp file(s)", n)
    return n


@dataclass
class Orphans:
    """Files under uploads/ that no submission row points at, and temp files of interrupted uploads."""
    stored: list[Path]
    tmp: list[Path]
    nbytes: int = 0  # their total size when found


def find_orphans(settings, min_age_s: float = 3600.0) -> Orphans:
    """Orphans older than ``min_age_s`` (younger files may belong to an upload being committed right now).

    Paths are absolute; the database is read through ``settings.database_url``."""
    from sqlalchemy import select

    from .db import make_engine, make_session_factory
    from .models import Submission

    root = Path(settings.data_dir)
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as s:
            known = {os.path.normpath(p) for p in s.scalars(select(Submission.file_path))}
    finally:
        engine.dispose()
    now, stored, tmp = time.time(), [], []
    uploads = Path(settings.uploads_dir)
    if uploads.is_dir():
        for p in uploads.rglob("*"):
            if not p.is_file() or now - p.stat().st_mtime < min_age_s:
                continue
            if p.parent.name == TMP_DIR and p.parent.parent == uploads:
                tmp.append(p)
            elif os.path.normpath(p.relative_to(root).as_posix()) not in known:
                stored.append(p)
    size = 0
    for p in stored + tmp:
        try:
            size += p.stat().st_size
        except FileNotFoundError:
            pass
    return Orphans(sorted(stored), sorted(tmp), size)


def remove_orphans(settings, min_age_s: float = 3600.0) -> Orphans:
    """Delete what :func:`find_orphans` reports; returns what was removed."""
    found = find_orphans(settings, min_age_s)
    for p in found.stored + found.tmp:
        try:
            p.unlink()
        except FileNotFoundError:
            pass
    return found
