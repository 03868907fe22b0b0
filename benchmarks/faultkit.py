"""Processes and HTTP for the reliability benchmark: ``physreg serve`` / ``physreg worker`` in their
own sessions on loopback, SIGKILLs, RSS over time, and waiting for submissions over the API."""
from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent


def physreg_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "physreg"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]


def cli(env: dict, *args: str) -> str:
    out = subprocess.run([*physreg_cmd(), *args], cwd=REPO, env={**os.environ, **env}, capture_output=True,
                         text=True, check=True)
    return out.stdout.strip()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_members(sid: int) -> list[int]:
    """Live (non-zombie) processes whose session id is ``sid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                rest = (d / "stat").read_bytes().rsplit(b")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(rest[3]) == sid and rest[0] not in (b"Z", b"X"):
                out.append(int(d.name))
    return out


class Proc:
    """A ``physreg`` subcommand in a new session (its pid is the session id), logging to a file."""

    def __init__(self, args: list[str], env: dict, log_path: Path):
        self.args, self.env, self.log_path = args, env, log_path
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Proc":
        with open(self.log_path, "ab") as logf:
            self.proc = subprocess.Popen([*physreg_cmd(), *self.args], cwd=REPO, env={**os.environ, **self.env},
                                         stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        return self

    @property
    def pid(self) -> int:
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
        return self.log_path.read_text(errors="replace")[-n:]


class Server(Proc):
    def __init__(self, env: dict, log_path: Path):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        super().__init__(["serve", "--host", "127.0.0.1", "--port", str(self.port), "--no-demo"], env, log_path)

    def start(self, timeout_s: float = 120.0) -> "Server":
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


def npy_bytes(field: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, field)
    return buf.getvalue()


def upload(client: httpx.Client, url: str, token: str, case_id: str, data: bytes, method: str) -> httpx.Response:
    return client.post(f"{url}/api/v1/cases/{case_id}/submissions", headers={"Authorization": f"Bearer {token}"},
                       files={"field": ("field.npy", data, "application/octet-stream")}, data={"method": method})


def status(client: httpx.Client, url: str, sid: int) -> dict:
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
                if last[sid].get("status") in ("scored", "failed"):
                    pending.discard(sid)
            if pending:
                time.sleep(interval_s)
    return last
