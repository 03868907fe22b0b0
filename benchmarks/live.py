"""Live processes on loopback for benchmarks and tests: ``physreg serve`` / ``physreg worker`` in
their own sessions, their process trees, and the participant's HTTP calls that drive them.

One home for what benchmarks/service_perf.py, faultkit.py, ci_reference.py and tests/service/procs.py
each used to carry a copy of. Tests may import it; it imports nothing from tests/ or service/: it
speaks to the service through its command line and its HTTP API only, like any participant.
"""
from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import IO

import httpx
import numpy as np

from benchmarks.client import FINAL

REPO = Path(__file__).resolve().parent.parent


def physreg_cmd() -> list[str]:
    """The ``physreg`` command of this interpreter's environment, as an argv prefix."""
    exe = Path(sys.executable).parent / "physreg"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "physreg"]


def run_physreg(env: dict, *args: str, **kw) -> subprocess.CompletedProcess:
    """``physreg ARGS`` in the repository with ``env`` added to this process's environment; output captured."""
    return subprocess.run([*physreg_cmd(), *args], cwd=REPO, env={**os.environ, **env}, capture_output=True,
                          text=True, **kw)


def cli(env: dict, *args: str) -> str:
    """Stdout of ``physreg ARGS`` (stripped); raises CalledProcessError when it fails."""
    return run_physreg(env, *args, check=True).stdout.strip()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_members(sid: int) -> list[int]:
    """Pids of the live (non-zombie) processes whose session id is ``sid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                rest = (d / "stat").read_bytes().rsplit(b")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(rest[3]) == sid and rest[0] not in (b"Z", b"X"):  # fields 3 (state) and 6 (session)
                out.append(int(d.name))
    return out


class Proc:
    """A ``physreg`` subcommand in a new session (its pid is the session id), logging to a file."""

    def __init__(self, args: list[str], env: dict, log_path: Path):
        self.args, self.env, self.log_path = args, env, log_path
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Proc":
        """Launch the process (returns at once)."""
        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen([*physreg_cmd(), *self.args], cwd=REPO, env={**os.environ, **self.env},
                                         stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        return self

    @property
    def pid(self) -> int:
        """Pid of the process, which is also its session id."""
        return self.proc.pid

    def kill(self) -> None:
        """SIGKILL the process alone; its children must die by themselves."""
        os.kill(self.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        """SIGTERM the whole session, then SIGKILL what is left."""
        if self.proc is None:
            return
        for sig, wait_s in ((signal.SIGTERM, 20.0), (signal.SIGKILL, 10.0)):
            try:
                os.killpg(self.pid, sig)
            except ProcessLookupError:
                return
            t_end = time.monotonic() + wait_s
            while time.monotonic() < t_end and session_members(self.pid):
                time.sleep(0.1)
            if not session_members(self.pid):
                break
        self.proc.wait()

    def log_text(self, n: int = 3000) -> str:
        """The last ``n`` characters of the process's log."""
        return self.log_path.read_text(errors="replace")[-n:]

    def __enter__(self) -> "Proc":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class Server(Proc):
    """``physreg serve --no-demo`` on a free loopback port; ``start`` returns once /healthz answers 200."""

    def __init__(self, env: dict, log_path: Path, timeout_s: float = 120.0):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.timeout_s = timeout_s
        super().__init__(["serve", "--host", "127.0.0.1", "--port", str(self.port), "--no-demo"], env, log_path)

    def start(self, timeout_s: float | None = None) -> "Server":
        """Launch and wait for /healthz; RuntimeError (with the log's tail) if it exits or times out."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        super().start()
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.log_text()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready in {timeout_s:.0f} s:\n{self.log_text()}")


def children_matching(pid: int, word: str) -> list[int]:
    """Pids of the descendants of ``pid`` whose command line contains ``word``."""
    import psutil

    out = []
    for c in psutil.Process(pid).children(recursive=True):
        try:
            if word in " ".join(c.cmdline()):
                out.append(c.pid)
        except psutil.Error:
            continue
    return out


def tree_rss_mb(pid: int) -> float:
    """RSS of a process and all its descendants, MB."""
    import psutil

    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.Error:
        return 0.0
    total = 0
    for q in procs:
        try:
            total += q.memory_info().rss
        except psutil.Error:
            continue
    return total / 2**20


class RssOverTime:
    """(seconds since start, MB) of a process tree, sampled every ``interval_s`` in a thread."""

    def __init__(self, pid: int, interval_s: float = 1.0):
        self.pid, self.interval_s, self.samples = pid, interval_s, []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        while True:
            self.samples.append((round(time.monotonic() - t0, 1), round(tree_rss_mb(self.pid), 1)))
            if self._stop.wait(self.interval_s):
                return

    def __enter__(self) -> "RssOverTime":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()


class RssSampler:
    """Peak RSS of a process, sampled in a thread."""

    def __init__(self, pid: int, interval_s: float = 0.002):
        import psutil

        self.proc, self.interval_s = psutil.Process(pid), interval_s
        self.peak = self.base = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.interval_s)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)


def npy_bytes(field: np.ndarray) -> bytes:
    """The ``.npy`` file of an array, in memory."""
    buf = io.BytesIO()
    np.save(buf, field)
    return buf.getvalue()


def upload(client: httpx.Client, url: str, token: str, case_id: str, data: bytes | IO[bytes], method: str,
           filename: str = "field.npy", **form: str) -> httpx.Response:
    """POST a field file (bytes or an open binary file) as ``method``; extra form fields in ``form``."""
    return client.post(f"{url}/api/v1/cases/{case_id}/submissions", headers={"Authorization": f"Bearer {token}"},
                       files={"field": (filename, data, "application/octet-stream")},
                       data={"method": method, **form})


def status(client: httpx.Client, url: str, sid: int) -> dict:
    """The API's JSON of submission ``sid``."""
    return client.get(f"{url}/api/v1/submissions/{sid}").json()


def wait_final(url: str, ids, timeout_s: float = 300.0, interval_s: float = 0.3) -> dict[int, dict]:
    """Final (scored/failed) status of each id, or its last status when the time ran out."""
    last: dict[int, dict] = {}
    pending = set(ids)
    t_end = time.monotonic() + timeout_s
    with httpx.Client(timeout=30) as c:
        while pending and time.monotonic() < t_end:
            for sid in sorted(pending):
                try:
                    last[sid] = status(c, url, sid)
                except httpx.HTTPError:
                    continue
                if last[sid].get("status") in FINAL:
                    pending.discard(sid)
            if pending:
                time.sleep(interval_s)
    return last


def wait_scored(client: httpx.Client, url: str, ids: list[int], timeout_s: float = 600) -> dict[int, dict]:
    """Final status of every id (scored in id order); RuntimeError when not all finish in ``timeout_s``.

    Polls gently (1 s): an embedded worker shares the server process, and its GIL, with these GETs.
    """
    done: dict[int, dict] = {}
    t_end = time.monotonic() + timeout_s
    while len(done) < len(ids) and time.monotonic() < t_end:
        for sid in ids:
            if sid in done:
                continue
            s = status(client, url, sid)
            if s["status"] not in FINAL:
                break  # scored in id order: the rest are not done either
            done[sid] = s
        time.sleep(1.0)
    if len(done) < len(ids):
        raise RuntimeError(f"only {len(done)} of {len(ids)} submissions finished in {timeout_s:.0f} s")
    return done


def scoring_time_s(sub: dict) -> float:
    """Scoring time (s) of a submission as the API reports it: ``finished_at - started_at``."""
    return (datetime.fromisoformat(sub["finished_at"]) - datetime.fromisoformat(sub["started_at"])).total_seconds()
