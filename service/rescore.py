"""Re-score a method's submissions after a metric change (``physreg admin rescore``).

Every Score row records the ``solver.scoring.METRIC_VERSION`` it was computed with. A rescore
puts the method's scored submissions whose rows are older than the current version back to
``queued`` (attempts from 0, with an outbox entry in broker mode, in one transaction); a worker
then scores them as any upload. Until a new score lands, the old rows stay: the leaderboard
(``latest_scores``) keeps showing them, and ``crud.write_scores`` replaces them in the transaction
that writes the new ones. Idempotent: submissions at the current version, or already queued or
scoring, are left alone, so running it twice queues nothing the second time.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from . import outbox
from .models import Case, Method, Score, Submission, Suite, Team


class RescoreError(ValueError):
    """An unknown or ambiguous method, or an unknown suite."""


@dataclass
class RescorePlan:
    method_id: int
    method: str               # "team/name"
    queued: list[int] = field(default_factory=list)      # submission ids put back to queued now
    current: list[int] = field(default_factory=list)     # already scored with this version
    in_flight: list[int] = field(default_factory=list)   # queued or scoring already
    failed: list[int] = field(default_factory=list)      # failed submissions (no scores to redo)


def find_method(session: Session, ref: str) -> Method:
    """A method by id (digits), ``team/name`` or a name that only one team uses; RescoreError otherwise."""
    ref = ref.strip()
    if ref.isdigit():
        m = session.get(Method, int(ref))
        if m is None:
            raise RescoreError(f"no method with id {ref}")
        return m
    q = select(Method).join(Team, Team.id == Method.team_id)
    if "/" in ref:
        team, name = ref.split("/", 1)
        found = list(session.scalars(q.where(Team.name == team, Method.name == name)))
    else:
        found = list(session.scalars(q.where(Method.name == ref).order_by(Method.id)))
    if not found:
        raise RescoreError(f"no method named {ref!r}")
    if len(found) > 1:
        raise RescoreError(f"{len(found)} teams have a method named {ref!r} (ids "
                           f"{', '.join(str(m.id) for m in found)}): give the id or TEAM/NAME")
    return found[0]


def rescore_method(session: Session, method_ref: str, settings, suite: str | None = None,
                   version: int | None = None) -> RescorePlan:
    """Queue the method's submissions (of ``suite`` if given) scored with an older metric version.
    The caller commits; then hand the queued ids to ``service.queue.enqueue`` (or let a sweep find them)."""
    from solver.scoring import METRIC_VERSION

    version = METRIC_VERSION if version is None else int(version)
    method = find_method(session, method_ref)
    plan = RescorePlan(method.id, f"{method.team.name}/{method.name}")
    oldest = (select(Score.submission_id, func.min(Score.metric_version).label("v"))
              .group_by(Score.submission_id).subquery())
    q = (select(Submission.id, Submission.status, oldest.c.v)
         .outerjoin(oldest, oldest.c.submission_id == Submission.id)
         .where(Submission.method_id == method.id).order_by(Submission.id))
    if suite is not None:
        if session.scalar(select(Suite.id).where(Suite.name == suite)) is None:
            raise RescoreError(f"no suite named {suite!r}")
        q = q.join(Case, Case.id == Submission.case_id).join(Suite, Suite.id == Case.suite_id).where(Suite.name == suite)
    for sid, status, v in session.execute(q).all():
        if status in ("queued", "scoring"):
            plan.in_flight.append(sid)
        elif status == "failed":
            plan.failed.append(sid)
        elif v is not None and v >= version:
            plan.current.append(sid)
        else:
            plan.queued.append(sid)
    if plan.queued:
        # Only rows still scored: a worker that changed one meanwhile keeps it (the count below says so).
        n = session.execute(update(Submission).where(Submission.id.in_(plan.queued), Submission.status == "scored")
                            .values(status="queued", attempts=0, error=None, lease_expires_at=None, scorer=None,
                                    heartbeat_at=None).execution_options(synchronize_session=False)).rowcount
        if n != len(plan.queued):
            raise RescoreError("submissions changed while being queued; run the command again")
        for sid in plan.queued:
            outbox.stage(session, session.get(Submission, sid), settings, reason="rescore")
    session.flush()
    return plan
