"""Liveness (/healthz), readiness (/readyz) and Prometheus metrics (/metrics)."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from sqlalchemy import func, select

from ... import outbox
from ...models import Case
from ...observability import readiness
from ...schemas import Health
from ..deps import SessionDep, SessionFactoryDep, SettingsDep

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers and reads its database",
            responses={503: {"description": "database unreachable"}})
def healthz(request: Request, session: SessionDep, settings: SettingsDep):
    """Liveness: database reachable, worker kind (celery, embedded or none) and case count; 503 if the database is
    down."""
    try:
        n = session.scalar(select(func.count(Case.id))) or 0
    except Exception as exc:  # noqa: BLE001 - report, don't crash
        return JSONResponse({"status": "unavailable", "database": str(exc)[:200], "worker": "", "cases": 0}, 503)
    worker = "celery" if settings.broker_url else ("embedded" if request.app.state.worker else "none")
    return Health(status="ok", database="ok", worker=worker, cases=n)


@router.get("/readyz", summary="Readiness: database, broker (if configured) and data dir",
            responses={200: {"content": {"application/json": {"example": {
                "status": "ready", "checks": {"database": "ok", "data_dir": "ok"},
                "outbox": {"pending": 0, "oldest_age_s": None, "failing": 0}}}}},
                503: {"description": "a dependency is down; `checks` names it and why"}})
def readyz(factory: SessionFactoryDep, settings: SettingsDep):
    """Readiness checks and the outbox depth; 503 unless every check is ok."""
    checks = readiness(factory, settings)
    ok = all(v == "ok" for v in checks.values())
    body = {"status": "ready" if ok else "not_ready", "checks": checks, "outbox": _outbox(factory)}
    return JSONResponse(body, status_code=200 if ok else 503)


def _outbox(factory) -> dict | None:
    """Scoring tasks waiting to be published (they do not make the API unready: uploads are still taken)."""
    try:
        with factory() as s:
            return outbox.depth(s).as_dict()
    except Exception:  # noqa: BLE001 - the database check above says why
        return None


@router.get("/metrics", summary="Prometheus metrics: submissions by status, queue depth, cases, scoring latency",
            response_class=Response, responses={200: {"content": {"text/plain": {"example": (
                '# TYPE physreg_submissions gauge\nphysreg_submissions{status="queued"} 2.0\n'
                'physreg_queue_depth 3.0\nphysreg_scoring_seconds_count 2.0\nphysreg_outbox_depth 0.0\n')}}}})
def metrics(request: Request):
    """Prometheus metrics of the app and the outbox, in the text exposition format."""
    from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

    body = generate_latest(request.app.state.metrics) + generate_latest(_outbox_registry(request.app))
    return Response(body, media_type=CONTENT_TYPE_LATEST)


def _outbox_registry(app):
    """A registry holding the app's outbox collector, made on the first scrape."""
    reg = getattr(app.state, "outbox_metrics", None)
    if reg is None:
        from prometheus_client import CollectorRegistry

        reg = CollectorRegistry(auto_describe=False)
        reg.register(outbox.OutboxCollector(app.state.session_factory))
        app.state.outbox_metrics = reg
    return reg
