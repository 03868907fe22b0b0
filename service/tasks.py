"""Scale-out scoring with Celery on Redis (``PHYSREG_BROKER_URL=redis://...``).

A task carries a submission id, never a payload: the state lives in the submission's DB
row (queued -> scoring -> scored | failed, with an attempt count and a lease), and
:func:`service.scoring.process_submission` claims the row before it works, so a duplicate
delivery is a no-op.

Delivery guarantees:
- ``acks_late`` + ``task_reject_on_worker_lost``: a message is acknowledged only after the
  task returns; a worker that dies mid-task leaves it unacknowledged, and Redis hands it
  out again after the visibility timeout, which is longer than the slowest task
  (default: max(1 h, 2 x the DB lease)).
- prefetch 1: a busy worker holds no queued messages hostage.
- Transient errors (DB OperationalError, Redis/kombu connection errors) are retried with
  exponential backoff, jitter and a cap; the submission's lease is expired first so the
  retry can claim it. Every other error is recorded on the submission by
  ``process_submission`` (status failed, reason kept).
- Workers sweep the DB at start and periodically (:mod:`service.worker`): submissions left
  in ``scoring`` past their lease, or whose scorer is gone or stopped beating
  (:mod:`service.heartbeat`), are requeued, and rows queued longer than
  ``PHYSREG_REPUBLISH_AFTER_S`` are published again, so nothing is lost even if Redis is wiped
  or was down when the upload was accepted.
- The API does not publish from the upload: it commits an outbox entry with the submission, and
  its dispatcher publishes it (:mod:`service.outbox`), so an upload never waits on the broker.
"""
from __future__ import annotations

import functools
import logging
import os
import random
import threading
from dataclasses import dataclass
from datetime import timedelta

from celery import Celery
from celery.signals import worker_process_init
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

log = logging.getLogger(__name__)

TASK_NAME = "physreg.score_submission"


class CelerySettings(BaseSettings):
    """Celery knobs (environment prefix ``PHYSREG_CELERY_``); the broker URL is ``PHYSREG_BROKER_URL``."""
    model_config = SettingsConfigDict(env_prefix="PHYSREG_CELERY_", extra="ignore")

    queue: str = Field("physreg-scoring", description="queue the API publishes to and workers consume")
    key_prefix: str = Field("", description="prefix of every Redis key (isolates deployments and test runs)")
    visibility_timeout_s: float | None = Field(None, gt=0, description="default max(3600, 2 x PHYSREG_LEASE_S)")
    concurrency: int = Field(1, ge=1, description="worker processes (1: solo pool)")
    max_retries: int = Field(5, ge=0, description="retries of a transient error")
    retry_backoff_s: float = Field(2.0, gt=0, description="first retry delay; doubles each time")
    retry_backoff_max_s: float = Field(120.0, gt=0, description="cap of the retry delay")
    restore_interval_s: float = Field(10.0, gt=0, description="how often a worker restores unacked messages")
    connect_timeout_s: float = Field(1.0, gt=0, description="broker connect timeout: a publish to a broker "
                                     "that is down fails this fast (the row stays queued for the sweep)")
    outbox_interval_s: float = Field(1.0, gt=0, description="the API's outbox dispatcher looks for pending "
                                     "entries this often (and at once after each upload)")
    outbox_batch: int = Field(100, ge=1, description="entries one dispatch pass publishes at most")
    outbox_backoff_s: float = Field(0.5, gt=0, description="first wait after a failed publish; doubles each time")
    outbox_backoff_max_s: float = Field(30.0, gt=0, description="cap of that wait: the longest an entry waits "
                                        "after the broker is back")


def _transient_errors() -> tuple[type[BaseException], ...]:
    from kombu.exceptions import OperationalError as KombuOperationalError
    from redis.exceptions import ConnectionError as RedisConnectionError
    from redis.exceptions import TimeoutError as RedisTimeoutError
    from sqlalchemy.exc import OperationalError

    return OperationalError, RedisConnectionError, RedisTimeoutError, KombuOperationalError


def retry_delay(retries: int, cs: CelerySettings, rng: random.Random | None = None) -> float:
    """Exponential backoff with full jitter in [delay/2, delay], capped."""
    delay = min(cs.retry_backoff_max_s, cs.retry_backoff_s * 2.0 ** retries)
    return delay * (0.5 + 0.5 * (rng or random).random())


def configure(app: Celery, settings, cs: CelerySettings) -> Celery:
    """Apply the settings to a Celery app: late acks, prefetch 1, JSON only, a visibility timeout longer than the
    lease."""
    vt = cs.visibility_timeout_s or max(3600.0, 2.0 * float(settings.lease_s))
    if vt <= settings.lease_s:
        log.warning("visibility timeout %.0f s is not longer than the scoring lease %.0f s", vt, settings.lease_s)
    app.conf.update(
        broker_url=settings.broker_url,
        broker_connection_retry_on_startup=True,
        broker_transport_options={"visibility_timeout": vt, "global_keyprefix": cs.key_prefix,
                                  "unacked_restore_interval": cs.restore_interval_s,
                                  "socket_connect_timeout": cs.connect_timeout_s},
        broker_connection_timeout=cs.connect_timeout_s,
        task_default_queue=cs.queue,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        worker_prefetch_multiplier=1,
        worker_concurrency=cs.concurrency,
        worker_hijack_root_logger=False,
        worker_cancel_long_running_tasks_on_connection_loss=True,  # redelivered; the task is idempotent
    )
    return app


app = Celery("physreg", set_as_current=False)


@dataclass(frozen=True)
class Runtime:
    settings: object
    celery: CelerySettings
    session_factory: object
    pid: int


_broker_conf: tuple | None = None  # the broker configuration the app's connections were made with


_RUNTIME_LOCK = threading.Lock()


def _new_runtime_lock() -> None:
    """A forked child (a Celery prefork child) gets a fresh lock: its parent may have held it at the fork."""
    global _RUNTIME_LOCK
    _RUNTIME_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_new_runtime_lock)


def runtime() -> Runtime:
    """Settings, Celery settings and a DB session factory of this process, built once from the environment.

    Thread-safe: two threads that publish first at once (an API's dispatcher and a request, a worker's
    sweeper and a task) must not both configure the app, or the second drops the connections the first
    is publishing on (``'NoneType' object has no attribute 'transport_options'``)."""
    with _RUNTIME_LOCK:
        return _build_runtime()


@functools.lru_cache(maxsize=1)
def _build_runtime() -> Runtime:
    from service.config import Settings
    from service.db import make_engine, make_session_factory

    global _broker_conf
    settings, cs = Settings(), CelerySettings()
    conf = (settings.broker_url, cs.key_prefix, cs.queue, cs.visibility_timeout_s, cs.restore_interval_s,
            float(settings.lease_s), cs.concurrency, cs.connect_timeout_s)
    if conf != _broker_conf:
        configure(app, settings, cs)
        if _broker_conf is not None:
            _drop_connections(app)
        _broker_conf = conf
    return Runtime(settings, cs, make_session_factory(make_engine(settings.database_url)), os.getpid())


runtime.cache_clear = _build_runtime.cache_clear  # type: ignore[attr-defined]  # tests and forked children
runtime.cache_info = _build_runtime.cache_info  # type: ignore[attr-defined]


@worker_process_init.connect
def _fresh_runtime_in_child(**_) -> None:
    """A prefork child must not use DB connections inherited from its parent (the sweeper's)."""
    if runtime.cache_info().currsize and runtime().pid != os.getpid():
        engine = runtime().session_factory.kw.get("bind")
        if engine is not None:
            engine.dispose(close=False)  # forget the parent's pooled connections without closing them
        runtime.cache_clear()


def _drop_connections(app: Celery) -> None:
    """Broker connections made under an earlier configuration keep its transport options (key
    prefix): drop them so the next publish connects anew (as Celery itself does after a fork)."""
    from kombu import pools

    pool = app._pool
    if pool is not None:
        pool.force_close_all()
    app._pool = None
    amqp = app.__dict__.get("amqp")
    if amqp is not None:
        amqp._producer_pool = None
    # kombu's process-wide pools are keyed by broker URL and options: a configuration used before
    # would get its closed pool back ("Acquire on closed pool"). Close and forget them all.
    pools.reset()


def expire_lease(session_factory, submission_id: int) -> None:
    """Best effort: let a retry (or any worker) claim a submission at once after a transient error."""
    from sqlalchemy import update

    from service.models import Submission, utcnow

    try:
        with session_factory() as s:
            s.execute(update(Submission).where(Submission.id == submission_id, Submission.status == "scoring")
                      .values(lease_expires_at=utcnow() - timedelta(seconds=1))
                      .execution_options(synchronize_session=False))
            s.commit()
    except Exception:  # noqa: BLE001 - the DB may be the transient problem; the lease then expires by itself
        log.warning("could not expire the lease of submission %s; the sweep will requeue it", submission_id)


@app.task(name=TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def score_submission(self, submission_id: int) -> None:
    """Celery task: score one submission by id under a lease heartbeat (a duplicate delivery is a no-op)."""
    from service.heartbeat import Heartbeat
    from service.scoring import process_submission

    rt = runtime()
    settings, cs, factory = rt.settings, rt.celery, rt.session_factory
    try:
        with Heartbeat(factory, int(submission_id), settings.heartbeat_interval_s):
            process_submission(int(submission_id), factory, settings)
    except _transient_errors() as exc:
        if self.request.retries >= cs.max_retries:
            log.error("submission %s: transient error persisted after %d retries: %s", submission_id,
                      self.request.retries, exc)
            raise
        expire_lease(factory, int(submission_id))
        delay = retry_delay(self.request.retries, cs)
        log.warning("submission %s: transient error (%s), retry %d in %.1f s", submission_id,
                    type(exc).__name__, self.request.retries + 1, delay)
        raise self.retry(exc=exc, countdown=delay, max_retries=cs.max_retries)


def enqueue_celery(submission_id: int, task_id: str | None = None) -> bool:
    """Publish one scoring task (call after the submission's row is committed); ``task_id`` names the
    message in the workers' logs (the outbox passes one per entry).

    Returns False if the broker cannot be reached (after one immediate retry, each attempt bounded
    by the connect timeout): the row stays ``queued`` and a worker's sweep republishes it, so the
    upload is not lost."""
    cs = runtime().celery
    try:
        score_submission.apply_async(args=[int(submission_id)], queue=cs.queue, retry=True, task_id=task_id,
                                     retry_policy={"max_retries": 1, "interval_start": 0.0,
                                                   "interval_step": 0.2, "interval_max": 0.2})
    except _transient_errors() as exc:
        log.error("could not enqueue submission %s (%s); it stays queued (its outbox entry, or a worker's sweep, "
                  "publishes it later)", submission_id, exc)
        return False
    return True
