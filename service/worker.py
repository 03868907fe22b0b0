"""``physreg worker``: a standalone scoring worker.

- With ``PHYSREG_BROKER_URL`` set: a Celery worker on the scoring queue (concurrency from
  ``--concurrency`` or ``PHYSREG_CELERY_CONCURRENCY``, default 1 = solo pool), plus a lease
  sweeper thread in the worker's main process.
- Without a broker: the embedded polling worker of ``physreg serve``, run on its own
  against the database (see :func:`run_embedded`).

The sweep: at start and then every ``PHYSREG_SWEEP_INTERVAL_S``, submissions left in ``scoring`` past
their lease, or whose scorer is gone (:mod:`service.heartbeat`), go back to ``queued`` and are
published again, as are those queued for longer than ``PHYSREG_REPUBLISH_AFTER_S`` (a message lost
with a broker that restarted empty; duplicates are no-ops at the claim). A start republishes every
queued row only when the broker's queue holds fewer messages than there are queued rows: a backlog
already on the broker would otherwise be delivered once more per starting worker (benchmarks/scale_out.py
saw 196 deliveries for 120 submissions with 1 worker, 309 with 2).
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from typing import Callable

log = logging.getLogger(__name__)


class LeaseSweeper:
    """Requeue submissions stuck in ``scoring`` (lease expired, scorer gone or silent) and hand them to
    ``enqueue``; republish rows queued longer than ``republish_after_s`` (a publish lost while the
    broker was down), each at most once per ``REPUBLISH_EVERY`` x that age from this sweeper."""

    REPUBLISH_EVERY = 6.0

    def __init__(self, session_factory, settings, enqueue: Callable[[int], object], interval_s: float | None = None):
        self.factory, self.settings, self.enqueue = session_factory, settings, enqueue
        self.interval_s = float(interval_s or settings.sweep_interval_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started_ok = True
        self._backlog: Callable[[], int | None] | None = None
        self._published: dict[int, float] = {}  # id -> monotonic time this sweeper last published it

    def _old_queued(self, s, now) -> set[int]:
        from datetime import timedelta

        from sqlalchemy import select

        from service.models import Submission

        cutoff = now - timedelta(seconds=self.settings.republish_after_s)
        ids = set(s.scalars(select(Submission.id).where(Submission.status == "queued",
                                                        Submission.created_at < cutoff)))
        t, every = time.monotonic(), self.REPUBLISH_EVERY * self.settings.republish_after_s
        self._published = {i: t0 for i, t0 in self._published.items() if i in ids}
        return {i for i in ids if t - self._published.get(i, -1e18) >= every}

    def sweep(self, republish_all: bool = False) -> list[int]:
        """Requeue expired leases and republish stale queued rows (all of them with ``republish_all``); returns the ids
        published."""
        from sqlalchemy import select

        from service import crud
        from service.db import writing
        from service.heartbeat import expire_dead
        from service.models import Submission, utcnow

        with writing(self.factory()) as s:
            expire_dead(s, self.settings.heartbeat_timeout_s)
        with writing(self.factory()) as s:
            now = utcnow()
            stale = set(s.scalars(select(Submission.id).where(
                Submission.status == "scoring", Submission.lease_expires_at < now)))
            old = self._old_queued(s, now)
            queued = crud.requeue_stale(s, self.settings.max_attempts)
        ids = queued if republish_all else [i for i in queued if i in stale or i in old]
        for sid in ids:
            if self.enqueue(sid) is not False:  # a failed publish is tried again at the next sweep
                self._published[sid] = time.monotonic()
        if ids:
            log.info("sweep published %d submission(s): %s", len(ids), ids[:20])
        return ids

    def safe_sweep(self, republish_all: bool = False) -> bool:
        """:meth:`sweep`, logging instead of raising; False if it failed."""
        try:
            self.sweep(republish_all)
            return True
        except Exception:  # noqa: BLE001 - a failed sweep (DB or broker down) is retried at the next tick
            log.exception("lease sweep failed; retrying in %.1f s", self.interval_s)
            return False

    def _lost_messages(self) -> bool:
        """True unless the broker's queue holds at least as many messages as there are queued rows."""
        from sqlalchemy import func, select

        from service.models import Submission

        held = self._backlog() if self._backlog is not None else None
        if held is None:
            return True
        try:
            with self.factory() as s:
                queued = s.scalar(select(func.count()).select_from(Submission).where(Submission.status == "queued"))
        except Exception:  # noqa: BLE001 - database down at start: the sweep fails too and is retried in full
            log.warning("could not count queued submissions; the next sweep republishes every queued row")
            return True
        if held >= queued:
            log.info("start-up sweep: the broker holds %d message(s) for %d queued row(s); none republished",
                     held, queued)
        return held < queued

    def _run(self) -> None:
        pending_full = not self._started_ok
        while not self._stop.wait(self.interval_s):
            ok = self.safe_sweep(republish_all=pending_full and self._lost_messages())
            pending_full = pending_full and not ok

    def start_with_full_sweep(self, broker_backlog: Callable[[], int | None] | None = None) -> "LeaseSweeper":
        """The start-up sweep, then the periodic one. It republishes every queued row unless the broker
        already holds at least that many messages (``broker_backlog``: its queue length, None if unknown):
        a backlog on the broker would otherwise be delivered once more per starting worker. If the
        start-up sweep fails, the first periodic sweep that succeeds does it."""
        self._backlog = broker_backlog
        self._started_ok = self.safe_sweep(republish_all=self._lost_messages())
        return self.start()

    def start(self) -> "LeaseSweeper":
        """Start the periodic sweep thread; returns self."""
        self._thread = threading.Thread(target=self._run, name="physreg-lease-sweeper", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the sweep thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


def run_celery(settings, concurrency: int | None = None) -> int:
    """Run a Celery scoring worker (kernels warmed before forking); returns the exit code."""
    from service.scoring import warm_kernels
    from service.tasks import app, enqueue_celery, runtime

    log.info("scoring kernels warmed in %.2f s", warm_kernels())  # before the pool forks: children inherit them
    rt = runtime()
    cs, factory = rt.celery, rt.session_factory
    n = int(concurrency or cs.concurrency)
    sweeper = LeaseSweeper(factory, settings, enqueue_celery).start_with_full_sweep(
        lambda: broker_queue_length(app, cs.queue))
    argv = ["worker", f"--concurrency={n}", f"--pool={'solo' if n == 1 else 'prefork'}", "-Q", cs.queue,
            "--loglevel=INFO", "--without-gossip", "--without-mingle",
            f"--hostname=physreg-{os.getpid()}@{socket.gethostname()}"]
    log.info("starting Celery worker on queue %s (concurrency %d)", cs.queue, n)
    try:
        app.worker_main(argv=argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    finally:
        sweeper.stop()
    return 0


def broker_queue_length(app, queue: str) -> int | None:
    """Messages waiting on the broker's ``queue`` (Redis: the list's length), None when it cannot be read."""
    try:  # a declare that is not passive: Redis keeps no empty list, so a passive one finds no empty queue
        with app.connection_for_read() as conn:
            return int(conn.default_channel.queue_declare(queue=queue).message_count)
    except Exception:  # noqa: BLE001 - unknown: the start-up sweep then republishes everything queued
        log.warning("could not read the length of broker queue %s", queue, exc_info=True)
        return None


def run_embedded(settings) -> int:
    """The embedded worker of ``physreg serve``, standalone, until SIGINT/SIGTERM."""
    from service.db import make_engine, make_session_factory
    from service.embedded import EmbeddedWorker

    factory = make_session_factory(make_engine(settings.database_url))
    worker = EmbeddedWorker(factory, settings)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    worker.start()
    log.info("embedded scoring worker running against %s", settings.database_url.split("@")[-1])
    try:
        done.wait()
    finally:
        worker.stop()
    return 0


def worker_command(args) -> int:
    """``physreg worker``: a Celery worker with a broker, else the local queue; returns the exit code."""
    from service.config import Settings

    settings = Settings()
    if settings.broker_url:
        return run_celery(settings, getattr(args, "concurrency", None))
    return run_embedded(settings)
