"""Scorer liveness: each claimed attempt names its scorer process and beats while it scores.

A claim (:func:`service.crud.claim`) writes ``scorer = "host:pid:start"`` (``start``: the process's
start time in clock ticks from ``/proc``, so a reused pid is not mistaken for the old process) and
``heartbeat_at``. While the scorer works, :class:`Heartbeat` refreshes ``heartbeat_at`` every
``PHYSREG_HEARTBEAT_INTERVAL_S``. A sweep (:func:`expire_dead`) expires the lease of an attempt

- whose scorer ran on this host and no longer exists (a killed child, a killed API): at once, so a
  restarted server retakes it at start;
- whose last beat is older than ``PHYSREG_HEARTBEAT_TIMEOUT_S`` (a scorer on another host, or one
  that hangs without beating): after that timeout, long before the lease of ``PHYSREG_LEASE_S``.

An attempt without a recorded scorer (claimed by an older version) keeps only its lease.

The expired lease is then requeued (or failed after ``max_attempts``) by ``crud.requeue_stale``.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
from datetime import timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from .models import Submission, utcnow

log = logging.getLogger(__name__)

_HOST = socket.gethostname()[:80]


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """(state, start time in clock ticks) of a process from /proc, or None when unavailable."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            rest = f.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return rest[0].decode(), rest[19].decode()  # fields 3 (state) and 22 (starttime)


def scorer_id(pid: int | None = None) -> str:
    """``host:pid:start`` of this process (``start`` empty where /proc does not exist)."""
    pid = pid or os.getpid()
    stat = _proc_stat(pid)
    return f"{_HOST}:{pid}:{stat[1] if stat else ''}"


def scorer_alive(scorer: str | None) -> bool | None:
    """False if ``scorer`` ran on this host and is gone (or a zombie); True if it runs; None: unknown
    (another host, or no scorer recorded)."""
    if not scorer:
        return None
    parts = scorer.rsplit(":", 2)
    if len(parts) != 3 or parts[0] != _HOST or not parts[1].isdigit():
        return None
    pid, start = int(parts[1]), parts[2]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by someone else
    stat = _proc_stat(pid)
    if stat is None:
        return True  # no /proc: the pid exists, which is all we can tell
    return stat[0] not in ("Z", "X") and (not start or stat[1] == start)


def expire_dead(session: Session, timeout_s: float) -> list[int]:
    """Expire the lease of every attempt whose scorer is gone or silent for ``timeout_s``. Commits.

    Returns the ids whose lease was expired (``crud.requeue_stale`` then requeues them)."""
    now = utcnow()
    cutoff = now - timedelta(seconds=timeout_s)
    rows = session.execute(select(Submission.id, Submission.scorer, Submission.heartbeat_at, Submission.started_at)
                           .where(Submission.status == "scoring", Submission.lease_expires_at >= now)).all()
    # An attempt with no scorer recorded (claimed before this column existed) has only its lease.
    dead = [sid for sid, scorer, beat, started in rows if scorer and (
            scorer_alive(scorer) is False or max((t for t in (beat, started) if t), default=cutoff) <= cutoff)]
    if dead:
        session.execute(update(Submission).where(Submission.id.in_(dead), Submission.status == "scoring")
                        .values(lease_expires_at=now - timedelta(seconds=1))
                        .execution_options(synchronize_session=False))
        log.warning("scorer gone or silent for submission(s) %s: retaken", dead[:20])
    session.commit()
    return dead


class Heartbeat:
    """Beat for one submission while the block runs: ``heartbeat_at = now`` every ``interval_s``,
    only while the row is still ``scoring`` by this very process."""

    def __init__(self, session_factory, submission_id: int, interval_s: float):
        self.factory, self.sid, self.interval_s = session_factory, int(submission_id), float(interval_s)
        self.me = scorer_id()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"physreg-heartbeat-{submission_id}", daemon=True)

    def beat(self) -> bool:
        """One beat; True if this process still holds the attempt."""
        with self.factory() as s:
            n = s.execute(update(Submission).where(Submission.id == self.sid, Submission.status == "scoring",
                                                   Submission.scorer == self.me)
                          .values(heartbeat_at=utcnow()).execution_options(synchronize_session=False)).rowcount
            s.commit()
        return n == 1

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except Exception as exc:  # noqa: BLE001 - a missed beat is retried; the timeout tolerates a few
                log.warning("heartbeat of submission %s failed: %s", self.sid, exc)

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
