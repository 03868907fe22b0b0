"""Leftovers of interrupted uploads: temp files under ``uploads/.tmp`` and stored files no row points at.

Stored uploads are found and deleted through the data store (:mod:`service.blobs`); the temp files
are the receiver's local spool, guarded by flocks, and stay plain files.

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


def remove_if_unused(p: Path) -> bool:
    """Delete ``p`` unless a live receiver holds its lock; True if it was deleted."""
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
                    and remove_if_unused(p):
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

    Read through the data store (service.blobs); paths are absolute local ones; the database is
    read through ``settings.database_url``."""
    from sqlalchemy import select

    from .blobs import UPLOADS, data_store
    from .db import make_engine, make_session_factory
    from .models import Submission

    store = data_store(settings)
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as s:
            known = {os.path.normpath(p) for p in s.scalars(select(Submission.file_path))}
    finally:
        engine.dispose()
    now_ns, stored, tmp, size = time.time_ns(), [], [], 0
    tmp_prefix = f"{UPLOADS}/{TMP_DIR}/"
    for blob in store.list(UPLOADS + "/"):
        if now_ns - blob.mtime_ns < min_age_s * 1e9:
            continue
        p = store.local_path(blob.key)
        if blob.key.startswith(tmp_prefix) and "/" not in blob.key[len(tmp_prefix):]:
            if not in_use(p):
                tmp.append(p)
                size += blob.size
        elif os.path.normpath(blob.key) not in known:
            stored.append(p)
            size += blob.size
    return Orphans(sorted(stored), sorted(tmp), size)


def remove_orphans(settings, min_age_s: float = 3600.0) -> Orphans:
    """Delete what :func:`find_orphans` reports (stored files through the data store; temp files only
    when no receiver holds their lock); returns what was removed."""
    from .blobs import data_store

    store = data_store(settings)
    found = find_orphans(settings, min_age_s)
    stored = [p for p in found.stored if store.delete(store.key_of(p))]
    tmp = []
    for p in found.tmp:
        try:
            if remove_if_unused(p):
                tmp.append(p)
        except FileNotFoundError:
            pass
    return Orphans(stored, tmp, found.nbytes)
