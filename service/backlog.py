"""The scoring backlog limit: uploads are refused with 429 while too much work is waiting.

Scoring is slower than accepting (``benchmarks.scoring_speed`` measures both), so without a limit the
backlog, and the wait for a score, grows without bound.
"""
from __future__ import annotations

import math
from datetime import timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from .api.deps import ApiError
from .config import Settings
from .models import Submission, utcnow

RATE_WINDOW_S = 60.0
MIN_RETRY_S, MAX_RETRY_S, IDLE_RETRY_S = 1, 600, 30


def backlog(session: Session) -> int:
    """Submissions queued or scoring."""
    return session.scalar(select(func.count(Submission.id))
                          .where(Submission.status.in_(("queued", "scoring")))) or 0


def retry_after_s(session: Session, excess: int) -> int:
    """Seconds until ``excess`` more submissions should be done, at the rate of the last minute."""
    since = utcnow() - timedelta(seconds=RATE_WINDOW_S)
    done = session.scalar(select(func.count(Submission.id)).where(Submission.finished_at >= since)) or 0
    if not done:
        return IDLE_RETRY_S
    return int(min(MAX_RETRY_S, max(MIN_RETRY_S, math.ceil(excess * RATE_WINDOW_S / done))))


def check_backlog(session: Session, settings: Settings) -> None:
    """Raise 429 (JSON, with Retry-After) when ``settings.max_queued`` submissions are already queued
    or scoring; ``max_queued = 0`` means no limit."""
    limit = settings.max_queued
    if not limit:
        return
    n = backlog(session)
    if n < limit:
        return
    wait = retry_after_s(session, n - limit + 1)
    raise ApiError(429, "queue_full", f"{n} submissions are waiting to be scored (the limit is {limit})",
                   f"retry after {wait} s", headers={"Retry-After": str(wait)})
