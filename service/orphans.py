"""Leftovers of interrupted uploads: temp files under ``uploads/.tmp`` and stored files no row points at.

:func:`clean_tmp` runs at service start; :func:`find_orphans` / :func:`remove_orphans` back the
``physreg admin orphans`` command. Both are re-exported by :mod:`service.storage`.
"""
from __future__ import annotations

import fcntl
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

TMP_DIR = ".tmp"


def lock_in_use(path: Path) -> int:
    """Open ``path`` and take an exclusive flock on it; returns the descriptor (close it to release).

    The receiving process holds this on its temp file until commit or discard; the lock goes with
    the process if it is killed. Raises BlockingIOError when another descriptor holds it."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise
    return fd


def in_use(p: Path) -> bool:
    """True while a live receiver holds the temp file's lock."""
    try:
        os.close(lock_in_use(p))
    except BlockingIOError:
        return True
    return False


def _remove_if_unused(p: Path) -> bool:
    try:
        fd = lock_in_use(p)
    except BlockingIOError:
        return False  # an upload in flight, in this or another process
    try:
        p.unlink()
    finally:
        os.close(fd)
    return True


def clean_tmp(uploads_dir: Path, older_than_s: float = 0.0) -> list[Path]:
    """Remove temp files of interrupted uploads under ``uploads_dir/.tmp``; returns the removed paths.

    Run at service start. A file whose receiver is alive holds a lock and is left alone, so this
    is safe while other API processes share the data dir; ``older_than_s`` adds an age condition
    (``PHYSREG_TMP_GRACE_S`` at ``physreg serve``'s start, for receivers on other hosts of a shared dir)."""
    tmp = Path(uploads_dir) / TMP_DIR
    if not tmp.is_dir():
        return []
    now, removed = time.time(), []
    for p in sorted(tmp.iterdir()):
        try:
            if p.is_file() and not p.is_symlink() and now - p.stat().st_mtime >= older_than_s \
                    and _remove_if_unused(p):
                removed.append(p)
        except OSError as exc:
            log.warning("could not remove a leftover upload temp file: %s", exc)
    if removed:
        log.info("removed %d leftover upload temp file(s)", len(removed))
    return removed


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
                if not in_use(p):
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
    removed = []
    for p in found.stored + found.tmp:
        try:
            if p in found.stored:
                p.unlink()
                removed.append(p)
            elif _remove_if_unused(p):
                removed.append(p)
        except FileNotFoundError:
            pass
    return Orphans([p for p in found.stored if p in removed], [p for p in found.tmp if p in removed], found.nbytes)
