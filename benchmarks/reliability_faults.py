"""Fault scenarios of the reliability benchmark. Each injects real faults (SIGKILLs of real
processes, a broker address where nothing listens, a backlog over its limit) into a fresh lab and
counts: injected, survived (the service answered and recovered by itself), lost (accepted
submissions that never got scored).

An upload counts as accepted when the client got its 202; uploads cut off by a kill got no answer
and are counted apart (the client knows to resend them).
"""
from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from .faultkit import Proc, Server, children_matching, cli, npy_bytes, session_members, status, upload, wait_final

REDIS_URL = "redis://127.0.0.1:6379/0"
DOWN_BROKER = "redis://127.0.0.1:1/0"  # loopback, nothing listens
_field_lock = threading.Lock()


@dataclass
class Lab:
    """A data dir with the case bundle, its own SQLite database and a team."""
    root: Path
    bundle: Path
    case_id: str
    inverse: np.ndarray
    env: dict = field(default_factory=dict)
    token: str = ""
    n: int = 0

    @classmethod
    def make(cls, parent: Path, bundle: Path, case_id: str, suite: str, inverse: np.ndarray, **env) -> "Lab":
        root = parent / f"lab-{uuid.uuid4().hex[:8]}"
        data = root / "data"
        (data / "cases" / suite).mkdir(parents=True)
        shutil.copyfile(bundle, data / "cases" / suite / bundle.name)
        lab = cls(root, bundle, case_id, inverse)
        lab.env = {"PHYSREG_DATA_DIR": str(data), "PHYSREG_DATABASE_URL": f"sqlite:///{data / 'physreg.db'}",
                   "PHYSREG_BROKER_URL": "", "PHYSREG_SUBMISSIONS_PER_DAY": "0",
                   "PHYSREG_TEAM_SUBMISSIONS_PER_DAY": "0", "PHYSREG_ACCESS_LOG": "0", **env}
        lab.token = cli(lab.env, "admin", "create-team", "faults").splitlines()[-1]
        return lab

    @property
    def data(self) -> Path:
        return Path(self.env["PHYSREG_DATA_DIR"])

    def field(self) -> bytes:
        """The exact inverse with a distinct tiny offset: never a duplicate of an earlier upload."""
        with _field_lock:
            self.n += 1
            n = self.n
        return npy_bytes(self.inverse + np.float32(1e-5 * n))

    def server(self, name: str, **env) -> Server:
        return Server({**self.env, **env}, self.root / f"{name}.log")


def _result(name: str, what: str, injected: int, survived: int, accepted: list[int], final: dict, **extra) -> dict:
    lost = [i for i in accepted if final.get(i, {}).get("status") != "scored"]
    attempts = [final[i].get("attempts", 0) for i in accepted if i in final]
    return {"name": name, "what": what, "injected": injected, "survived": survived, "accepted": len(accepted),
            "lost": len(lost), "lost_ids": lost[:20], "max_attempts_seen": max(attempts, default=0), **extra}


def _burst(lab: Lab, url: str, n: int, prefix: str) -> list[int]:
    with httpx.Client(timeout=60) as c:
        return [upload(c, url, lab.token, lab.case_id, lab.field(), f"{prefix}-{k}").json()["id"] for k in range(n)]


def _wait_scoring(url: str, ids: list[int], timeout_s: float = 10.0) -> int | None:
    """An id seen in 'scoring' (polled every 10 ms), or None."""
    t_end = time.monotonic() + timeout_s
    with httpx.Client(timeout=10) as c:
        while time.monotonic() < t_end:
            for sid in ids:
                st = status(c, url, sid)["status"]
                if st == "scoring":
                    return sid
            if all(status(c, url, sid)["status"] in ("scored", "failed") for sid in ids):
                return None
            time.sleep(0.01)
    return None


def _until(url: str, sid: int, pred, timeout_s: float = 60.0) -> float:
    """Monotonic time at which submission ``sid``'s status first satisfies ``pred`` (polled every 20 ms)."""
    t_end = time.monotonic() + timeout_s
    with httpx.Client(timeout=10) as c:
        while time.monotonic() < t_end:
            if pred(status(c, url, sid)):
                break
            time.sleep(0.02)
    return time.monotonic()


def _healthy(url: str, timeout_s: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return False


def scoring_child_kills(lab: Lab, rounds: int) -> dict:
    """SIGKILL the embedded scoring child while it scores (found in 'scoring' over the API)."""
    server = lab.server("child").start()
    accepted, mid, retake, reclaim, survived = [], 0, [], [], 0
    try:
        for r in range(rounds):
            ids = _burst(lab, server.url, 3, f"child{r}")
            accepted += ids
            sid = _wait_scoring(server.url, ids)
            kids = children_matching(server.pid, "spawn_main")
            if not kids:
                continue
            os.kill(kids[0], signal.SIGKILL)
            t_kill = time.monotonic()
            mid += sid is not None
            if sid is not None:
                reclaim.append(_until(server.url, sid, lambda st: st["attempts"] >= 2 and st["status"] != "queued")
                               - t_kill)
                final = wait_final(server.url, [sid], timeout_s=120, interval_s=0.05)
                if final.get(sid, {}).get("status") == "scored":
                    retake.append(time.monotonic() - t_kill)
            survived += _healthy(server.url)
        final = wait_final(server.url, accepted)
    finally:
        server.stop()
    return _result("scoring child SIGKILL", "kill -9 of the embedded scoring process while it scores", rounds,
                   survived, accepted, final, mid_score=mid,
                   kill_to_claimed_again_s=[round(t, 2) for t in reclaim],
                   kill_to_scored_s=[round(t, 2) for t in retake])


def api_kills(lab: Lab, rounds: int, uploaders: int = 3) -> dict:
    """SIGKILL the API (alone) under a stream of uploads and scoring; check it leaves no process
    behind, restart it, and count what the restarts recover."""
    accepted, cut, orphans, survived, ids_lock = [], 0, 0, 0, threading.Lock()
    grace = 3.0
    for r in range(rounds):
        server = lab.server(f"api{r}", PHYSREG_TMP_GRACE_S=str(grace)).start()
        stop = threading.Event()

        def uploader(k: int) -> None:
            nonlocal cut
            with httpx.Client(timeout=30) as c:
                while not stop.is_set():
                    try:
                        resp = upload(c, server.url, lab.token, lab.case_id, lab.field(), f"api{r}-{k}")
                    except httpx.HTTPError:
                        with ids_lock:
                            cut += 1
                        return
                    if resp.status_code == 202:
                        with ids_lock:
                            accepted.append(resp.json()["id"])

        threads = [threading.Thread(target=uploader, args=(k,)) for k in range(uploaders)]
        for t in threads:
            t.start()
        time.sleep(1.5 + random.random())
        server.kill()
        stop.set()
        for t in threads:
            t.join()
        t_end = time.monotonic() + 10
        while session_members(server.pid) and time.monotonic() < t_end:
            time.sleep(0.1)
        left = session_members(server.pid)
        orphans += len(left)
        server.stop()  # removes any leftover, so the next round starts clean
        survived += not left
    tmp = lab.data / "uploads" / ".tmp"
    tmp_before = len(list(tmp.glob("tmp-*")))
    server = lab.server("api-final", PHYSREG_TMP_GRACE_S=str(grace)).start()
    t_start = time.monotonic()
    try:
        final = wait_final(server.url, accepted)
        time.sleep(max(0.0, grace + 2.0 - (time.monotonic() - t_start)))
        tmp_left = len(list(tmp.glob("tmp-*")))
    finally:
        server.stop()
    return _result("API SIGKILL + restart", f"kill -9 of the API process under {uploaders} concurrent uploaders "
                   f"and scoring, then a restart (PHYSREG_TMP_GRACE_S={grace:g}; default 60)", rounds, survived,
                   accepted, final, cut_off_uploads=cut, processes_left_behind=orphans,
                   partial_files_before_restart=tmp_before, partial_files_after_restart_plus_grace=tmp_left)


def upload_kills(lab: Lab, rounds: int) -> dict:
    """SIGKILL the API while it receives an upload: the restart removes the partial temp file."""
    tmp = lab.data / "uploads" / ".tmp"
    accepted, survived, partial = [], 0, 0
    head = (b'--B\r\nContent-Disposition: form-data; name="method"\r\n\r\nm\r\n--B\r\nContent-Disposition: '
            b'form-data; name="field"; filename="f.npy"\r\nContent-Type: application/octet-stream\r\n\r\n')
    server = None
    for r in range(rounds):
        server = lab.server(f"upload{r}", PHYSREG_TMP_GRACE_S="0").start()
        if r:
            survived += not list(tmp.glob("tmp-*"))  # the previous round's partial file is gone
        accepted += _burst(lab, server.url, 1, f"upload{r}")
        with socket.create_connection(("127.0.0.1", server.port)) as sock:
            sock.sendall(b"POST /api/v1/cases/%s/submissions HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n"
                         b"Content-Type: multipart/form-data; boundary=B\r\nContent-Length: 3000000\r\n\r\n"
                         % (lab.case_id.encode(), lab.token.encode()) + head + b"\0" * 1_000_000)
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and not any(p.stat().st_size for p in tmp.glob("tmp-*")):
                time.sleep(0.02)
            partial += bool(list(tmp.glob("tmp-*")))
            server.kill()
        server.stop()
    server = lab.server("upload-final", PHYSREG_TMP_GRACE_S="0").start()
    try:
        survived += not list(tmp.glob("tmp-*"))
        final = wait_final(server.url, accepted)
    finally:
        server.stop()
    return _result("upload cut by API SIGKILL", "kill -9 of the API while it receives a 3 MB upload (1 MB sent)",
                   rounds, survived, accepted, final, partial_files_seen=partial)


def redis_available() -> bool:
    import redis

    try:
        return bool(redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping())
    except Exception:  # noqa: BLE001
        return False


def _celery_env(tag: str) -> dict:
    return {"PHYSREG_CELERY_QUEUE": tag, "PHYSREG_CELERY_KEY_PREFIX": tag + ":", "PHYSREG_SWEEP_INTERVAL_S": "1",
            "PHYSREG_REPUBLISH_AFTER_S": "2", "PHYSREG_CELERY_VISIBILITY_TIMEOUT_S": "30"}


def _worker(lab: Lab, name: str, tag: str) -> Proc:
    w = Proc(["worker"], {**lab.env, **_celery_env(tag), "PHYSREG_BROKER_URL": REDIS_URL},
             lab.root / f"{name}.log").start()
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and b" ready." not in w.log_path.read_bytes():
        time.sleep(0.1)
    return w


def _drop_keys(tag: str) -> None:
    import redis

    r = redis.Redis.from_url(REDIS_URL)
    for key in r.scan_iter(match=f"*{tag}*"):
        r.delete(key)


def broker_down(lab: Lab, uploads: int = 8) -> dict:
    """The API publishes to a broker address where nothing listens; a worker on the real Redis is up.
    Uploads must not wait for the broker, and the worker's sweep must get every one scored."""
    tag = f"physreg-rel-{uuid.uuid4().hex[:8]}"
    worker = _worker(lab, "bd-worker", tag)
    server = lab.server("bd-api", **_celery_env(tag), PHYSREG_BROKER_URL=DOWN_BROKER).start()
    health, stop = [], threading.Event()

    def poll() -> None:
        with httpx.Client(timeout=30) as c:
            while not stop.is_set():
                t = time.perf_counter()
                c.get(server.url + "/healthz")
                health.append(time.perf_counter() - t)
                time.sleep(0.02)

    def one(k: int):
        t = time.perf_counter()
        with httpx.Client(timeout=60) as c:
            r = upload(c, server.url, lab.token, lab.case_id, lab.field(), f"bd-{k}")
        return r.status_code, (r.json().get("id") if r.status_code == 202 else None), time.perf_counter() - t

    try:
        poller = threading.Thread(target=poll)
        poller.start()
        with ThreadPoolExecutor(uploads) as ex:
            res = list(ex.map(one, range(uploads)))
        stop.set()
        poller.join()
        accepted = [i for c, i, _ in res if c == 202]
        t0 = time.monotonic()
        final = wait_final(server.url, accepted, timeout_s=120)
        drain = time.monotonic() - t0
    finally:
        server.stop()
        worker.stop()
        _drop_keys(tag)
    return _result("broker down", f"{uploads} concurrent uploads to an API whose broker address has no listener "
                   "(a worker on the real Redis republishes by its sweep)", 1, int(len(accepted) == uploads),
                   accepted, final, upload_max_s=round(max(t for _, _, t in res), 2),
                   healthz_max_ms=round(1e3 * max(health), 1), healthz_samples=len(health),
                   accepted_to_all_scored_s=round(drain, 1))


def worker_kills(lab: Lab, rounds: int) -> dict:
    """SIGKILL the Celery worker while it scores; a new worker retakes the work."""
    tag = f"physreg-rel-{uuid.uuid4().hex[:8]}"
    server = lab.server("wk-api", **_celery_env(tag), PHYSREG_BROKER_URL=REDIS_URL).start()
    accepted, mid, survived = [], 0, 0
    worker = _worker(lab, "wk-0", tag)
    try:
        for r in range(rounds):
            ids = _burst(lab, server.url, 3, f"wk{r}")
            accepted += ids
            mid += _wait_scoring(server.url, ids) is not None
            os.killpg(worker.pid, signal.SIGKILL)
            worker.proc.wait()
            worker = _worker(lab, f"wk-{r + 1}", tag)
            survived += b" ready." in worker.log_path.read_bytes()
        final = wait_final(server.url, accepted, timeout_s=180)
    finally:
        worker.stop()
        server.stop()
        _drop_keys(tag)
    return _result("Celery worker SIGKILL", "kill -9 of the Celery worker while it scores, then a new worker",
                   rounds, survived, accepted, final, mid_score=mid)


def queue_full(lab: Lab, limit: int = 4, uploads: int = 8) -> dict:
    """More uploads than PHYSREG_MAX_QUEUED with no scorer running: the excess gets 429 with
    Retry-After and stores nothing; a scorer started afterwards scores every accepted one."""
    server = lab.server("qf", PHYSREG_MAX_QUEUED=str(limit), PHYSREG_EMBEDDED_WORKER="0").start()
    codes, retry_after, accepted = [], [], []
    try:
        with httpx.Client(timeout=60) as c:
            for k in range(uploads):
                r = upload(c, server.url, lab.token, lab.case_id, lab.field(), f"qf-{k}")
                codes.append(r.status_code)
                if r.status_code == 429:
                    retry_after.append(r.headers.get("Retry-After"))
                elif r.status_code == 202:
                    accepted.append(r.json()["id"])
    finally:
        server.stop()
    stored = [p for p in (lab.data / "uploads").rglob("*") if p.is_file() and ".tmp" not in p.parts]
    server = lab.server("qf-2").start()
    try:
        final = wait_final(server.url, accepted)
    finally:
        server.stop()
    return _result("backlog over its limit", f"{uploads} uploads against PHYSREG_MAX_QUEUED={limit} with no "
                   "scorer running, then a scorer", 1,
                   int(codes.count(429) == uploads - limit and len(stored) == len(accepted)),
                   accepted, final, refused_429=codes.count(429), retry_after=sorted(set(retry_after)),
                   files_stored=len(stored))
