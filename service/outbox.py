"""The dispatch outbox (broker mode): a submission's intent to be scored is stored with it, and sent later.

The transaction that queues a submission (an upload, a rescore) also inserts an ``OutboxEntry``
(:func:`stage`), so the intent survives a broker that is down and a process killed between commit
and publish, and an upload never talks to the broker at all. A dispatcher (:class:`Dispatcher`, a
thread of the API process; or ``physreg admin dispatch``) publishes pending entries oldest first
and deletes each once the broker took it.

Dispatch is idempotent. An entry is claimed (``claimed_until``) before it is sent, so two
dispatchers do not send it twice; an entry whose submission is no longer ``queued`` (a worker's
sweep got it scored) is dropped unsent; and a publish repeated after a crash between send and
delete is a duplicate delivery, which the worker's claim (``crud.claim``: queued -> scoring, once)
turns into a no-op. After a failed publish the pass stops (the broker is down) and the entries
wait with exponential backoff, visible in ``/readyz`` and ``/metrics`` as the outbox depth.

Embedded mode (no broker) writes no entries: the embedded worker picks up every ``queued`` row.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import timedelta
from typing import Callable

from sqlalchemy import delete, func, or_, select, update
from sqlalchemy.orm import Session

from .db import writing
from .models import OutboxEntry, Submission, utcnow

log = logging.getLogger(__name__)

Publish = Callable[[int, str], bool]  # (submission id, task id) -> True if the broker took it


def stage(session: Session, submission: Submission, settings, reason: str = "upload") -> OutboxEntry | None:
    """Add the intent to publish ``submission`` to the caller's transaction (broker mode; None otherwise)."""
    if not settings.broker_url:
        return None
    entry = OutboxEntry(submission=submission, reason=reason)
    session.add(entry)
    return entry


@dataclass(frozen=True)
class Depth:
    pending: int               # entries not yet sent
    oldest_age_s: float | None  # age of the oldest one, seconds
    failing: int               # entries whose last publish failed

    def as_dict(self) -> dict:
        """The depth as a JSON-ready dict."""
        return {"pending": self.pending, "oldest_age_s": self.oldest_age_s, "failing": self.failing}


def depth(session: Session) -> Depth:
    """How many intents wait in the outbox, the oldest one's age (s) and how many have failed once."""
    n, oldest, failing = session.execute(select(
        func.count(OutboxEntry.id), func.min(OutboxEntry.created_at),
        func.count(OutboxEntry.last_error))).one()
    age = None if oldest is None else round(max(0.0, (utcnow() - oldest).total_seconds()), 3)
    return Depth(int(n or 0), age, int(failing or 0))


@dataclass
class DispatchResult:
    sent: list[int]      # submission ids published
    dropped: list[int]   # submission ids no longer queued: their entries were removed unsent
    failed: int = 0      # 1 if a publish failed (the pass stopped there)
    error: str = ""

    @property
    def handled(self) -> int:
        """Number of outbox rows sent or dropped."""
        return len(self.sent) + len(self.dropped)


def _claim(session: Session, limit: int, respect_backoff: bool, claim_s: float) -> tuple[list, list[int]]:
    """Claim up to ``limit`` due entries; entries whose submission is no longer queued are deleted.
    Returns ([(entry id, submission id, attempts)], dropped submission ids)."""
    now = utcnow()
    q = (select(OutboxEntry.id, OutboxEntry.submission_id, OutboxEntry.attempts, Submission.status)
         .join(Submission, Submission.id == OutboxEntry.submission_id)
         .where(or_(OutboxEntry.claimed_until.is_(None), OutboxEntry.claimed_until < now)))
    if respect_backoff:
        q = q.where(or_(OutboxEntry.next_attempt_at.is_(None), OutboxEntry.next_attempt_at <= now))
    # PostgreSQL: concurrent dispatchers skip each other's rows; SQLite: the write lock serialises them.
    rows = session.execute(q.order_by(OutboxEntry.id).limit(limit)
                           .with_for_update(skip_locked=True, of=OutboxEntry)).all()
    mine = [(e, s, a) for e, s, a, status in rows if status == "queued"]
    stale = [(e, s) for e, s, _, status in rows if status != "queued"]
    if stale:
        session.execute(delete(OutboxEntry).where(OutboxEntry.id.in_([e for e, _ in stale]))
                        .execution_options(synchronize_session=False))
    if mine:
        session.execute(update(OutboxEntry).where(OutboxEntry.id.in_([e for e, _, _ in mine]))
                        .values(claimed_until=now + timedelta(seconds=claim_s))
                        .execution_options(synchronize_session=False))
    session.commit()
    return mine, [s for _, s in stale]


def backoff_s(attempts: int, base_s: float, max_s: float) -> float:
    """Wait before the next try of an entry that has failed ``attempts`` times (>= 1): base·2^(n-1), capped."""
    return min(max_s, base_s * 2.0 ** max(0, attempts - 1))


def dispatch_pending(factory, publish: Publish, limit: int = 100, respect_backoff: bool = True,
                     claim_s: float = 60.0, backoff_base_s: float = 0.5, backoff_max_s: float = 30.0
                     ) -> DispatchResult:
    """One pass: publish up to ``limit`` due entries, oldest first; stop at the first failed publish."""
    with factory() as s:  # a plain read first: an empty outbox never takes SQLite's write lock
        if s.scalar(select(OutboxEntry.id).limit(1)) is None:
            return DispatchResult(sent=[], dropped=[])
    with writing(factory()) as s:
        mine, dropped = _claim(s, limit, respect_backoff, claim_s)
    result = DispatchResult(sent=[], dropped=dropped)
    sent_entries, failed_at = [], None
    for i, (entry_id, sid, _attempts) in enumerate(mine):
        try:
            ok, err = publish(sid, f"physreg-sub{sid}-o{entry_id}"), ""
        except Exception as exc:  # noqa: BLE001 - any publish error leaves the entry pending
            ok, err = False, f"{type(exc).__name__}: {str(exc)[:200]}"
        if ok:
            sent_entries.append(entry_id)
            result.sent.append(sid)
            continue
        failed_at, result.failed, result.error = i, 1, err or "broker unreachable"
        break
    with writing(factory()) as s:
        now = utcnow()
        if sent_entries:
            s.execute(delete(OutboxEntry).where(OutboxEntry.id.in_(sent_entries))
                      .execution_options(synchronize_session=False))
        if failed_at is not None:
            entry_id, sid, attempts = mine[failed_at]
            wait = timedelta(seconds=backoff_s(attempts + 1, backoff_base_s, backoff_max_s))
            s.execute(update(OutboxEntry).where(OutboxEntry.id == entry_id)
                      .values(attempts=attempts + 1, last_error=result.error, claimed_until=None,
                              next_attempt_at=now + wait).execution_options(synchronize_session=False))
            rest = [e for e, _, _ in mine[failed_at + 1:]]
            if rest:  # not tried: the broker is down; they wait as long as the one that failed
                s.execute(update(OutboxEntry).where(OutboxEntry.id.in_(rest))
                          .values(claimed_until=None, next_attempt_at=now + wait)
                          .execution_options(synchronize_session=False))
            log.warning("outbox: publishing submission %s failed (%s); %d entr(y/ies) wait %.1f s",
                        sid, result.error, len(mine) - failed_at, wait.total_seconds())
        s.commit()
    if result.sent or result.dropped:
        log.info("outbox: published %d, dropped %d (no longer queued)", len(result.sent), len(result.dropped))
    return result


class Dispatcher:
    """A thread that drains the outbox: at once when woken (after an upload commits), else every ``interval_s``."""

    def __init__(self, factory, publish: Publish, interval_s: float = 1.0, batch: int = 100,
                 backoff_base_s: float = 0.5, backoff_max_s: float = 30.0, claim_s: float = 60.0):
        self.factory, self.publish = factory, publish
        self.interval_s, self.batch = float(interval_s), int(batch)
        self.backoff = dict(backoff_base_s=backoff_base_s, backoff_max_s=backoff_max_s, claim_s=claim_s)
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread: threading.Thread | None = None

    def wake(self) -> None:
        """Ask for a pass now (never blocks)."""
        self._wake.set()

    def run_once(self, respect_backoff: bool = True) -> DispatchResult:
        """One pass in the caller's thread."""
        return dispatch_pending(self.factory, self.publish, self.batch, respect_backoff, **self.backoff)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.interval_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                while not self._stop.is_set():
                    r = self.run_once()
                    if r.failed or r.handled < self.batch:
                        break
            except Exception:  # noqa: BLE001 - e.g. the database is down: tried again at the next tick
                log.exception("outbox dispatch failed; retrying in %.1f s", self.interval_s)

    def start(self) -> "Dispatcher":
        """Start the dispatch thread; returns self."""
        self._thread = threading.Thread(target=self._run, name="physreg-outbox", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the dispatch thread, waiting up to ``timeout`` seconds."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)


class OutboxCollector:
    """Prometheus collector: ``physreg_outbox_depth``, ``physreg_outbox_oldest_seconds``, ``physreg_outbox_failing``."""

    def __init__(self, factory):
        self.factory = factory

    def collect(self):
        """Gauges of the outbox depth: pending rows, oldest age (s), failing rows."""
        from prometheus_client.core import GaugeMetricFamily

        with self.factory() as s:
            d = depth(s)
        yield GaugeMetricFamily("physreg_outbox_depth", "Submissions whose scoring task waits to be published "
                                "(broker mode; the broker was down or is slow)", value=d.pending)
        yield GaugeMetricFamily("physreg_outbox_oldest_seconds", "Age of the oldest unpublished entry (0: none)",
                                value=d.oldest_age_s or 0.0)
        yield GaugeMetricFamily("physreg_outbox_failing", "Outbox entries whose last publish failed",
                                value=d.failing)
