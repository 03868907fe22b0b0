"""Hand a committed submission to a scorer: the in-process worker, or Celery when a broker is set.

Call :func:`enqueue` only AFTER the submission's row is committed: a worker must find it.

It never blocks the caller (an upload's event loop) on the broker. Broker mode in the API process:
the upload committed an outbox entry with the submission (:mod:`service.outbox`), and
:func:`enqueue` only wakes the outbox dispatcher thread (:func:`start_dispatcher`), which publishes
it with a short connect timeout and keeps it, with backoff, while the broker is down. A process
without a dispatcher publishes on a one-thread pool instead; while the broker is down, publishing
is skipped for ``BREAKER_S`` after each failure, the row stays ``queued`` and a worker's periodic
sweep republishes it (:class:`service.worker.LeaseSweeper`), so nothing is lost.
"""
from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Protocol

from .config import Settings

log = logging.getLogger(__name__)

BREAKER_S = 2.0  # after a failed publish, skip publishing this long (the sweep republishes)


class LocalWorker(Protocol):
    def submit(self, submission_id: int) -> None:
        """Queue a submission id for scoring."""


_local: LocalWorker | None = None
_dispatcher = None  # service.outbox.Dispatcher of this process (broker mode), see start_dispatcher
_publisher: ThreadPoolExecutor | None = None
_lock = threading.Lock()
_failed_at = -1e9


def register_local_worker(worker: LocalWorker | None) -> None:
    """The embedded worker registers itself here when the app starts (None on shutdown)."""
    global _local
    _local = worker


def _publish(submission_id: int) -> bool:
    global _failed_at
    if time.monotonic() - _failed_at < BREAKER_S:
        log.warning("broker failed %.1f s ago: submission %s stays queued for the sweep", BREAKER_S, submission_id)
        return False
    from service.tasks import enqueue_celery

    ok = enqueue_celery(submission_id)
    if not ok:
        _failed_at = time.monotonic()
    return ok


def _pool() -> ThreadPoolExecutor:
    global _publisher
    with _lock:
        if _publisher is None:
            _publisher = ThreadPoolExecutor(1, thread_name_prefix="physreg-publish")
        return _publisher


def start_dispatcher(settings: Settings):
    """Broker mode: start this process's outbox dispatcher on its own engine of ``settings.database_url``
    (it publishes what an earlier process left, then each upload's entry); None without a broker."""
    global _dispatcher
    if not settings.broker_url:
        return None
    from service.db import make_engine, make_session_factory
    from service.outbox import Dispatcher
    from service.tasks import CelerySettings, enqueue_celery

    cs = CelerySettings()
    factory = make_session_factory(make_engine(settings.database_url))
    _dispatcher = Dispatcher(factory, enqueue_celery, interval_s=cs.outbox_interval_s, batch=cs.outbox_batch,
                             backoff_base_s=cs.outbox_backoff_s, backoff_max_s=cs.outbox_backoff_max_s).start()
    _dispatcher.wake()
    return _dispatcher


def stop_dispatcher(dispatcher) -> None:
    """Stop a dispatcher from :func:`start_dispatcher` and close its engine (None: nothing to do)."""
    global _dispatcher
    if dispatcher is None:
        return
    if _dispatcher is dispatcher:
        _dispatcher = None
    dispatcher.stop()
    engine = dispatcher.factory.kw.get("bind")
    if engine is not None:
        engine.dispose()


def enqueue(submission_id: int, settings: Settings | None = None) -> Future | None:
    """Hand ``submission_id`` to the scorer without blocking. Broker mode with a dispatcher: wakes it
    (None); without one: returns the publish's future (True if published, False if left queued for
    the sweep); embedded: None."""
    settings = settings or Settings()
    if settings.broker_url:
        if _dispatcher is not None:
            _dispatcher.wake()
            return None
        return _pool().submit(_publish, int(submission_id))
    if _local is None:
        # Nothing lost: the row stays 'queued' and the next embedded worker picks it up at start.
        log.warning("no embedded worker running; submission %s stays queued", submission_id)
        return None
    _local.submit(submission_id)
    return None
