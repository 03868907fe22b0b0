"""Real server processes for fault tests: start ``physreg serve`` in its own session, find its
scoring child, SIGKILL it, and hold a scoring attempt open while a process is killed."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[2]


def physreg_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "physreg"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "physreg"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``physreg serve`` on a free loopback port, in a new session (its pid is the session id)."""

    def __init__(self, env: dict, log_path: Path):
        self.env, self.log_path, self.port = env, log_path, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> "Server":
        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen([*physreg_cmd(), "serve", "--host", "127.0.0.1", "--port", str(self.port),
                                          "--no-demo"], cwd=REPO, env={**os.environ, **self.env},
                                         stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.log()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready in {timeout_s} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def kill(self) -> None:
        """SIGKILL the server process alone (not its children)."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        if self.proc is None:
            return
        for sig, wait in ((signal.SIGTERM, 20), (signal.SIGKILL, 10)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                return
            try:
                self.proc.wait(wait)
                if not session_members(self.proc.pid):
                    return
            except subprocess.TimeoutExpired:
                continue

    def __enter__(self) -> "Server":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def session_members(sid: int) -> list[int]:
    """Pids of live (non-zombie) processes in session ``sid``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            rest = (d / "stat").read_bytes().rsplit(b")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(rest[3]) == sid and rest[0] not in (b"Z", b"X"):  # fields 3 (state) and 6 (session)
            out.append(int(d.name))
    return out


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


def upload(url: str, token: str, case_id: str, field: np.ndarray, method: str, timeout: float = 60.0):
    import io

    buf = io.BytesIO()
    np.save(buf, field)
    return httpx.post(f"{url}/api/v1/cases/{case_id}/submissions", headers={"Authorization": f"Bearer {token}"},
                      files={"field": ("field.npy", buf.getvalue(), "application/octet-stream")},
                      data={"method": method}, timeout=timeout)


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
