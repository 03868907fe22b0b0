"""FastAPI application factory."""
from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi_offline import FastAPIOffline
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.exceptions import HTTPException as StarletteHTTPException

from .api.deps import ApiError
from .api.errors import error_body, http_status
from .api.routes import admin, case_pages, cases, health, leaderboard, methods, pages, submissions, suites
from .config import Settings
from .db import make_engine, make_session_factory
from .http_limits import RequestLimits
from .ingest import IngestError

log = logging.getLogger(__name__)

API_PREFIX = "/api/v1"
ERROR_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 409: "conflict", 413: "too_large", 415: "unsupported_media_type",
               422: "invalid_request", 429: "rate_limited"}


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(IngestError)
    async def _ingest(_: Request, exc: IngestError):
        return JSONResponse(error_body(exc.code, exc.message, exc.hint), status_code=http_status(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        if isinstance(exc, ApiError):
            body = error_body(exc.code, exc.message, exc.hint)
        else:
            body = error_body(ERROR_CODES.get(exc.status_code, f"http_{exc.status_code}"), str(exc.detail))
        return JSONResponse(body, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception):  # still logged by Starlette; the client gets JSON
        return JSONResponse(error_body("internal_error", "internal server error; the details are in the service log"),
                            status_code=500)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body", "query", "path"))
            parts.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return JSONResponse(error_body("invalid_request", "; ".join(parts), "see /docs for the expected input"),
                            status_code=422)


def _lifespan(settings: Settings, session_factory: sessionmaker[Session], owned_engine):
    """The app's lifespan: clean upload temp files, run the embedded worker if configured, dispose an owned engine."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        from . import queue
        from .embedded import EmbeddedWorker
        from .storage import clean_tmp

        clean_tmp(settings.uploads_dir)  # temp files of uploads killed mid-way

        worker = None
        if settings.embedded and settings.embedded_worker:
            worker = EmbeddedWorker(session_factory, settings)
            worker.start()
            queue.register_local_worker(worker)
        app.state.worker = worker
        dispatcher = queue.start_dispatcher(settings)  # broker mode: the outbox (service.outbox)
        try:
            yield
        finally:
            queue.stop_dispatcher(dispatcher)
            if worker is not None:
                queue.register_local_worker(None)
                worker.stop()
            if owned_engine is not None:
                owned_engine.dispose()

    return lifespan


def _add_middleware(app: FastAPI, settings: Settings) -> None:
    """The middleware stack; the last added is the outermost."""
    from .observability import RequestIdMiddleware

    # Added first, so it sits inside any middleware added below (CORS headers still apply to it).
    app.add_middleware(leaderboard.FastPath, path=API_PREFIX + leaderboard.router.prefix)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type"])
    app.add_middleware(RequestIdMiddleware)  # every log line of a request carries its id
    app.add_middleware(RequestLimits)  # last added = outermost: before CORS, the fast path and every route


def _include_routers(app: FastAPI) -> None:
    app.include_router(health.router)
    app.include_router(pages.router)
    app.include_router(case_pages.router)
    for r in (suites.router, cases.router, methods.router, submissions.router, leaderboard.router, admin.router):
        app.include_router(r, prefix=API_PREFIX)


def create_app(settings: Settings | None = None, session_factory: sessionmaker[Session] | None = None) -> FastAPI:
    """The API. The schema must already exist (``alembic upgrade head``; ``physreg serve`` runs it).

    With no broker configured and ``settings.embedded_worker`` on, the lifespan starts the embedded
    scoring thread, which first requeues anything left behind by an earlier process.
    """
    settings = settings or Settings()
    owned_engine = None
    if session_factory is None:
        owned_engine = make_engine(settings.database_url)
        session_factory = make_session_factory(owned_engine)

    lifespan = _lifespan(settings, session_factory, owned_engine)

    # Swagger UI and ReDoc from files the package ships: /docs works without internet access.
    app = FastAPIOffline(title="PhysReg Bench", version="0.1.0", lifespan=lifespan,
                  description="Physically based validation of deformable image registration: download cases, "
                              "upload recovered displacement fields, read per-region scores and the leaderboard. "
                              "Errors are `{\"error\": {\"code\", \"message\", \"hint\"}}`.")
    app.state.settings = settings
    app.state.session_factory = session_factory
    app.state.worker = None
    from .leaderboard import BoardCache

    app.state.board_cache = BoardCache(settings.leaderboard_cache_s)
    from .observability import metrics_registry

    app.state.metrics = metrics_registry(session_factory)
    _install_error_handlers(app)
    _add_middleware(app, settings)
    _include_routers(app)
    return app
