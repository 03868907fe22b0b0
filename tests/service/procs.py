"""Real server processes for fault tests: start ``physreg serve`` in its own session, find its
scoring child, SIGKILL it, and hold a scoring attempt open while a process is killed.

The process helpers are :mod:`benchmarks.live`'s (re-exported here); this module adds the fault-test
only ones: the scoring child, and database locks that hold an attempt in ``scoring``."""
from __future__ import annotations

import time
from contextlib import contextmanager

import httpx
import numpy as np

from benchmarks import live
from benchmarks.live import Server, free_port, physreg_cmd, session_members

__all__ = ["Server", "free_port", "physreg_cmd", "scores_locked", "scoring_child", "session_members",
           "sqlite_write_locked", "upload"]


def upload(url: str, token: str, case_id: str, field: np.ndarray, method: str, timeout: float = 60.0):
    """POST ``field`` (an array, sent as .npy) as ``method`` in a client of its own; the httpx Response."""
    with httpx.Client(timeout=timeout) as client:
        return live.upload(client, url, token, case_id, live.npy_bytes(field), method)


def scoring_child(server_pid: int, timeout_s: float = 30.0) -> int:
    """Pid of the embedded worker's spawned scoring process."""
    import psutil

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for c in psutil.Process(server_pid).children():
            try:
                if "spawn_main" in " ".join(c.cmdline()):
                    return c.pid
            except psutil.Error:
                continue
        time.sleep(0.05)
    raise AssertionError("no scoring child process")


@contextmanager
def scores_locked(db_url: str):
    """PostgreSQL: hold an EXCLUSIVE lock on ``scores`` so that a scorer claims (its heartbeat runs)
    but cannot write its scores: the attempt stays in ``scoring`` until the lock is released."""
    import psycopg

    dsn = db_url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(dsn) as conn:
        conn.execute("LOCK TABLE scores IN EXCLUSIVE MODE")
        try:
            yield
        finally:
            conn.rollback()


@contextmanager
def sqlite_write_locked(db_path: str, sid: int, timeout_s: float = 30.0):
    """SQLite: wait until submission ``sid`` is claimed, then take the database's write lock so the
    scorer cannot finish. Yields True if the attempt was caught in ``scoring``."""
    import sqlite3

    conn = sqlite3.connect(db_path, isolation_level=None, timeout=30)
    try:
        t_end = time.monotonic() + timeout_s
        status = None
        while time.monotonic() < t_end:
            status = conn.execute("SELECT status FROM submissions WHERE id=?", (sid,)).fetchone()
            if status and status[0] != "queued":
                break
            time.sleep(0.002)
        conn.execute("BEGIN IMMEDIATE")
        caught = conn.execute("SELECT status FROM submissions WHERE id=?", (sid,)).fetchone()[0] == "scoring"
        try:
            yield caught
        finally:
            conn.execute("ROLLBACK")
    finally:
        conn.close()
