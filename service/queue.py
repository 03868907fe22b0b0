"""Hand a committed submission to a scorer: the in-process worker, or Celery when a broker is set.

Call :func:`enqueue` only AFTER the submission's row is committed: a worker must find it.

It never blocks the caller (an upload's event loop) on the broker: a publish runs on a
one-thread pool with a short connect timeout. While the broker is down, publishing is skipped
for ``BREAKER_S`` after each failure rather than queueing attempts that would all fail; the row
stays ``queued`` and a worker's periodic sweep republishes it once it has been queued for
``PHYSREG_REPUBLISH_AFTER_S`` (:class:`service.worker.LeaseSweeper`), so nothing is lost.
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
    def submit(self, submission_id: int) -> None: ...


_local: LocalWorker | None = None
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


def enqueue(submission_id: int, settings: Settings | None = None) -> Future | None:
    """Hand ``submission_id`` to the scorer without blocking. Broker mode: returns the publish's
    future (True if published, False if left queued for the sweep); embedded: None."""
    settings = settings or Settings()
    if settings.broker_url:
        return _pool().submit(_publish, int(submission_id))
    if _local is None:
        # Nothing lost: the row stays 'queued' and the next embedded worker picks it up at start.
        log.warning("no embedded worker running; submission %s stays queued", submission_id)
        return None
    _local.submit(submission_id)
    return None
