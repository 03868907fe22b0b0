"""Fault scenarios of the reliability benchmark. Each injects real faults (SIGKILLs of real
processes, a broker address where nothing listens, a backlog over its limit) into a fresh lab and
counts: injected, survived (the service answered and recovered by itself), lost (accepted
submissions that never got scored).

An upload counts as accepted when the client got its 202; uploads cut off by a kill got no answer
and are counted apart (the client knows to resend them).

The lab and its polling helpers are in reliability_lab.py, the broker faults in reliability_broker.py.
"""
from __future__ import annotations

import os
import random
import signal
import socket
import threading
import time

import httpx

from .client import SCORED
from .live import children_matching, session_members, upload, wait_final
from .reliability_broker import DOWN_BROKER, REDIS_URL, broker_down, redis_available, worker_kills
from .reliability_lab import Lab, burst, healthy, result, until, wait_scoring

# The broker scenarios live in reliability_broker.py; re-exported so reliability.py runs every scenario from here.
__all__ = ["DOWN_BROKER", "REDIS_URL", "Lab", "api_kills", "broker_down", "queue_full", "redis_available",
           "scoring_child_kills", "upload_kills", "worker_kills"]

def scoring_child_kills(lab: Lab, rounds: int) -> dict:
    """SIGKILL the embedded scoring child while it scores (found in 'scoring' over the API)."""
    server = lab.server("child").start()
    accepted, mid, retake, reclaim, survived = [], 0, [], [], 0
    try:
        for r in range(rounds):
            ids = burst(lab, server.url, 3, f"child{r}")
            accepted += ids
            sid = wait_scoring(server.url, ids)
            kids = children_matching(server.pid, "spawn_main")
            if not kids:
                continue
            os.kill(kids[0], signal.SIGKILL)
            t_kill = time.monotonic()
            mid += sid is not None
            if sid is not None:
                reclaim.append(until(server.url, sid, lambda st: st["attempts"] >= 2 and st["status"] != "queued")
                               - t_kill)
                final = wait_final(server.url, [sid], timeout_s=120, interval_s=0.05)
                if final.get(sid, {}).get("status") in SCORED:
                    retake.append(time.monotonic() - t_kill)
            survived += healthy(server.url)
        final = wait_final(server.url, accepted)
    finally:
        server.stop()
    return result("scoring child SIGKILL", "kill -9 of the embedded scoring process while it scores", rounds,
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
    return result("API SIGKILL + restart", f"kill -9 of the API process under {uploaders} concurrent uploaders "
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
        accepted += burst(lab, server.url, 1, f"upload{r}")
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
    return result("upload cut by API SIGKILL", "kill -9 of the API while it receives a 3 MB upload (1 MB sent)",
                   rounds, survived, accepted, final, partial_files_seen=partial)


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
    return result("backlog over its limit", f"{uploads} uploads against PHYSREG_MAX_QUEUED={limit} with no "
                   "scorer running, then a scorer", 1,
                   int(codes.count(429) == uploads - limit and len(stored) == len(accepted)),
                   accepted, final, refused_429=codes.count(429), retry_after=sorted(set(retry_after)),
                   files_stored=len(stored))
