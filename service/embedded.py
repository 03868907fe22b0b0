"""The embedded scoring worker: runs inside ``physreg serve`` when no broker is set.

A dispatcher thread pulls submission ids. With ``embedded_mode="process"`` (the default) each one
is scored in a long-lived child process, so scoring never holds the API's GIL and a crash of the
scorer (e.g. out of memory) does not take the API down; ``"thread"`` scores in the thread itself.

Nothing is lost across a crash or restart: on start, and every ``PHYSREG_SWEEP_INTERVAL_S`` (even
while busy), it retakes attempts whose scorer is gone (:mod:`service.heartbeat`: a local process
that no longer exists at once, a silent one after ``PHYSREG_HEARTBEAT_TIMEOUT_S``) or whose lease
expired, and picks up everything queued. A child killed mid-score is retaken as soon as the
dispatcher notices. The child dies with its parent (``PR_SET_PDEATHSIG`` on Linux, and a
parent-pid watchdog everywhere), so a killed API leaves no scorer and no multiprocessing resource
tracker behind (the tracker exits when the last process holding its pipe does).
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from sqlalchemy.orm import Session, sessionmaker

from . import crud
from .config import Settings
from .db import writing
from .heartbeat import Heartbeat, expire_dead
from .scoring import TruthCache, bump_generation, process_submission, warm_kernels

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1
WATCHDOG_S = 1.0

# -- the child process -------------------------------------------------------------
_child: dict = {}


def _die_with_parent(parent_pid: int) -> None:
    """Exit when the parent dies: the kernel's parent-death signal on Linux, plus a watchdog thread
    (covers other systems, and a parent that died before the signal was armed)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError) as exc:
            log.warning("prctl(PR_SET_PDEATHSIG) unavailable (%s); the watchdog alone guards the parent", exc)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WATCHDOG_S)
        os._exit(1)

    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=watch, name="physreg-parent-watchdog", daemon=True).start()


def _child_init(settings_values: dict, parent_pid: int) -> None:
    from .db import make_engine, make_session_factory

    _die_with_parent(parent_pid)
    log.info("scoring kernels warmed in %.2f s", warm_kernels())
    settings = Settings(**settings_values)
    _child.update(settings=settings, factory=make_session_factory(make_engine(settings.database_url)),
                  cache=TruthCache(settings.truth_cache_size))


def score_with_heartbeat(submission_id: int, factory, settings: Settings, cache: TruthCache | None = None) -> None:
    """:func:`process_submission` while a heartbeat thread keeps the attempt alive."""
    with Heartbeat(factory, submission_id, settings.heartbeat_interval_s):
        process_submission(submission_id, factory, settings, cache=cache)


def _child_score(submission_id: int) -> None:
    score_with_heartbeat(submission_id, _child["factory"], _child["settings"], _child["cache"])


# -- the dispatcher ------------------------------------------------------------------
class EmbeddedWorker:
    def __init__(self, session_factory: sessionmaker[Session], settings: Settings):
        self.session_factory, self.settings = session_factory, settings
        self.cache = TruthCache(settings.truth_cache_size)
        self._pool: ProcessPoolExecutor | None = None
        self._child_pid = 0
        self._q: queue.Queue[int | None] = queue.Queue()
        self._pending: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sweep_now = False
        self._next_sweep = 0.0
        self._thread = threading.Thread(target=self._run, name="physreg-embedded-worker", daemon=True)

    def submit(self, submission_id: int) -> None:
        """Queue a submission for scoring (a duplicate id already pending is ignored)."""
        with self._lock:
            if submission_id in self._pending:
                return
            self._pending.add(submission_id)
        self._q.put(submission_id)

    def sweep(self) -> None:
        """Retake dead scorers' and expired attempts, then hand every queued submission to the dispatcher."""
        with writing(self.session_factory()) as s:
            expire_dead(s, self.settings.heartbeat_timeout_s)
        with writing(self.session_factory()) as s:
            ids = crud.requeue_stale(s, self.settings.max_attempts)
        for sid in ids:
            self.submit(sid)

    def _safe_sweep(self) -> None:
        self._next_sweep = time.monotonic() + self.settings.sweep_interval_s
        try:
            self.sweep()
        except Exception:  # noqa: BLE001 - the API must come up even if a sweep fails (DB down): retried
            log.exception("sweep for queued submissions failed")

    def start(self) -> None:
        """Sweep stale leases, then start the scoring thread."""
        self._safe_sweep()
        self._thread.start()
        log.info("embedded scoring worker started (%s mode)", self.settings.embedded_mode)

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the scoring thread, waiting up to ``timeout`` seconds."""
        self._stop.set()
        self._q.put(None)
        self._thread.join(timeout)

    def _new_pool(self) -> ProcessPoolExecutor:
        # Created (and its child spawned) by the dispatcher thread, which outlives it: the child's
        # parent-death signal fires when this thread's process dies, not before.
        return ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_child_init,
                                   initargs=(self.settings.model_dump(mode="json"), os.getpid()))

    def _score(self, sid: int) -> None:
        if self.settings.embedded_mode == "thread":
            score_with_heartbeat(sid, self.session_factory, self.settings, self.cache)
            return
        if self._pool is None:
            self._pool = self._new_pool()
            self._child_pid = self._pool.submit(os.getpid).result()
        future = self._pool.submit(_child_score, sid)
        try:
            self._wait(future, sid)
        except BrokenProcessPool:
            log.error("the scoring process died on submission %s; it is retaken now", sid)
            self._pool.shutdown(wait=True, cancel_futures=True)  # reaps the dead child
            self._pool = None
            self._sweep_now = True
        finally:
            bump_generation()  # the child changed scores: drop this process's cached leaderboards

    def _lease_left_s(self, sid: int) -> float | None:
        """Seconds left on the attempt's lease; None while it is queued; 0 once it is no longer scoring."""
        from .models import Submission, utcnow

        with self.session_factory() as s:
            sub = s.get(Submission, sid)
            if sub is not None and sub.status == "queued":
                return None
            if sub is None or sub.status != "scoring" or sub.lease_expires_at is None:
                return 0.0
            return (sub.lease_expires_at - utcnow()).total_seconds()

    def _wait(self, future, sid: int) -> None:
        """The child's result; a child that is still busy after its attempt's lease ran out (hung, its
        heartbeat perhaps still beating) is killed, which raises BrokenProcessPool."""
        timeout, claimed_wait = self.settings.lease_s, False
        while True:
            try:
                return future.result(timeout=timeout)
            except TimeoutError:
                left = self._lease_left_s(sid)
                if left is None and not claimed_wait:  # not claimed yet (the child is starting): once more
                    claimed_wait, timeout = True, self.settings.lease_s
                    continue
                if left is not None and left > 0:
                    timeout = left + 1.0
                    continue
            log.error("the scoring process is still busy with submission %s after its lease; killing it", sid)
            os.kill(self._child_pid, signal.SIGKILL)
            return future.result()

    def _next(self) -> int | None:
        """The next id, or None after a sweep tick."""
        if self._sweep_now or time.monotonic() >= self._next_sweep:
            self._sweep_now = False
            self._safe_sweep()
        try:
            return self._q.get(timeout=max(0.01, self._next_sweep - time.monotonic()))
        except queue.Empty:
            return None

    def _warm(self) -> None:
        """The scorer ready before the first submission: the child started (it warms the compiled
        kernels in its initializer), or the kernels warmed here in thread mode."""
        try:
            if self.settings.embedded_mode == "thread":
                log.info("scoring kernels warmed in %.2f s", warm_kernels())
            elif self._pool is None:
                self._pool = self._new_pool()
                self._child_pid = self._pool.submit(os.getpid).result()
        except Exception:  # noqa: BLE001 - scoring still works, only its first call is slower
            log.exception("warming the scorer failed")

    def _run(self) -> None:
        self._warm()
        try:
            while not self._stop.is_set():
                sid = self._next()
                if sid is None:
                    continue
                try:
                    self._score(sid)
                except Exception:  # noqa: BLE001 - e.g. DB down: the lease expires and a sweep requeues it
                    log.exception("submission %s: scoring raised; it will be retried", sid)
                finally:
                    with self._lock:
                        self._pending.discard(sid)
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
