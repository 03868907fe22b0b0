"""Broker faults of the reliability benchmark (they need the real Redis): the API's broker address
has no listener, and the Celery worker is SIGKILLed while it scores."""
from __future__ import annotations

import os
import signal
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import httpx

from .live import Proc, upload, wait_final
from .reliability_lab import Lab, burst, result, wait_scoring

REDIS_URL = "redis://127.0.0.1:6379/0"
DOWN_BROKER = "redis://127.0.0.1:1/0"  # loopback, nothing listens


def redis_available() -> bool:
    """True when the Redis at REDIS_URL answers a ping."""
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
    return result("broker down", f"{uploads} concurrent uploads to an API whose broker address has no listener "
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
            ids = burst(lab, server.url, 3, f"wk{r}")
            accepted += ids
            mid += wait_scoring(server.url, ids) is not None
            os.killpg(worker.pid, signal.SIGKILL)
            worker.proc.wait()
            worker = _worker(lab, f"wk-{r + 1}", tag)
            survived += b" ready." in worker.log_path.read_bytes()
        final = wait_final(server.url, accepted, timeout_s=180)
    finally:
        worker.stop()
        server.stop()
        _drop_keys(tag)
    return result("Celery worker SIGKILL", "kill -9 of the Celery worker while it scores, then a new worker",
                   rounds, survived, accepted, final, mid_score=mid)
