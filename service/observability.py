"""Operations: request ids, JSON logs (``PHYSREG_LOG_JSON=1``), Prometheus metrics and readiness checks.

- Every HTTP request gets an id (the client's ``X-Request-ID`` if it sent a sane one, else a new
  one), echoed in the response header and attached to every log record made while it runs.
  Scoring code sets ``submission_id`` the same way, so one submission's lines can be followed
  from upload to score across the API and the workers.
- Metrics are computed from the database at scrape time, so they are the same whichever process
  (API, embedded scorer child, Celery worker) did the work.
"""
from __future__ import annotations

import contextvars
import json
import logging
import os
import re
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("physreg_request_id", default=None)
submission_id: contextvars.ContextVar[int | None] = contextvars.ContextVar("physreg_submission_id", default=None)
_SANE_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
# Scoring latency buckets in seconds (a 2.5M-voxel case scores in about a second on 2 cores).
LATENCY_BUCKETS = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0)
LATENCY_WINDOW = 10_000  # the latest finished submissions a scrape summarises


class ContextFilter(logging.Filter):
    """Adds ``request_id`` and ``submission_id`` (or None) to every record."""

    def filter(self, record: logging.LogRecord) -> bool:
        """Attach the current request and submission ids to a log record."""
        record.request_id = request_id.get()
        record.submission_id = submission_id.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time (UTC ISO 8601), level, logger, message, ids, exception."""

    def format(self, record: logging.LogRecord) -> str:
        """A log record as one JSON line (UTC time, level, logger, message, ids)."""
        out = {"time": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
               "level": record.levelname, "logger": record.name, "message": record.getMessage(),
               "request_id": getattr(record, "request_id", None),
               "submission_id": getattr(record, "submission_id", None), "pid": record.process}
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)


def json_logs_enabled() -> bool:
    """``PHYSREG_LOG_JSON`` is 1, true or yes."""
    return os.environ.get("PHYSREG_LOG_JSON", "").lower() in ("1", "true", "yes")


def configure_logging(json_logs: bool | None = None) -> None:
    """Add the request/submission ids to every record; JSON lines when asked (default: ``$PHYSREG_LOG_JSON``)."""
    if json_logs is None:
        json_logs = json_logs_enabled()
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=logging.INFO)
    for h in root.handlers:
        if not any(isinstance(f, ContextFilter) for f in h.filters):
            h.addFilter(ContextFilter())
        if json_logs:
            h.setFormatter(JsonFormatter())


class RequestIdMiddleware:
    """ASGI middleware: sets the request id for the request's duration and echoes it as ``X-Request-ID``."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        sent = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        rid = sent if _SANE_ID.match(sent) else uuid.uuid4().hex[:16]
        token = request_id.set(rid)

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            request_id.reset(token)


class DatabaseCollector:
    """Prometheus collector of the service's state, read from the database at each scrape."""

    def __init__(self, session_factory):
        self.factory = session_factory

    def collect(self):
        """Gauges of submissions by status, queue depth and cases by suite, and a histogram of scoring durations (s)."""
        from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
        from sqlalchemy import func, select

        from .models import Case, Submission, Suite

        with self.factory() as s:
            by_status = dict(s.execute(select(Submission.status, func.count(Submission.id))
                                       .group_by(Submission.status)).all())
            cases = s.execute(select(Suite.name, func.count(Case.id)).join(Case).group_by(Suite.name)).all()
            spans = s.execute(select(Submission.started_at, Submission.finished_at)
                              .where(Submission.status == "scored", Submission.finished_at.is_not(None),
                                     Submission.started_at.is_not(None))
                              .order_by(Submission.id.desc()).limit(LATENCY_WINDOW)).all()
        g = GaugeMetricFamily("physreg_submissions", "Submissions by status", labels=["status"])
        for status in ("queued", "scoring", "scored", "failed"):
            g.add_metric([status], by_status.get(status, 0))
        yield g
        yield GaugeMetricFamily("physreg_queue_depth", "Submissions waiting to be scored (queued + scoring)",
                                value=by_status.get("queued", 0) + by_status.get("scoring", 0))
        c = GaugeMetricFamily("physreg_cases", "Registered cases by suite", labels=["suite"])
        for suite, n in cases:
            c.add_metric([suite], n)
        yield c
        durations = [(b - a).total_seconds() for a, b in spans]
        counts = [sum(d <= edge for d in durations) for edge in LATENCY_BUCKETS]
        h = HistogramMetricFamily("physreg_scoring_seconds",
                                  f"Scoring latency (claim to score) of the latest {LATENCY_WINDOW} scored submissions")
        h.add_metric([], [(str(e), n) for e, n in zip(LATENCY_BUCKETS, counts)] + [("+Inf", len(durations))],
                     sum_value=sum(durations))
        yield h


def metrics_registry(session_factory):
    """A registry holding the database collector (a fresh one per app, so tests do not share state)."""
    from prometheus_client import CollectorRegistry

    reg = CollectorRegistry(auto_describe=False)
    reg.register(DatabaseCollector(session_factory))
    return reg


def readiness(session_factory, settings) -> dict[str, str]:
    """{check: "ok" | reason} for the database, the broker (when one is configured) and the data dir."""
    checks: dict[str, str] = {}
    try:
        with session_factory() as s:
            s.connection().exec_driver_sql("SELECT 1")
        checks["database"] = "ok"
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        checks["database"] = f"unreachable: {type(exc).__name__}"
    if settings.broker_url:
        checks["broker"] = _broker_check(settings.broker_url)
    checks["data_dir"] = _data_dir_check(settings.data_dir)
    return checks


def _broker_check(url: str) -> str:
    try:
        import redis

        client = redis.Redis.from_url(url, socket_connect_timeout=1.0, socket_timeout=1.0)
        try:
            client.ping()
        finally:
            client.close()
        return "ok"
    except Exception as exc:  # noqa: BLE001
        return f"unreachable: {type(exc).__name__}"


def _data_dir_check(data_dir: Path) -> str:
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        probe = data_dir / f".readyz-{os.getpid()}-{time.monotonic_ns()}"
        probe.write_bytes(b"")
        probe.unlink()
        return "ok"
    except OSError as exc:
        return f"not writable: {exc.strerror or type(exc).__name__}"  # no server path in the answer


def bind_submission_id(fn):
    """Decorator: the wrapped ``fn(submission_id, ...)`` logs with that submission id."""
    import functools

    @functools.wraps(fn)
    def wrapper(sid, *args, **kwargs):
        token = submission_id.set(int(sid))
        try:
            return fn(sid, *args, **kwargs)
        finally:
            submission_id.reset(token)

    return wrapper
